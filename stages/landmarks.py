"""Landmarks by three-stage ICP of the annotated reference (DESIGN.md §2.2; paper §2 step 1).

The reference (with landmarks p_1..p_68) is moved onto the cleaned scan by

0. an **initial pose** search: the scan's view direction (its vector area,
   ``sum n dA``, points towards the scanner; the normal orientation comes from
   the scan lying in front of its centroid) is matched by the reference's
   forward direction; candidate rolls about it (around the scan's longest axis
   across the view when it is elongated, else all round), and yaws/pitches of
   the face; for each rotation the best translation on a grid is found on a
   chessboard distance field of the scan (chamfer score); the best few per roll
   are refined by batched rigid point-to-plane ICP (successive halving, on a
   subsample of the scan with approximate nearest vertices), ranked by the
   fraction of reference points that fit (largest common pointset), and the
   best per direction group get a short batched similarity ICP on the whole
   scan; the best is kept,
   ranked two-sidedly (reference points that fit x scan points under the
   reference that it explains: a face shrunk onto a forehead fits one way only);
   if its fit is implausible the next ones are tried (``max_restarts``);
1. **rigid** (similarity) ICP ``T_r``: rotation, translation, one scale (kept
   within ``scale_range``; a fit at the bound is rejected), on a reference sample
   weighted towards the inner face;
2. **affine** ICP ``T_a`` (12 DoF) started from ``T_r``, lightly regularised
   towards it (with a small point-to-point term, so it cannot collapse), on a
   sample of the inner face (the scan's extra or missing head/neck does not
   bias it);
3. a **local affine** ICP ``T_a,i`` per landmark patch ``R_i`` (reference
   vertices within ``patch_radius`` of p_i along the reference surface: an
   upper-lip or upper-lid patch does not reach across the opening to the lower
   one and the blending does not pull lips or lids together), started from ``T_a T_r``
   (the jawline patches from ``T_r``: the affine, fitted on the inner face,
   extrapolates badly out there; ``jaw_base``),
   Tikhonov-regularised towards the global transform, all 68 solved at once;
   a local result whose patch residual is worse than the global one is
   rejected (identity kept); then each landmark's affine is blended with its
   neighbours' by patch support (``blend_sigma``), so landmarks in holes or on
   smooth areas follow well-supported neighbours.

Then ``q_i = T_a,i · T_a · T_r · p_i``. Correspondences (reference -> scan
nearest vertex) are point-to-plane with distance (multiple of the median),
normal-angle and scan-boundary rejection (:mod:`stages.icp`).
"""
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from stages import icp
from stages.errors import ScanError
from stages.mesh import _cross, boundary_vertices
from stages.nearest import KDTree
from stages.params import StageParams

VERSION = "8"
STAGE = "landmarks"


@dataclass(frozen=True)
class LandmarkParams(StageParams):
    """Tunables of :func:`find_landmarks` (lengths in mm, angles in degrees).

    Initial pose: ``init_rolls`` rolls about the view direction x
    ``init_yaws`` x (2 normal orientations if ``both_orientations``), each
    refined by ``init_iterations`` similarity steps on ``init_points`` reference
    points; the ``init_keep`` best of each direction group go on, all together, for
    ``refine_iterations`` rigid steps on the coarse target and as many similarity
    steps (scale within ``scale_range``, matches within ``max_distance``) on the
    whole scan, on ``refine_points`` points.

    Global stages: ``global_points`` reference points, ``rigid_iterations``
    and ``affine_iterations`` at most, stop when no point moves more than
    ``tol``. Rejection: farther than ``max(k_median * median, min_cutoff)`` or
    ``max_distance``, normals apart by more than ``max_angle``, scan boundary.

    ``jaw_base``: the start of the jawline patches, ``rigid`` (T_r) or ``affine``
    (T_a T_r, like the others); the local affines stay relative to T_a T_r.

    Local stage: ``patch_radius`` (measured along the reference surface when
    ``patch_metric`` is ``geodesic``, so that patches and the blending below do not
    cross the eye and mouth openings; ``euclidean``: in space), at most
    ``patch_points`` per patch,
    ``local_iterations``, ``local_regularization`` (Tikhonov weight on the
    difference from the global transform, see :func:`stages.icp.solve_affine`),
    ``local_point_weight`` (point-to-point term), ``local_max_distance``,
    ``local_k_median`` (the k x median rejection inside a patch; 0 = off: a lower
    lip that moved 12 mm with the jaw is otherwise rejected as an outlier);
    the local result is dropped if the landmark moves more than
    ``local_max_shift`` or the patch residual is not better than the global one.
    Residuals are truncated at ``residual_cap`` (an unmatched point counts as
    the cap).

    ``inner_fraction`` of the global sample comes from the inner face (within
    ``inner_radius`` of the inner-51 landmarks); ``rank_on_inner`` ranks start
    poses on it only. ``rank_two_sided``: the rank of a start pose is its
    reference-side inlier fraction times the fraction of the scan under the moved
    reference (every ``rank_stride``-th scan vertex whose nearest reference vertex
    is an interior one within ``rank_footprint`` mm) that lies within
    ``face_inlier_distance`` of the reference. ``init_stride``: the start search's
    batched ICP matches against every ``init_stride``-th scan vertex, to approximate
    nearest vertices (within 1 + ``init_eps`` times the nearest distance; 0 = exact);
    ``refine_eps`` likewise for the first half of the refinement of the best starts
    (on that coarse target; its second half, on the whole scan, is exact).
    ``init_halving``: successive halving of the start candidates;
    ``init_scale``/``init_scale_range``: let the start search fit a (clamped) scale;
    ``init_point_weight``: point-to-point term in it.
    ``pre_patch_radii``: coarser local passes before ``patch_radius``;
    ``coverage_power``: regularise patches with little data more
    (lambda / coverage^power). ``blend_sigma`` (mm, 0 = off): after the local
    stage each landmark's local affine is replaced by the support-weighted average
    of its own and its neighbours' (Gaussian weight of the reference distance
    between landmarks, own weight times ``blend_self``; support = patch inlier
    fraction x (1 - residual / cap)), so landmarks in holes or on smooth areas
    follow their well-supported neighbours. ``affine_points`` reference points for
    the affine stage, ``affine_inner_fraction`` of them from the inner face (its
    own random stream; < 0: reuse the global sample). ``max_restarts``: when the fit from the best start
    is implausible, try this many next-best starts; ``restart_best``: fit from all
    1 + ``max_restarts`` and keep the plausible fit with the most inliers.

    Not-a-face / too-little-data checks after the affine stage:
    ``face_inlier_distance`` (a reference point is an inlier when matched within
    it), ``min_inlier_fraction`` (below it the scan fails: ``too_little_data`` when
    the reference explains at least ``min_side_fraction`` of the scan under it, a
    part of a face; else ``not_a_face``), ``max_rms`` (RMS point-to-plane residual of
    inliers), ``scale_range`` (similarity scale), ``max_stretch`` (ratio of the
    affine's largest to smallest singular value), ``min_vertices``,
    ``size_ratio_range`` (scan RMS radius / reference RMS radius, to catch wrong
    units).
    """

    init_rolls: int = 12
    pca_min_elongation: float = 1.12
    pca_roll_spread: float = 25.0
    init_yaws: tuple = (-45.0, -22.5, 0.0, 22.5, 45.0)
    init_pitches: tuple = (-20.0, 0.0, 20.0)
    both_orientations: bool = True
    orientation_margin: float = 0.01
    voxel: float = 6.0
    coarse_cap: int = 3
    coarse_points: int = 32
    grid_step: float = 24.0
    grid_extent: float = 72.0
    depth_offsets: tuple = (-15.0, 0.0, 15.0)
    depth_quantile: float = 0.9
    coarse_keep: int = 48
    init_points: int = 200
    init_iterations: int = 8
    init_halving: bool = True
    init_keep: int = 4
    refine_points: int = 300
    refine_iterations: int = 8
    init_max_distance: float = 40.0
    init_scale: bool = False
    init_stride: int = 3
    init_eps: float = 0.5
    refine_eps: float = 0.0
    rank_two_sided: bool = True
    rank_stride: int = 8
    rank_footprint: float = 8.0
    init_point_weight: float = 0.0
    init_scale_range: tuple = (0.8, 1.25)
    global_points: int = 800
    inner_fraction: float = 0.4
    rank_on_inner: bool = False
    inner_radius: float = 20.0
    rigid_model: str = "similarity"
    rigid_iterations: int = 15
    affine_iterations: int = 10
    affine_regularization: float = 0.01
    affine_point_weight: float = 0.1
    tol: float = 0.05
    k_median: float = 3.0
    min_cutoff: float = 1.5
    max_distance: float = 20.0
    max_angle: float = 45.0
    trim: float = 0.8
    patch_radius: float = 20.0
    pre_patch_radii: tuple = ()
    coverage_power: float = 0.0
    patch_points: int = 150
    local_iterations: int = 6
    local_regularization: float = 0.005
    local_point_weight: float = 0.0
    local_max_distance: float = 10.0
    local_k_median: float = 0.0
    local_max_shift: float = 15.0
    residual_cap: float = 3.0
    face_inlier_distance: float = 2.5
    min_inlier_fraction: float = 0.2
    min_side_fraction: float = 0.33
    max_rms: float = 1.5
    scale_range: tuple = (0.7, 1.45)
    max_stretch: float = 1.6
    min_vertices: int = 500
    size_ratio_range: tuple = (0.2, 4.0)
    max_restarts: int = 2
    restart_best: bool = False
    blend_sigma: float = 7.0
    patch_metric: str = "geodesic"
    jaw_base: str = "rigid"
    blend_self: float = 1.0
    affine_inner_fraction: float = 1.0
    affine_points: int = 1000
    seed: int = 0

    _TUPLES = ("init_yaws", "init_pitches", "depth_offsets", "scale_range", "pre_patch_radii",
               "init_scale_range",
               "size_ratio_range")
    _POSITIVE = ("voxel", "rank_footprint", "grid_step", "grid_extent", "init_max_distance",
                 "max_distance", "min_cutoff", "k_median", "tol", "patch_radius",
                 "local_max_distance", "local_max_shift", "residual_cap",
                 "face_inlier_distance", "max_rms", "max_stretch")
    _COUNTS = ("init_rolls", "coarse_points", "coarse_keep", "init_points", "init_keep",
               "refine_points", "global_points", "patch_points", "coarse_cap", "affine_points",
               "init_stride", "rank_stride")

    def __post_init__(self):
        for name in self._TUPLES:
            val = getattr(self, name)
            try:
                val = tuple(float(x) for x in val)
            except TypeError:
                raise ValueError(f"LandmarkParams.{name} must be a sequence of numbers, "
                                 f"got {val!r}") from None
            object.__setattr__(self, name, val)
        for name in self._POSITIVE:
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and np.isfinite(val) and val > 0):
                raise ValueError(f"LandmarkParams.{name} must be a number > 0, got {val!r}")
        for name in self._COUNTS:
            val = getattr(self, name)
            if isinstance(val, bool) or int(val) != val or val < 1:
                raise ValueError(f"LandmarkParams.{name} must be an integer >= 1, got {val!r}")
        for name in ("init_iterations", "refine_iterations", "rigid_iterations",
                     "affine_iterations", "local_iterations"):
            val = getattr(self, name)
            if isinstance(val, bool) or int(val) != val or not 0 <= val <= 1000:
                raise ValueError(f"LandmarkParams.{name} must be an integer in [0, 1000], "
                                 f"got {val!r}")
        for name in ("local_regularization", "local_point_weight", "affine_regularization",
                     "affine_point_weight", "local_k_median", "init_eps", "refine_eps"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"LandmarkParams.{name} must be >= 0")
        if not (np.isfinite(self.blend_sigma) and self.blend_sigma >= 0):
            raise ValueError(f"LandmarkParams.blend_sigma must be >= 0, got {self.blend_sigma!r}")
        if self.jaw_base not in ("rigid", "affine"):
            raise ValueError("LandmarkParams.jaw_base must be 'rigid' or 'affine', "
                             f"got {self.jaw_base!r}")
        if self.patch_metric not in ("geodesic", "euclidean"):
            raise ValueError("LandmarkParams.patch_metric must be 'geodesic' or 'euclidean', "
                             f"got {self.patch_metric!r}")
        if not (np.isfinite(self.blend_self) and self.blend_self > 0):
            raise ValueError(f"LandmarkParams.blend_self must be > 0, got {self.blend_self!r}")
        if not self.affine_inner_fraction <= 1:
            raise ValueError("LandmarkParams.affine_inner_fraction must be <= 1 (< 0: off)")
        for name in ("trim", "min_inlier_fraction", "inner_fraction", "min_side_fraction"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"LandmarkParams.{name} must be in [0, 1]")
        for name in ("scale_range", "size_ratio_range"):
            lo_hi = getattr(self, name)
            if len(lo_hi) != 2 or not 0 < lo_hi[0] < lo_hi[1]:
                raise ValueError(f"LandmarkParams.{name} must be (lo, hi) with 0 < lo < hi")


@dataclass(frozen=True, eq=False)
class LandmarkResult:
    """Landmarks found on a scan.

    Attributes
    ----------
    landmarks : (68, 3) float
        q_i in the scan frame, mm.
    residual : (68,) float
        RMS point-to-plane residual of each landmark's patch after its (blended)
        local fit (truncated at ``residual_cap``), mm.
    confidence : (68,) float in [0, 1]
        Patch inlier fraction x (1 - residual / residual_cap).
    rigid : (4, 4) float
        T_r (similarity), reference -> scan.
    affine : (4, 4) float
        T_a, so that ``affine @ rigid`` is the global affine.
    local : (68, 4, 4) float
        T_a,i (after blending with the neighbours' when ``blend_sigma`` > 0;
        otherwise, where the local fit was rejected, its start: identity, or
        T_r (T_a T_r)^-1 for the jawline with ``jaw_base`` ``rigid``).
    local_used : (68,) bool
        Whether the landmark's own local fit was kept.
    rms : float
        RMS point-to-plane residual of the global inliers after affine ICP, mm.
    inlier_fraction : float
        Fraction of reference sample points matched within ``face_inlier_distance``.
    inner_inlier_fraction : float
        The same over the inner face (eyes, nose, mouth; ``inner_radius``).
    scale : float
        Scale of T_r.
    n_iterations : dict
        Iterations per stage.
    """

    landmarks: np.ndarray
    residual: np.ndarray
    confidence: np.ndarray
    rigid: np.ndarray
    affine: np.ndarray
    local: np.ndarray
    local_used: np.ndarray
    rms: float
    inlier_fraction: float
    inner_inlier_fraction: float
    scale: float
    n_iterations: dict


def _fail(reason, message):
    return ScanError(STAGE, reason, message)


def _vector_area(v, f):
    """Vector area (3,) of a mesh, mm²: half the sum of the face cross products."""
    a = v[f[:, 0]]
    return 0.5 * _cross(v[f[:, 1]] - a, v[f[:, 2]] - a).sum(0)


def _rotation_between(a, b):
    """Rotation (3, 3) taking unit vector a onto unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.eye(3)[np.argmin(np.abs(a))]
        axis = np.cross(a, perp)
        return icp.rotation_from_vector(np.pi * axis / np.linalg.norm(axis))
    return icp.rotation_from_vector(axis / s * np.arctan2(s, c))


def _start_rotations(ref_up, ref_fwd, view, p, rolls=None):
    """Candidate rotations (C, 3, 3), reference -> scan.

    The reference's forward direction goes onto ``view``; then ``init_rolls``
    rolls about ``view`` (or the given ``rolls``, rad) and, for each, the face turned by ``init_yaws`` about
    its vertical axis and ``init_pitches`` about its horizontal axis (degrees).
    """
    R0 = _rotation_between(ref_fwd, view)
    out = []
    if rolls is None:
        rolls = np.linspace(0, 2 * np.pi, p.init_rolls, endpoint=False)
    for roll in rolls:
        Rr = icp.rotation_from_vector(view * roll) @ R0
        up = Rr @ ref_up
        right = np.cross(up, view)
        for pitch in p.init_pitches:
            Rp = icp.rotation_from_vector(right * np.deg2rad(pitch)) @ Rr
            for yaw in p.init_yaws:
                out.append(icp.rotation_from_vector((Rp @ ref_up) * np.deg2rad(yaw)) @ Rp)
    return np.array(out)


def _pca_rolls(scan_pts, view, ref_up, ref_fwd, p):
    """Rolls (rad) about ``view`` that put the reference's vertical axis along the
    scan's longest axis across the view (both ways, +- ``pca_roll_spread``), or
    None (all ``init_rolls``) when the scan is not elongated enough
    (``pca_min_elongation``)."""
    e1 = np.cross(view, np.eye(3)[np.argmin(np.abs(view))])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(view, e1)
    uv = (scan_pts - scan_pts.mean(0)) @ np.stack([e1, e2], 1)
    evals, evecs = np.linalg.eigh(uv.T @ uv / len(uv))
    if np.sqrt(evals[1] / max(evals[0], 1e-12)) < p.pca_min_elongation:
        return None
    axis = evecs[0, 1] * e1 + evecs[1, 1] * e2            # longest in-plane axis
    up0 = _rotation_between(ref_fwd, view) @ ref_up        # reference up at roll 0
    base = np.arctan2(np.cross(up0, axis) @ view, up0 @ axis)
    spread = np.deg2rad(p.pca_roll_spread)
    return np.array([base + k * np.pi + d for k in (0, 1) for d in (-spread, 0.0, spread)])


def _chamfer_search(rots, ref_pts, ref_n, scan_pts, view, p):
    """Best translation per candidate rotation on a truncated distance field.

    The scan's vertices are voxelised (``voxel`` mm) and a chessboard distance
    transform gives, for any point, its distance to the scan in voxels. For
    each rotation, a grid of translations across the view (step ``grid_step``,
    half-width ``grid_extent``) and along it (``depth_offsets``) around a
    centroid/depth-quantile guess is scored by the mean truncated distance of
    ``ref_pts``.

    Returns
    -------
    poses : (C, 4, 4) float, similarity starts (scale 1)
    score : (C,) float, mean truncated distance in voxels
    """
    from scipy import ndimage

    h = p.voxel
    cap = p.coarse_cap
    # a margin of cap + 1 voxels: every voxel of the border is at the cap, so points
    # outside the grid are clipped onto it (= the cap, as for far points inside)
    pad = (cap + 1) * h
    lo = scan_pts.min(0) - pad
    shape = np.ceil((scan_pts.max(0) + pad - lo) / h).astype(int) + 1
    occ = np.ones(shape, dtype=bool)
    occ[tuple(np.floor((scan_pts - lo) / h).astype(int).T)] = False
    dist = np.minimum(ndimage.distance_transform_cdt(occ, metric="chessboard"), cap)
    dist = dist.astype(np.int16).ravel()
    e1 = np.cross(view, np.eye(3)[np.argmin(np.abs(view))])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(view, e1)
    g = np.arange(-p.grid_extent, p.grid_extent + 1e-9, p.grid_step)
    a, b, c = np.meshgrid(g, g, np.asarray(p.depth_offsets, float), indexing="ij")
    offs = (a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2 + c.reshape(-1, 1) * view)
    sc = scan_pts.mean(0)
    sdepth = np.quantile(scan_pts @ view, p.depth_quantile)
    x = np.einsum("cij,kj->cki", rots, ref_pts)                       # (C, k, 3)
    xn = np.einsum("cij,kj->cki", rots, ref_n)
    vis = (xn @ view) > 0.3
    nvis = np.maximum(vis.sum(1), 1)
    xc = (x * vis[:, :, None]).sum(1) / nvis[:, None]
    t0 = sc - xc
    xd = np.quantile(x @ view, p.depth_quantile, axis=1)
    t0 += (sdepth - xd - t0 @ view)[:, None] * view
    dims = tuple(int(n) for n in shape)

    def score(xs, ts, offsets):
        """Best offset per rotation: (translation (c, 3), score (c,))."""
        g = (xs - lo) / h                                                 # voxel units
        pts = g[:, None] + ((ts[:, None] + offsets[None]) / h)[:, :, None]   # (c, T, k, 3)
        ijk = np.floor(pts).astype(np.intp)
        flat = np.ravel_multi_index(tuple(np.moveaxis(ijk, -1, 0)), dims, mode="clip")
        d = dist[flat].sum(-1) / xs.shape[1]                              # (c, T)
        i = d.argmin(1)
        return ts + offsets[i], d[np.arange(len(i)), i]

    best_t = np.empty((len(rots), 3))
    best_s = np.empty(len(rots))
    for c0 in range(0, len(rots), 32):
        sl = slice(c0, c0 + 32)
        best_t[sl], best_s[sl] = score(x[sl], t0[sl], offs)
    # finer translation steps around the best one, for the best rotations
    n_tilt = len(p.init_yaws) * len(p.init_pitches)
    per_roll = best_s.reshape(-1, n_tilt)
    k_roll = max(1, -(-p.coarse_keep // len(per_roll)))
    top = (np.argsort(per_roll, axis=1, kind="stable")[:, :k_roll]
           + n_tilt * np.arange(len(per_roll))[:, None]).ravel()
    f = np.arange(-2, 3) * (p.grid_step / 4)
    a, b, c = np.meshgrid(f, f, f, indexing="ij")
    fine = a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2 + c.reshape(-1, 1) * view
    best_t[top], best_s[top] = score(x[top], best_t[top], fine)
    poses = np.tile(np.eye(4), (len(rots), 1, 1))
    poses[:, :3, :3] = rots
    poses[:, :3, 3] = best_t
    return poses, best_s


def _batched_icp(Ts, src, src_n, target, n_iter, p, score_mask=None, scale=None,
                 scale_range=None, cap=None, eps=0.0):
    """A few rigid ICP steps for C start poses at once.

    ``scale`` (default ``init_scale``): fit a similarity, its scale clamped to
    ``scale_range`` (default ``init_scale_range``); ``cap`` (mm, default
    ``init_max_distance``): farthest match; ``eps``: approximate nearest vertices
    (within 1 + eps times the nearest distance).

    Returns the poses (C, 4, 4) and their scores (C,): the fraction of source
    points matched within ``face_inlier_distance`` with compatible normals
    (largest-common-pointset criterion; higher is better, -1 for an
    implausible scale)."""
    C, k = len(Ts), len(src)
    scale = p.init_scale if scale is None else scale
    lo, hi = p.init_scale_range if scale_range is None else scale_range
    groups = np.repeat(np.arange(C), k)
    cap = p.init_max_distance if cap is None else cap
    cos_max = np.cos(np.deg2rad(p.max_angle))
    for it in range(n_iter + 1):
        x = np.matmul(src, Ts[:, :3, :3].transpose(0, 2, 1)) + Ts[:, None, :3, 3]   # (C, k, 3)
        nx = np.matmul(src_n, np.linalg.inv(Ts[:, :3, :3]))    # by the inverse transpose
        nx /= np.sqrt(np.einsum("cki,cki->ck", nx, nx))[:, :, None]
        x, nx = x.reshape(-1, 3), nx.reshape(-1, 3)
        d, j = target.tree.query(x, distance_upper_bound=cap, eps=eps)
        ok = np.isfinite(d)
        jj = np.where(ok, j, 0)
        ok &= ~target.boundary[jj]
        ok &= np.einsum("ij,ij->i", nx, target.normals[jj]) >= cos_max
        if it == n_iter:
            break
        dd = np.where(ok, d, np.inf).reshape(C, k)
        cnt = np.maximum(ok.reshape(C, k).sum(1), 1)
        med = np.take_along_axis(np.sort(dd, axis=1), ((cnt - 1) // 2)[:, None], 1)[:, 0]
        cut = np.maximum(p.k_median * np.where(np.isfinite(med), med, cap), p.min_cutoff)
        ok &= (dd <= cut[:, None]).ravel()
        q, qn, w = target.vertices[jj], target.normals[jj], ok.astype(float)
        mu = p.init_point_weight
        if mu > 0:
            # add mu * |x - q|^2 as three point-to-plane rows along the axes: lets
            # far-off starts slide along the surface
            ax = np.broadcast_to(np.eye(3)[:, None, None, :], (3, C, k, 3))
            xs = np.concatenate([x.reshape(1, C, k, 3)] * 4, 0).transpose(1, 0, 2, 3)
            qs = np.concatenate([q.reshape(1, C, k, 3)] * 4, 0).transpose(1, 0, 2, 3)
            ns = np.concatenate([qn.reshape(1, C, k, 3), ax], 0).transpose(1, 0, 2, 3)
            ws = (w.reshape(1, C, k) * np.array([1.0, mu, mu, mu])[:, None, None]).transpose(1, 0, 2)
            D = icp.solve_similarity_batched(
                xs.reshape(-1, 3), qs.reshape(-1, 3), ns.reshape(-1, 3), ws.reshape(-1),
                groups=np.repeat(np.arange(C), 4 * k), n_groups=C, scale=scale)
        else:
            D = icp.solve_similarity_batched(x, q, qn, w, groups=groups, n_groups=C,
                                             scale=scale)
        Ts = D @ Ts
        # keep the scale within [lo, hi] (about the moved sources' centroid)
        sc = np.cbrt(np.abs(np.linalg.det(Ts[:, :3, :3])))
        fix = np.clip(sc, lo, hi) / sc
        if (fix != 1).any():
            cen = x.reshape(C, k, 3).mean(1)
            Ts[:, :3, :3] *= fix[:, None, None]
            Ts[:, :3, 3] = fix[:, None] * Ts[:, :3, 3] + (1 - fix)[:, None] * cen
    hit = (ok & (d <= p.face_inlier_distance)).reshape(C, k)
    score = (hit if score_mask is None else hit[:, score_mask]).mean(1)
    s = np.cbrt(np.abs(np.linalg.det(Ts[:, :3, :3])))
    score[(s < p.scale_range[0]) | (s > p.scale_range[1])] = -1.0
    return Ts, score


def _lcp(T, src, src_n, target, p):
    """Fraction of ``src`` matched within ``face_inlier_distance`` (normals compatible)."""
    m = icp.match(target, icp.apply_transform(T, src), icp.transform_normals(T, src_n),
                  max_distance=p.face_inlier_distance, k_median=np.inf,
                  max_angle_deg=p.max_angle)
    return m


def _scan_side_fraction(T, scan_pts, scan_n, ref_tree, ref_n, ref_rim, p):
    """Fraction of the scan's points under the moved reference that it explains.

    The scan points (k, 3) (and unit normals) are carried into the reference frame
    by T^-1; those whose nearest reference vertex is an interior one within
    ``rank_footprint`` mm lie under the reference; of them, the fraction within
    ``face_inlier_distance`` of its tangent plane with compatible normals. A wrong
    pose whose reference sample happens to fit (a face shrunk onto a forehead or a
    cheek) leaves the scan's own nose, eyes and mouth unexplained here."""
    Ti = np.linalg.inv(T)
    x = scan_pts @ Ti[:3, :3].T + Ti[:3, 3]
    xn = scan_n @ T[:3, :3]                  # normals move by the inverse transpose
    xn /= np.maximum(np.linalg.norm(xn, axis=1, keepdims=True), 1e-12)
    d, j = ref_tree.query(x, distance_upper_bound=p.rank_footprint)
    under = np.isfinite(d)
    j = np.where(under, j, 0)
    under &= ~ref_rim[j]
    if not under.any():
        return 0.0
    plane = np.abs(np.einsum("ij,ij->i", x - ref_tree.data[j], ref_n[j]))
    agree = np.einsum("ij,ij->i", xn, ref_n[j]) >= np.cos(np.deg2rad(p.max_angle))
    return float((under & (plane <= p.face_inlier_distance) & agree).sum() / under.sum())


def _reference_frame(ref):
    """The reference's forward (vector area) and up (longest axis, chin -> forehead,
    orthogonal to forward) unit directions, each (3,) float."""
    fwd = _vector_area(ref.vertices, ref.faces)
    fwd = fwd / np.linalg.norm(fwd)
    _, _, Vt = np.linalg.svd(ref.vertices - ref.vertices.mean(0), full_matrices=False)
    up = Vt[0] - (Vt[0] @ fwd) * fwd
    return fwd, up / np.linalg.norm(up)


def _global_sample(ref, p, rng):
    """Reference vertex ids for the global stages (sorted): ``inner_fraction`` of
    them from the inner face (within ``inner_radius`` mm of the inner-51
    landmarks: eyes, nose, mouth, which pin the pose), the rest from anywhere;
    and the inner-face mask (V,) bool (start poses are ranked on it)."""
    n = min(p.global_points, len(ref.vertices))
    inner = ref.derived(("landmarks.inner", p.inner_radius), lambda r: np.flatnonzero(
        cKDTree(r.vertices[r.landmarks[17:]]).query(r.vertices)[0] <= p.inner_radius))
    k = min(int(round(p.inner_fraction * n)), len(inner))
    a = rng.choice(inner, k, replace=False)
    rest = np.setdiff1d(np.arange(len(ref.vertices)), a)
    b = rng.choice(rest, n - k, replace=False)
    mask = np.zeros(len(ref.vertices), bool)
    mask[inner] = True
    return np.sort(np.r_[a, b]), mask


_SAMPLE_KEYS = ("seed", "global_points", "inner_fraction", "inner_radius", "init_points",
                "refine_points", "coarse_points", "pre_patch_radii", "patch_radius",
                "patch_points", "patch_metric", "blend_sigma")


def _samples(ref, p):
    """The reference samples of :func:`find_landmarks`, drawn from one random stream
    (``seed``) in a fixed order; they depend on the reference and the parameters in
    ``_SAMPLE_KEYS`` only, so they are computed once per reference (``derived``).

    Returns a dict: ``gsel`` global sample ids, ``inner`` (V,) bool inner-face mask,
    ``isel``/``rsel``/``csel`` the start-search, refinement and coarse-score subsets
    of ``gsel``, ``geodesic`` (L, V) float or None, ``patches`` [(ids, groups)] per
    local pass (``pre_patch_radii`` then ``patch_radius``)."""
    rng = np.random.default_rng(p.seed)
    gsel, inner = _global_sample(ref, p, rng)
    isel = gsel[np.sort(rng.choice(len(gsel), min(p.init_points, len(gsel)), replace=False))]
    rsel = gsel[np.sort(rng.choice(len(gsel), min(p.refine_points, len(gsel)), replace=False))]
    csel = isel[np.sort(rng.choice(len(isel), min(p.coarse_points, len(isel)), replace=False))]
    geo = None
    if p.patch_metric == "geodesic":
        limit = max((p.patch_radius,) + tuple(p.pre_patch_radii) + (4 * p.blend_sigma,))
        geo = _geodesic_from_landmarks(ref, limit)
    radii = tuple(p.pre_patch_radii) + (p.patch_radius,)
    patches = [_patches(ref, radius, p.patch_points, rng, geo) for radius in radii]
    return dict(gsel=gsel, inner=inner, isel=isel, rsel=rsel, csel=csel, geodesic=geo,
                patches=patches)


def _affine_sample(n_vertices, inner_mask, p):
    """Reference vertex ids (sorted) for the affine stage: ``affine_points`` of them,
    ``affine_inner_fraction`` from the inner face (``inner_mask`` (V,) bool), drawn
    from their own random stream (``seed + 1``)."""
    rng = np.random.default_rng(p.seed + 1)
    n = min(p.affine_points, n_vertices)
    inner = np.flatnonzero(inner_mask)
    k = min(int(round(p.affine_inner_fraction * n)), len(inner))
    a = rng.choice(inner, k, replace=False)
    rest = np.setdiff1d(np.arange(n_vertices), a)
    b = rng.choice(rest, n - k, replace=False)
    return np.sort(np.r_[a, b])


def _geodesic_from_landmarks(ref, limit):
    """(L, V) float: shortest-path distance (mm) along the reference's edges from each
    landmark vertex, ``inf`` beyond ``limit``. Holes of the reference (eyes, mouth)
    are not crossed, so an upper-lid or upper-lip patch does not reach the lower one."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    f = np.asarray(ref.faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    w = np.linalg.norm(ref.vertices[e[:, 0]] - ref.vertices[e[:, 1]], axis=1)
    n = len(ref.vertices)
    g = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(g, directed=False, indices=np.asarray(ref.landmarks), limit=limit)


def _patches(ref, radius, max_points, rng, geodesic=None):
    """Patch point ids (reference vertices within ``radius`` mm of each landmark, at
    most ``max_points`` each), sorted by landmark: (ids (k,), groups (k,)).
    ``geodesic`` (L, V) float: measure the radius along the surface (else in space)."""
    if geodesic is None:
        lists = cKDTree(ref.vertices).query_ball_point(ref.landmark_points, radius)
    else:
        lists = [np.flatnonzero(d <= radius) for d in geodesic]
    ids, groups = [], []
    for i, lst in enumerate(lists):
        lst = np.asarray(lst, dtype=np.int64)
        if len(lst) > max_points:
            lst = np.sort(rng.choice(lst, max_points, replace=False))
        elif 0 < len(lst) < max_points:      # equal sizes: batched solves (a few repeats)
            lst = np.sort(np.r_[lst, rng.choice(lst, max_points - len(lst))])
        ids.append(lst)
        groups.append(np.full(len(lst), i))
    return np.concatenate(ids), np.concatenate(groups)


def _move_patches(T, groups, points, normals):
    """Patch points (k, 3) and unit normals moved by their landmark's affine
    T[groups] ((L, 4, 4) float; normals by the inverse transpose, renormalised)."""
    return icp.transform_grouped(T, groups, points, normals)


def _truncated_residual(m, groups, G, cap):
    """Per-group RMS of point-to-plane residuals truncated at cap (rejected = cap)."""
    r2 = np.where(m.inlier, np.minimum(m.residual ** 2, cap ** 2), cap ** 2)
    cnt = np.bincount(groups, minlength=G)
    res = np.sqrt(np.bincount(groups, weights=r2, minlength=G) / np.maximum(cnt, 1))
    frac = np.bincount(groups, weights=m.inlier.astype(float), minlength=G) / np.maximum(cnt, 1)
    return res, frac


def _check_inputs(vertices, faces, reference, params):
    if not isinstance(params, LandmarkParams):
        raise TypeError(f"params must be LandmarkParams, got {type(params).__name__}")
    for name in ("vertices", "normals", "landmarks", "faces"):
        if not hasattr(reference, name):
            raise TypeError("reference must be a stages.reference.Reference")
    try:
        v, f = icp.check_mesh(vertices, faces, min_vertices=0)
    except ValueError as e:
        if "NaN" in str(e):
            raise _fail("nan", "scan vertices contain NaN or Inf") from None
        if "out of range" in str(e):
            raise _fail("bad_faces", str(e)) from None
        raise
    if len(v) < params.min_vertices or len(f) < params.min_vertices // 2:
        raise _fail("too_little_data",
                    f"scan has {len(v)} vertices and {len(f)} faces; at least "
                    f"{params.min_vertices} vertices are needed")
    return v, f


def _global_stages(rv, rn, gsel, inner, target, T0, p, opts, scan_side):
    """Stages 1-2 (similarity ICP T_r, regularised affine ICP T_a) from ``T0`` and the
    plausibility checks; raises ScanError (``not_a_face``/``too_little_data``).
    ``scan_side(T)``: the fraction of the scan under the reference moved by T that
    it explains (:func:`_scan_side_fraction`)."""
    # 1. rigid (similarity) ICP -------------------------------------------------------
    rig = icp.icp(rv[gsel], rn[gsel], target, T0, model=p.rigid_model,
                  n_iter=p.rigid_iterations, tol=p.tol, max_distance=p.max_distance, **opts,
                  scale_bounds=p.scale_range)
    T_r = rig.transform
    scale = float(np.cbrt(abs(np.linalg.det(T_r[:3, :3]))))
    # 2. affine ICP ---------------------------------------------------------------
    # its own sample (a separate random stream: the start search is unchanged),
    # mostly/only from the inner face, so that the scan's extra or missing head, neck
    # and forehead do not bias the inner-face fit
    asel = _affine_sample(len(rv), inner, p) if p.affine_inner_fraction >= 0 else gsel
    xg = icp.apply_transform(T_r, rv[asel])
    Ta, _, it_aff = icp.grouped_affine_icp(
        xg, icp.transform_normals(T_r, rn[asel]), target,
        regularization=p.affine_regularization, point_weight=p.affine_point_weight,
        n_iter=p.affine_iterations, tol=p.tol, max_distance=p.max_distance,
        k_median=p.k_median, min_cutoff=p.min_cutoff, max_angle_deg=p.max_angle)
    G = Ta[0] @ T_r
    T_a = G @ np.linalg.inv(T_r)

    # plausibility -------------------------------------------------------------------
    m = icp.match(target, icp.apply_transform(G, rv[gsel]), icp.transform_normals(G, rn[gsel]),
                  max_distance=p.face_inlier_distance, k_median=np.inf,
                  max_angle_deg=p.max_angle)
    inl = m.inlier
    frac = float(inl.mean())
    inner_frac = float(inl[inner[gsel]].mean())
    rms = float(np.sqrt(np.mean(m.residual[inl] ** 2))) if inl.any() else np.inf
    sv = np.linalg.svd(T_a[:3, :3], compute_uv=False)
    stretch = float(sv[0] / sv[-1])
    lo, hi = p.scale_range
    if not lo * 1.001 < scale < hi * 0.999:   # at a bound of the clamped similarity ICP
        raise _fail("not_a_face", f"best fit needs the reference scaled by {scale:.2f} "
                                  f"(allowed {p.scale_range[0]}-{p.scale_range[1]})")
    if stretch > p.max_stretch:
        raise _fail("not_a_face", f"best fit needs the reference stretched {stretch:.2f}:1 "
                                  f"(allowed {p.max_stretch})")
    if rms > p.max_rms:
        raise _fail("not_a_face", f"reference fits the scan poorly: RMS {rms:.2f} mm "
                                  f"(allowed {p.max_rms}), inliers {frac:.0%}")
    if frac < p.min_inlier_fraction:
        # the scan under the reference fits it (a part of a face: 70-97% of it on crops
        # round the nose; ~40% for a head whose face was cut away but its chin, the
        # ears lying under the reference too): what is missing is data; a noisy plane
        # or random mesh that matches a few reference points by chance is itself
        # unexplained (6-27%)
        side = scan_side(G)
        raise _fail("too_little_data" if side >= p.min_side_fraction else "not_a_face",
                    f"only {frac:.0%} of the reference face matches the scan within "
                    f"{p.face_inlier_distance} mm (need {p.min_inlier_fraction:.0%}; "
                    f"RMS {rms:.2f} mm; the reference explains {side:.0%} of the scan "
                    f"under it): too little of "
                    + ("the face to register" if side >= p.min_side_fraction else
                       "a face to register"))
    return T_r, T_a, G, rig.n_iterations, it_aff, frac, inner_frac, rms, scale


def find_landmarks(vertices, faces, reference, params=LandmarkParams()):
    """Find the reference landmarks on a cleaned scan by three-stage ICP.

    Parameters
    ----------
    vertices : (n, 3) float
        Cleaned scan vertices, mm, any pose.
    faces : (m, 3) int
        Its triangles.
    reference : stages.reference.Reference
        The annotated reference (vertices, normals, landmarks, mm).
    params : LandmarkParams

    Returns
    -------
    LandmarkResult
        ``q_i = T_a,i · T_a · T_r · p_i`` (DESIGN.md §2.2) with residuals,
        confidences and every transform.

    Raises
    ------
    ValueError
        Wrong array shapes or dtypes.
    ScanError
        Stage ``landmarks``: ``too_little_data`` (too few vertices, or too small
        a part of the face matched although the fit is good), ``not_a_face``
        (no plausible fit of the reference: residual, inlier fraction, scale or
        stretch out of bounds), ``units`` (scan size far from a face's in mm),
        ``nan``, ``bad_faces``.
    """
    p = params
    v, f = _check_inputs(vertices, faces, reference, p)
    rv = np.asarray(reference.vertices, float)
    rn = np.asarray(reference.normals, float)

    # scale sanity (wrong units) ------------------------------------------------
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    vs = v[used]
    if len(vs) < p.min_vertices:
        raise _fail("too_little_data", f"only {len(vs)} scan vertices are in a face")
    size = np.sqrt(((vs - vs.mean(0)) ** 2).sum(1).mean())
    rsize = np.sqrt(((rv - rv.mean(0)) ** 2).sum(1).mean())
    ratio = size / rsize
    if not p.size_ratio_range[0] <= ratio <= p.size_ratio_range[1]:
        raise _fail("units", f"scan is {ratio:.3g} times the size of a face in mm "
                             f"(RMS radius {size:.3g} mm); are the units right?")

    target = icp.build_target(v, f)
    va = _vector_area(v, f)
    if np.linalg.norm(va) < 1e-9 * size ** 2:
        raise _fail("not_a_face", "scan is closed or has no overall view direction "
                                  "(vector area ~0)")
    view = va / np.linalg.norm(va)

    # reference directions and samples ------------------------------------------
    ref_fwd, ref_up = reference.derived("landmarks.frame", _reference_frame)
    S = reference.derived(("landmarks.samples",) + tuple(getattr(p, k) for k in _SAMPLE_KEYS),
                          lambda r: _samples(r, p))
    gsel, inner, isel, rsel, csel = S["gsel"], S["inner"], S["isel"], S["rsel"], S["csel"]

    # 0. initial pose -------------------------------------------------------------
    # outward normals: the scan lies in front of its centroid along them
    convex = float(np.mean(np.einsum("ij,ij->i", v - v.mean(0), target.normals)))
    if abs(convex) < p.orientation_margin * size and p.both_orientations:
        signs = (1.0, -1.0)
    else:
        signs = (1.0,) if convex >= 0 else (-1.0,)
    cands, scores, targets, groups = [], [], [], []
    coarse = {}        # the start search runs on every init_stride-th scan vertex
    coarse_target = target.subsampled(p.init_stride)
    for sign in signs:
        full = target if sign > 0 else target.flipped()
        tg = coarse_target if sign > 0 else coarse_target.flipped()
        coarse[id(full)] = tg
        vw = sign * view
        rots = _start_rotations(ref_up, ref_fwd, vw, p, _pca_rolls(vs, vw, ref_up, ref_fwd, p))
        T0, s0 = _chamfer_search(rots, rv[csel], rn[csel], vs, vw, p)
        # keep the best few per roll (the coarse score alone confuses up and down)
        n_tilt = len(p.init_yaws) * len(p.init_pitches)
        per_roll = s0.reshape(-1, n_tilt)
        k_roll = max(1, -(-p.coarse_keep // len(per_roll)))
        keep = (np.argsort(per_roll, axis=1, kind="stable")[:, :k_roll]
                + n_tilt * np.arange(len(per_roll))[:, None]).ravel()
        smask = inner[isel] if p.rank_on_inner else None
        # successive halving: all candidates for half the steps, the better half on
        n1 = p.init_iterations // 2 if p.init_halving else p.init_iterations
        Ts, sc = _batched_icp(T0[keep], rv[isel], rn[isel], tg, n1, p, smask,
                              eps=p.init_eps)
        if p.init_halving and p.init_iterations - n1 > 0:
            top = np.argsort(-sc, kind="stable")[:max(1, (len(sc) + 1) // 2)]
            Ts, sc = _batched_icp(Ts[top], rv[isel], rn[isel], tg, p.init_iterations - n1,
                                  p, smask, eps=p.init_eps)
            keep = keep[top]
        cands.append(Ts)
        scores.append(sc)
        targets += [full] * len(Ts)
        # direction groups: 3 neighbouring rolls each (PCA rolls: upright / upside down)
        groups.append(len(groups) * 100 + (keep // n_tilt) // 3)
    cands = np.concatenate(cands)
    scores = np.concatenate(scores)
    groups = np.concatenate(groups)
    order = []
    for g in np.unique(groups):              # the best few of every direction group
        ids = np.flatnonzero((groups == g) & (scores >= 0))
        order += list(ids[np.argsort(-scores[ids], kind="stable")[:p.init_keep]])
    if not order:
        raise _fail("not_a_face", "no start pose of the reference fits the scan")
    opts = dict(k_median=p.k_median, min_cutoff=p.min_cutoff, max_angle_deg=p.max_angle,
                trim=p.trim)
    ranked = []
    refined = {}
    # the scan side: every rank_stride-th scan vertex, against the whole reference
    side = np.arange(0, len(v), p.rank_stride)
    side = side[~target.boundary[side]]
    side_pts = v[side]
    ref_tree = reference.derived("kdtree", lambda r: KDTree(r.vertices))
    ref_rim = reference.derived("rim", lambda r: boundary_vertices(r.faces, len(r.vertices)))

    def scan_side(T, tg):
        return _scan_side_fraction(T, side_pts, tg.normals[side], ref_tree, rn, ref_rim, p)

    for tg in {id(targets[ci]): targets[ci] for ci in order}.values():   # batched per target
        # the best starts go on together: rigid steps on the coarse target, then
        # similarity steps (scale within scale_range) on the whole scan
        ids = [ci for ci in order if targets[ci] is tg]
        Tr, _ = _batched_icp(cands[ids], rv[rsel], rn[rsel], coarse[id(tg)],
                             p.refine_iterations, p, eps=p.refine_eps)
        Tr, _ = _batched_icp(Tr, rv[rsel], rn[rsel], tg, p.refine_iterations, p,
                             scale=True, scale_range=p.scale_range, cap=p.max_distance)
        refined.update(zip(ids, Tr))
    for ci in order:         # rank: reference inliers x (rank_two_sided) scan inliers
        T = refined[ci]
        m = _lcp(T, rv[rsel], rn[rsel], targets[ci], p)
        sc = m.inlier[inner[rsel]].mean() if p.rank_on_inner else m.inlier_fraction
        if p.rank_two_sided:
            sc *= scan_side(T, targets[ci])
        ranked.append((sc, T, targets[ci]))
    ranked.sort(key=lambda t: -t[0])
    # stages 1-2 from the best start; if the fit is implausible, from the next ones
    errors, fits = [], []
    for _, T0, tg in ranked[:1 + p.max_restarts]:
        try:
            fits.append(_global_stages(rv, rn, gsel, inner, tg, T0, p, opts,
                                       lambda T, tg=tg: scan_side(T, tg)) + (tg,))
            if not p.restart_best:
                break
        except ScanError as e:
            errors.append(e)
    if not fits:
        # every start failed: a plausible fit that lacks data says more than an
        # implausible one (scaled to a bound, stretched) from a better-ranked start
        short = [e for e in errors if e.reason == "too_little_data"]
        raise (short or errors)[0]
    # restart_best: the plausible fit with the most inliers
    T_r, T_a, G, it_rig, it_aff, frac, inner_frac, rms, scale, target = max(
        fits, key=lambda t: t[5])

    # 3. local affine per landmark patch (batched) -----------------------------------
    # optional coarser passes (pre_patch_radii) first; each pass starts from the
    # previous one and is regularised towards it; the last uses patch_radius.
    L = len(reference.landmarks)
    lopts = dict(max_distance=p.local_max_distance,
                 k_median=p.local_k_median if p.local_k_median > 0 else np.inf,
                 min_cutoff=p.min_cutoff, max_angle_deg=p.max_angle)
    centres = icp.apply_transform(G, reference.landmark_points)
    # each patch starts from its base: the global affine, or for the jawline (outside
    # the inner face the affine was fitted on, where it extrapolates) T_r when
    # jaw_base is "rigid"; the local affines stay relative to G (q_i = T_a,i G p_i)
    base = np.tile(np.eye(4), (L, 1, 1))
    if p.jaw_base == "rigid":
        jaw = np.char.startswith(np.asarray(reference.landmark_names, dtype=str), "jaw")
        base[jaw] = T_r @ np.linalg.inv(G)
    Tl = base.copy()
    geo = S["geodesic"]
    it_local = 0
    radii = tuple(p.pre_patch_radii) + (p.patch_radius,)
    for (pid, grp), radius in zip(S["patches"], radii):
        x0 = icp.apply_transform(G, rv[pid])
        xn0 = icp.transform_normals(G, rn[pid])
        x, xn = _move_patches(Tl, grp, x0, xn0)
        c_now = np.einsum("lij,lj->li", Tl[:, :3, :3], centres) + Tl[:, :3, 3]
        # patches with little data (holes, border) are held closer to the start
        lam = p.local_regularization
        if p.coverage_power:
            _, frac_start = _truncated_residual(icp.match(target, x, xn, **lopts), grp, L,
                                                p.residual_cap)
            lam = lam / np.maximum(frac_start, 0.1) ** p.coverage_power
        Tn, m, it = icp.grouped_affine_icp(
            x, xn, target, grp, L, centres=c_now, radius=radius,
            regularization=lam, point_weight=p.local_point_weight,
            n_iter=p.local_iterations, tol=p.tol, **lopts)
        Tl = Tn @ Tl
        it_local += it
    # last patches at their base transform
    xb0, xbn0 = _move_patches(base, grp, x0, xn0)
    m0 = icp.match(target, xb0, xbn0, **lopts)
    res0, frac0 = _truncated_residual(m0, grp, L, p.residual_cap)
    res1, frac1 = _truncated_residual(m, grp, L, p.residual_cap)
    q_glob = np.einsum("lij,lj->li", base[:, :3, :3], centres) + base[:, :3, 3]
    q_loc = np.einsum("lij,lj->li", Tl[:, :3, :3], centres) + Tl[:, :3, 3]
    shift = np.linalg.norm(q_loc - q_glob, axis=1)
    use = (res1 < res0) & (shift <= p.local_max_shift) & np.isfinite(q_loc).all(1)
    Tl[~use] = base[~use]
    q = np.where(use[:, None], q_loc, q_glob)
    res = np.where(use, res1, res0)
    frac_l = np.where(use, frac1, frac0)
    if p.blend_sigma > 0:
        # 3b. each landmark's local affine becomes the support-weighted average of its
        # own and its neighbours' (Gaussian in reference distance, blend_sigma): a
        # landmark in a hole (eyes) or on a smooth area (brows), whose own patch
        # hardly constrains its fit, takes the motion of well-supported neighbours.
        # Support = patch inlier fraction x (1 - residual / cap); a rejected local
        # fit (identity = the global transform) counts half.
        if geo is None:
            P = np.asarray(reference.landmark_points, float)
            d2 = ((P[:, None] - P[None]) ** 2).sum(-1)
        else:                                       # along the surface (inf: weight 0)
            d2 = geo[:, reference.landmarks] ** 2
        sup = (np.where(use, frac1, 0.5 * frac0)
               * np.clip(1.0 - res / p.residual_cap, 0.05, 1.0) + 1e-6)
        W = np.exp(-d2 / (2 * p.blend_sigma ** 2)) * sup[None, :]
        W[np.arange(L), np.arange(L)] *= p.blend_self
        W /= W.sum(1, keepdims=True)
        Tl = np.einsum("ij,jab->iab", W, Tl)        # affine combination: still affine
        q = np.einsum("lij,lj->li", Tl[:, :3, :3], centres) + Tl[:, :3, 3]
        xb, xnb = _move_patches(Tl, grp, x0, xn0)
        res, frac_l = _truncated_residual(icp.match(target, xb, xnb, **lopts), grp, L,
                                          p.residual_cap)
    conf = np.clip(frac_l * (1.0 - res / p.residual_cap), 0.0, 1.0)
    return LandmarkResult(
        landmarks=q, residual=res, confidence=conf, rigid=T_r, affine=T_a, local=Tl,
        local_used=use, rms=rms, inlier_fraction=frac, inner_inlier_fraction=inner_frac,
        scale=scale,
        n_iterations=dict(rigid=it_rig, affine=it_aff,
                          local=it_local))
