"""Stage 0 of the landmark stage: the start pose of the reference on the scan
(DESIGN.md §2.2).

The scan's view direction (its vector area, ``sum n dA``, points towards the
scanner; the normal orientation comes from the scan lying in front of its
centroid) is matched by the reference's forward direction; candidate rolls about
it (around the scan's longest axis across the view when it is elongated, else
all round), and yaws/pitches of the face; for each rotation the best translation
on a grid is found on a chessboard distance field of the scan (chamfer score);
the best few per roll are refined by batched rigid point-to-plane ICP
(successive halving, on a subsample of the scan with approximate nearest
vertices), ranked by the fraction of reference points that fit (largest common
pointset), and the best per direction group get a short batched similarity ICP
on the whole scan; they are then ranked two-sidedly (reference points that fit x
scan points under the reference that it explains: a face shrunk onto a forehead
fits one way only).
"""
from dataclasses import dataclass

import numpy as np

from stages.geometry import icp
from stages.geometry.mesh import boundary_vertices
from stages.geometry.nearest import KDTree
from stages.geometry.rays import RayScene

from ._common import _fail, _rotation_between, _vector_area


@dataclass(frozen=True, eq=False)
class ScanFrame:
    """The cleaned scan as the landmark stage sees it.

    Attributes
    ----------
    vertices : (n, 3) float
        Scan vertices, mm.
    faces : (m, 3) int
    used : (k, 3) float
        The vertices that are in a triangle, mm.
    size : float
        RMS radius of ``used`` about its centroid, mm.
    target : stages.geometry.icp.Target
        The scan as an ICP target (normals, boundary, tree).
    view : (3,) float
        Unit vector area of the scan (towards the scanner, up to the normals' sign).
    """

    vertices: np.ndarray
    faces: np.ndarray
    used: np.ndarray
    size: float
    target: object
    view: np.ndarray


@dataclass(frozen=True, eq=False)
class Starts:
    """Start poses after the start search's batched ICP (C candidates).

    Attributes
    ----------
    poses : (C, 4, 4) float
        Reference -> scan, mm.
    scores : (C,) float
        Fraction of reference points matched within ``face_inlier_distance``
        (-1: implausible scale).
    targets : list of C stages.geometry.icp.Target
        The scan target of each pose (the scan or its normals flipped).
    groups : (C,) int
        Direction group (orientation x 3 neighbouring rolls).
    coarse : dict
        ``id(target)`` -> its coarse target (every ``init_stride``-th vertex).
    """

    poses: np.ndarray
    scores: np.ndarray
    targets: list
    groups: np.ndarray
    coarse: dict


def scan_frame(v, f, reference_vertices, p):
    """The scan's used vertices, size and view direction, with the size check.

    Raises ScanError ``too_little_data`` (fewer than ``min_vertices`` in a
    triangle), ``units`` (RMS radius outside ``size_ratio_range`` times the
    reference's) or ``not_a_face`` (vector area ~0: closed, or no view direction)."""
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    vs = v[used]
    if len(vs) < p.min_vertices:
        raise _fail("too_little_data", f"only {len(vs)} scan vertices are in a face")
    rv = reference_vertices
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
    return ScanFrame(vertices=v, faces=f, used=vs, size=size, target=target,
                     view=va / np.linalg.norm(va))


def start_poses(scan, rv, rn, frame, S, p):
    """Stage 0 up to the batched ICP of the starts: rotations x chamfer translations,
    the best few per roll refined (successive halving), for each normal orientation.

    ``frame``: the reference's (forward, up) unit directions; ``S``: the reference
    samples (:func:`stages.registration.landmarks._samples._samples`). Returns :class:`Starts`."""
    v, target, view = scan.vertices, scan.target, scan.view
    # outward normals: the scan lies in front of its centroid along them
    convex = float(np.mean(np.einsum("ij,ij->i", v - v.mean(0), target.normals)))
    if abs(convex) < p.orientation_margin * scan.size and p.both_orientations:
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
        Ts, sc, keep, n_tilt = _search_orientation(scan.used, sign * view, tg, rv, rn,
                                                   frame, S, p)
        cands.append(Ts)
        scores.append(sc)
        targets += [full] * len(Ts)
        # direction groups: 3 neighbouring rolls each (PCA rolls: upright / upside down)
        groups.append(len(groups) * 100 + (keep // n_tilt) // 3)
    return Starts(poses=np.concatenate(cands), scores=np.concatenate(scores),
                  targets=targets, groups=np.concatenate(groups), coarse=coarse)


def _search_orientation(vs, vw, tg, rv, rn, frame, S, p):
    """Start search for one normal orientation (view ``vw``) on the coarse target
    ``tg``: returns the poses, scores, their candidate ids and yaw x pitch count."""
    ref_fwd, ref_up = frame
    inner, isel, csel = S["inner"], S["isel"], S["csel"]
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
    return Ts, sc, keep, n_tilt


def best_per_group(starts, p):
    """Candidate ids: the ``init_keep`` best-scored of every direction group.

    Raises ScanError ``not_a_face`` when no start has a plausible scale."""
    scores, groups = starts.scores, starts.groups
    order = []
    for g in np.unique(groups):              # the best few of every direction group
        ids = np.flatnonzero((groups == g) & (scores >= 0))
        order += list(ids[np.argsort(-scores[ids], kind="stable")[:p.init_keep]])
    if not order:
        raise _fail("not_a_face", "no start pose of the reference fits the scan")
    return order


class ScanSide:
    """The scan's side of the two-sided score: ``scan_side(T, target)`` is the fraction
    of the scan (every ``rank_stride``-th vertex off the boundary) under the reference
    moved by T that it explains (:func:`_scan_side_fraction`);
    ``scan_side.free_space(points, normals, target)`` the fraction of moved reference
    points in the scanner's free space (:func:`_free_space_fraction`; the scan's ray
    scene is built on first use). ``on(target)``: both bound to one target."""

    def __init__(self, scan, reference, p):
        self._scan, self._p = scan, p
        self._rn = np.asarray(reference.normals, float)
        side = np.arange(0, len(scan.vertices), p.rank_stride)
        self._side = side[~scan.target.boundary[side]]
        self._side_pts = scan.vertices[self._side]
        self._ref_tree = reference.derived("kdtree", lambda r: KDTree(r.vertices))
        self._ref_rim = reference.derived("rim",
                                          lambda r: boundary_vertices(r.faces, len(r.vertices)))
        self._scene = None

    def __call__(self, T, tg):
        return _scan_side_fraction(T, self._side_pts, tg.normals[self._side], self._ref_tree,
                                   self._rn, self._ref_rim, self._p)

    def free_space(self, points, normals, tg):
        if self._scene is None:
            self._scene = RayScene(self._scan.vertices, self._scan.faces)
        return _free_space_fraction(points, normals, tg, self._scene, self._p.free_space_mm)

    def on(self, tg):
        return _OnTarget(self, tg)


class _OnTarget:
    """A :class:`ScanSide` bound to one target: ``(T)`` and ``free_space(points, normals)``."""

    def __init__(self, scan_side, tg):
        self._s, self._tg = scan_side, tg

    def __call__(self, T):
        return self._s(T, self._tg)

    def free_space(self, points, normals):
        return self._s.free_space(points, normals, self._tg)


def rank_starts(starts, order, rv, rn, S, p, scan_side):
    """Refine the chosen starts (batched per target: rigid steps on the coarse target,
    then similarity steps, scale within ``scale_range``, on the whole scan) and rank
    them: reference inliers x (``rank_two_sided``) scan inliers.

    Returns [(score, T (4, 4), target)], best first."""
    inner, rsel = S["inner"], S["rsel"]
    cands, targets = starts.poses, starts.targets
    refined = {}
    for tg in {id(targets[ci]): targets[ci] for ci in order}.values():   # batched per target
        ids = [ci for ci in order if targets[ci] is tg]
        Tr, _ = _batched_icp(cands[ids], rv[rsel], rn[rsel], starts.coarse[id(tg)],
                             p.refine_iterations, p, eps=p.refine_eps)
        Tr, _ = _batched_icp(Tr, rv[rsel], rn[rsel], tg, p.refine_iterations, p,
                             scale=True, scale_range=p.scale_range, cap=p.max_distance)
        refined.update(zip(ids, Tr))
    ranked = []
    for ci in order:
        T = refined[ci]
        m = _lcp(T, rv[rsel], rn[rsel], targets[ci], p)
        sc = m.inlier[inner[rsel]].mean() if p.rank_on_inner else m.inlier_fraction
        if p.rank_two_sided:
            sc *= scan_side(T, targets[ci])
        ranked.append((sc, T, targets[ci]))
    ranked.sort(key=lambda t: -t[0])
    return ranked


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


def _free_space_fraction(points, normals, target, scene, depth_mm, facing=0.3):
    """Fraction of ``points`` (k, 3) (the moved reference, mm; unit ``normals``) that
    face the scanner and lie more than ``depth_mm`` in front of the scan surface
    along the line of sight: where the scanner saw through to the surface behind,
    so nothing can be (the view direction: the target's mean normal, i.e. the
    scan's vector area up to the normals' orientation). A reference point without
    scan data, or behind the surface, is only unexplained; one facing the scanner
    (normal . view > ``facing``: not a grazing or back side, whose line of sight
    the surface itself may block) in free space contradicts the measurement (a
    face shrunk onto a cheek floats its nose there). ``scene``: the scan's
    :class:`stages.geometry.rays.RayScene`."""
    if len(points) == 0:
        return 0.0
    view = target.normals.mean(0)
    view = view / max(np.linalg.norm(view), 1e-12)
    front = normals @ view > facing
    _, t = scene.first_hits_t(points[front], np.broadcast_to(-view, points[front].shape))
    return float(np.sum(np.isfinite(t) & (t > depth_mm)) / len(points))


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
