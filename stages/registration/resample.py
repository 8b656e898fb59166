"""Resampling the warped scan in the reference topology by normal ray casting
(DESIGN.md §2.4, paper §2 step 3).

For every reference vertex p with unit normal n, the line p + t·n,
t ∈ [−t_max, t_max], is intersected with the **warped** scan; the hit with the
smallest |t| whose triangle normal agrees with n (angle ≤ ``max_angle``) is
kept, as (triangle, barycentric coordinates). The same triangle and
coordinates applied to the **unwarped** scan give the registered vertex in the
scan's own frame. Vertices without an acceptable hit are *missing*.

Ray engine: Embree (point-cloud-utils, :mod:`stages.geometry.rays`). Each line is cast from p along +n and
along −n (first hits; a hit whose normal disagrees is stepped over while
|t| ≤ t_max). Embree works in float32 and can miss a line through an edge or a
vertex: every hit is re-intersected in float64 (Möller–Trumbore on the hit
triangle), and lines without a hit are tested exactly against the triangles
around the nearest scan vertices.

Two rules beyond the paper (``border_distance``, ``backface_distance``; 0
turns them off) keep vertices the scan does cover: a vertex at the rim of a
hole or of the scan, whose line passes just beside the surface, takes the
closest point within ``border_distance``; a vertex on the back of a thin sheet
the scanner saw from the front (inner eyelid, inner lip: the reference normal
opposes the scan's) takes the opposing surface within ``backface_distance``.
Everything farther is missing. A warp that does not lay the scan on the
reference (median |t| above ``max_residual``) fails the scan (``poor_fit``).

Not in the paper, a check of the place (``max_bend``, ``min_patch_scale``;
:func:`placement`): landmarks put on the wrong part of a head (the reference's
face laid upside down on a forehead, or shrunk onto a cheek) can still pass
``poor_fit``, because the thin-plate spline bends the scan under the landmarks
into a face-like shape. Two symptoms of that bending agree only there: the warp
moves the registered surface by more than ``max_bend`` mm (95th percentile)
beyond the best affine map from the scan to the reference, and the landmark
stage had to squash some landmark patch's local affine map to less than
``min_patch_scale`` of its size. Together they fail the scan (``wrong_place``).

``method="refined"`` (not in the paper) first moves the reference towards the
warped scan by a few rounds of smooth non-rigid ICP — a Gaussian radial-basis
displacement field on farthest-point reference nodes, fitted by ridge-regularised
least squares to point-to-plane closest points (distance, normal and border
rejection) — and casts the rays from the moved reference. It is measured
beside the paper's method by ``benchmarks/registration.py``.
"""
from dataclasses import dataclass

import numpy as np

from stages.errors import ScanError
from stages.geometry.mesh import _cross, boundary_vertices, face_normals, vertex_normals
from stages.geometry.nearest import KDTree
from stages.geometry.rays import RayScene
from stages.geometry.surface import closest_on_triangles
from stages.params import StageParams

VERSION = "7"   # 7: the place check (wrong_place); 6: the rims' closest points by geometry.surface.closest_on_triangles

METHODS = ("paper", "refined")


@dataclass(frozen=True)
class ResampleParams(StageParams):
    """Parameters of the resample stage.

    Attributes
    ----------
    t_max : float
        Largest |t| (mm) of an accepted hit along the reference normal.
    max_angle : float
        Largest angle (degrees) between the hit triangle's normal and the
        reference normal.
    border_distance : float
        A vertex whose line misses the scan but which lies within this distance
        (mm) of it (the rim of a hole or of the scan) takes the closest point;
        0 = rays only (the paper).
    backface_distance : float
        A vertex without an agreeing hit but within this distance (mm) of an
        opposing surface (the reference vertex lies on the back of a thin sheet
        the scanner saw from the front: inner eyelid, inner lip) takes it; 0 =
        off (the paper).
    max_residual : float
        When the median |t| of the ray hits exceeds this (mm), the warped scan
        does not lie on the reference (wrong landmarks, not a face): the scan
        fails with ``poor_fit``. 0 disables the check.
    max_bend : float
        The place check (:func:`placement`): the largest 95th percentile (mm) of the
        warp's displacement of the registered surface beyond the best affine map from
        the scan to the reference, when a landmark patch is also squashed below
        ``min_patch_scale``; both beyond their limits fail the scan with
        ``wrong_place``. 0 disables the check.
    min_patch_scale : float
        The smallest singular value of a landmark patch's local affine map (the
        landmark stage's ``local``) that the place check accepts as a face's own
        shape.
    method : str
        ``paper`` (rays from the reference itself) or ``refined`` (rays from the
        reference after a smooth non-rigid ICP onto the warped scan).
    refine_iterations : int
        Rounds of the non-rigid ICP (``refined`` only).
    refine_nodes : int
        Number of RBF nodes of the displacement field (``refined`` only).
    refine_sigma : float
        Width (mm) of the Gaussian RBF of the displacement field.
    refine_smooth : float
        Ridge regularisation of the RBF weights (relative to the data weight).
    refine_max_distance : float
        Pairs farther apart than this (mm) are rejected during refinement.
    """

    t_max: float = 10.0
    max_angle: float = 60.0
    border_distance: float = 3.0
    backface_distance: float = 2.0
    max_residual: float = 1.3
    max_bend: float = 8.0
    min_patch_scale: float = 0.4
    method: str = "paper"
    refine_iterations: int = 4
    refine_nodes: int = 200
    refine_sigma: float = 15.0
    refine_smooth: float = 0.05
    refine_max_distance: float = 6.0

    def __post_init__(self):
        if not (np.isfinite(self.t_max) and self.t_max > 0):
            raise ValueError(f"ResampleParams.t_max must be > 0, got {self.t_max!r}")
        if not (0 < self.max_angle <= 180):
            raise ValueError(f"ResampleParams.max_angle must be in (0, 180], got {self.max_angle!r}")
        if self.method not in METHODS:
            raise ValueError(f"ResampleParams.method must be one of {METHODS}, got {self.method!r}")
        if self.refine_iterations < 0 or self.refine_nodes < 4:
            raise ValueError("ResampleParams.refine_iterations must be >= 0 and refine_nodes >= 4")
        if self.max_residual < 0:
            raise ValueError(f"ResampleParams.max_residual must be >= 0, got {self.max_residual!r}")
        if self.max_bend < 0 or not (0 <= self.min_patch_scale <= 1):
            raise ValueError("ResampleParams.max_bend must be >= 0 and min_patch_scale in [0, 1]")
        if self.border_distance < 0 or self.backface_distance < 0:
            raise ValueError("ResampleParams.border_distance and backface_distance must be >= 0")
        if not (self.refine_sigma > 0 and self.refine_smooth >= 0 and self.refine_max_distance > 0):
            raise ValueError("ResampleParams.refine_sigma and refine_max_distance must be > 0, "
                             "refine_smooth >= 0")


@dataclass(frozen=True, eq=False)
class ResampleResult:
    """Result of :func:`resample` (V = number of reference vertices).

    Attributes
    ----------
    registered : (V, 3) float
        Registered vertices in the scan's own frame (mm): the hit's triangle and
        barycentrics applied to the unwarped scan; missing vertices from
        ``fill`` (or NaN).
    valid : (V,) bool
        Vertices with an accepted hit.
    triangle : (V,) int
        Hit triangle of the scan (-1 when missing).
    barycentric : (V, 3) float
        Barycentric coordinates in ``triangle`` (0 when missing).
    distance : (V,) float
        Signed ray parameter t (mm) of the hit along the reference normal, in
        the warped frame (NaN when missing).
    origins : (V, 3) float
        Ray origins (the reference, or the refined reference), warped frame, mm.
    kind : (V,) int8
        0 missing, 1 ray hit, 2 rim vertex taken from the closest point, 3 back
        of a thin sheet.
    """

    registered: np.ndarray
    valid: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    distance: np.ndarray
    origins: np.ndarray
    kind: np.ndarray

    @property
    def coverage(self):
        """Fraction of valid vertices."""
        return float(self.valid.mean())


# ----------------------------------------------------------------------------- geometry helpers


def _line_triangle(origins, dirs, tri, eps=1e-9):
    """Exact (float64) line/triangle intersection, Möller–Trumbore, vectorised.

    origins, dirs : (k, 3); tri : (k, 3, 3). Returns t (k,), barycentric (k, 3)
    (weights of the three corners, clipped to the triangle) and ok (k,)
    (non-parallel and inside within ``eps`` in barycentric units).
    """
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    pv = _cross(dirs, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    good = np.abs(det) > 1e-12
    inv = np.where(good, 1.0 / np.where(good, det, 1.0), 0.0)
    tv = origins - tri[:, 0]
    u = np.einsum("ij,ij->i", tv, pv) * inv
    qv = _cross(tv, e1)
    v = np.einsum("ij,ij->i", dirs, qv) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    bary = np.stack([1.0 - u - v, u, v], axis=1)
    ok = good & (bary >= -eps).all(1)
    bary = np.clip(bary, 0.0, None)
    s = bary.sum(1, keepdims=True)
    bary = np.where(s > 0, bary / np.where(s > 0, s, 1.0), bary)
    return t, bary, ok


def _incident_triangles(faces, n_vertices):
    """CSR of the triangles around each vertex: (starts (n+1,), triangle ids)."""
    flat = faces.ravel()
    order = np.argsort(flat, kind="stable")
    starts = np.searchsorted(flat[order], np.arange(n_vertices + 1))
    return starts, order // 3


def _candidates(query_rows, nearest, starts, tri_ids):
    """Unique pairs (row, triangle) of the triangles around each row's nearest vertices."""
    rows, fcs = [], []
    for j in range(nearest.shape[1]):
        vv = nearest[:, j]
        ok = vv < len(starts) - 1
        vv, rr = vv[ok], query_rows[ok]
        cnt = starts[vv + 1] - starts[vv]
        pos = np.repeat(starts[vv] - np.r_[0, np.cumsum(cnt)[:-1]], cnt) + np.arange(cnt.sum())
        rows.append(np.repeat(rr, cnt))
        fcs.append(tri_ids[pos])
    if not rows:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    m = len(tri_ids) // 3                      # triangles (each listed at its 3 corners)
    key = np.unique(np.concatenate(rows) * m + np.concatenate(fcs))
    return key // m, key % m                   # unique pairs, by row then triangle


# ----------------------------------------------------------------------------- ray casting

class _BestHits:
    """The best hit found so far of each of V lines origins + t·normals (mutable state
    of :func:`cast_normals`): face ``f`` (V,) int (-1 = none), signed ``t`` (V,) mm
    (inf = none), barycentric ``b`` (V, 3), ``kind`` (V,) int8 (see :func:`cast_normals`)."""

    def __init__(self, origins, normals, tri_all, fnormals, t_max, cos_min):
        V = len(origins)
        self.origins, self.normals, self.tri_all, self.fnormals = origins, normals, tri_all, fnormals
        self.t_max, self.cos_min = t_max, cos_min
        self.t = np.full(V, np.inf)
        self.f = np.full(V, -1, np.int64)
        self.b = np.zeros((V, 3))
        self.kind = np.zeros(V, np.int8)

    def consider(self, ray_idx, face_idx, facing=1.0, tlim=None, code=1, eps=1e-9, hits=None):
        """Exact re-intersection of candidate (ray, face) pairs; keep the smallest |t| per ray.

        facing = 1: the triangle's normal must agree with n; -1: oppose it. Hits
        Embree reported get a small tolerance ``eps`` (float32 hits on an edge).
        ``tlim`` (mm, default ``t_max``): largest |t|. ``hits``: the pairs' (t,
        barycentric, ok) of :func:`_line_triangle`, if already computed. Returns t
        of every pair."""
        tlim = self.t_max if tlim is None else tlim
        if len(ray_idx) == 0:
            return np.zeros(0)
        if hits is None:
            hits = _line_triangle(self.origins[ray_idx], self.normals[ray_idx],
                                  self.tri_all[face_idx], eps)
        t_all, b, ok = hits
        cosang = facing * np.einsum("ij,ij->i", self.fnormals[face_idx], self.normals[ray_idx])
        ok = ok & (np.abs(t_all) <= tlim) & (cosang >= self.cos_min)
        ray_idx, face_idx, t, b = ray_idx[ok], face_idx[ok], t_all[ok], b[ok]
        if len(ray_idx) == 0:
            return t_all
        order = np.lexsort((np.abs(t), ray_idx))  # per ray, smallest |t| first
        ray_idx, face_idx, t, b = ray_idx[order], face_idx[order], t[order], b[order]
        first = np.r_[True, ray_idx[1:] != ray_idx[:-1]]
        r, f, t, b = ray_idx[first], face_idx[first], t[first], b[first]
        better = np.abs(t) < np.abs(self.t[r])
        r, f, t, b = r[better], f[better], t[better], b[better]
        self.t[r], self.f[r], self.b[r] = t, f, b
        self.kind[r] = code
        return t_all

    def closest(self, rows, fcs, d, b, facing, dlim, code):
        """Of the closest points (distance d, barycentric b) of candidate (ray, face)
        pairs, the nearest within dlim (mm) with normal agreeing/opposing, for rays
        still without a hit."""
        if len(rows) == 0 or dlim <= 0:
            return
        keep = self.f[rows] < 0
        rows, fcs, d, b = rows[keep], fcs[keep], d[keep], b[keep]
        ok = (d <= dlim) & (facing * np.einsum("ij,ij->i", self.fnormals[fcs],
                                               self.normals[rows]) >= self.cos_min)
        rows, fcs, d, b = rows[ok], fcs[ok], d[ok], b[ok]
        if len(rows) == 0:
            return
        order = np.lexsort((d, rows))
        rows, fcs, b = rows[order], fcs[order], b[order]
        first = np.r_[True, rows[1:] != rows[:-1]]
        rows, fcs, b = rows[first], fcs[first], b[first]
        pts = np.einsum("ij,ijk->ik", b, self.tri_all[fcs])
        self.f[rows], self.b[rows] = fcs, b
        self.t[rows] = np.einsum("ij,ij->i", pts - self.origins[rows], self.normals[rows])
        self.kind[rows] = code


def _embree_hits(best, intersector, origins, normals, t_max):
    """Embree: first hits along +n and along -n from the origin; a hit rejected by its
    normal is stepped over (re-cast from just beyond it) while |t| <= t_max. Updates
    ``best``; returns every (ray, face) pair Embree reported ((k,) int each)."""
    V = len(origins)
    seen_r, seen_f = [], []
    for sgn in (1.0, -1.0):
        idx = np.arange(V)
        o = origins
        for _ in range(4):
            if len(idx) == 0:
                break
            f = intersector.first_hits(o, sgn * normals[idx])
            hit = f >= 0
            idx, f = idx[hit], f[hit]
            if len(idx) == 0:
                break
            seen_r.append(idx)
            seen_f.append(f)
            t = best.consider(idx, f, eps=1e-5)
            again = (np.abs(t) < t_max) & (best.f[idx] != f)
            idx, t = idx[again], t[again]
            o = origins[idx] + (t + sgn * 1e-4)[:, None] * normals[idx]
    ri = np.concatenate(seen_r) if seen_r else np.zeros(0, np.int64)
    fi = np.concatenate(seen_f) if seen_f else np.zeros(0, np.int64)
    return ri, fi


def _exact_fallbacks(best, miss, embree_pairs, mesh_vertices, faces, tree, t_max,
                     border_distance, backface_distance):
    """For the lines ``miss`` (k,) without a hit: the exact test against the triangles
    around the 6 scan vertices nearest to the origin (lines through an edge or a
    vertex that Embree missed), then the back of a thin sheet and the rim rules.
    Updates ``best``."""
    origins, normals, tri_all = best.origins, best.normals, best.tri_all
    ri, fi = embree_pairs
    starts, tri_ids = _incident_triangles(faces, len(mesh_vertices))
    k, n = min(6, len(mesh_vertices)), len(mesh_vertices)
    lim = max(border_distance, backface_distance)      # reach of the rim rules
    dist, nv = tree.query(origins[miss], k=k, distance_upper_bound=max(t_max, lim + 2.0))
    dist, nv = dist.reshape(len(miss), k), nv.reshape(len(miss), k)
    rows, fcs = _candidates(miss, np.where(dist <= t_max, nv, n), starts, tri_ids)
    hits = _line_triangle(origins[rows], normals[rows], tri_all[fcs])
    best.consider(rows, fcs, hits=hits)
    # the back of a thin sheet (inner eyelid, inner lip) seen from the front
    if backface_distance > 0:
        sel = best.f[ri] < 0
        best.consider(ri[sel], fi[sel], facing=-1.0, tlim=backface_distance, code=3, eps=1e-5)
        open_ = best.f[rows] < 0
        best.consider(rows[open_], fcs[open_], facing=-1.0, tlim=backface_distance, code=3,
                      hits=tuple(a[open_] for a in hits))
    # rims: the closest point on the triangles around the 4 nearest scan vertices
    # within the rule's reach (+ 2 mm) of the origin
    open_ = best.f[miss] < 0
    if open_.any() and lim > 0:
        near = np.where(dist[open_, :4] <= lim + 2.0, nv[open_, :4], n)
        rows, fcs = _candidates(miss[open_], near, starts, tri_ids)
        tri = tri_all[fcs]
        q, b = closest_on_triangles(origins[rows], tri[:, 0], tri[:, 1], tri[:, 2],
                                    barycentric=True)
        d = np.linalg.norm(origins[rows] - q, axis=1)
        best.closest(rows, fcs, d, b, 1.0, border_distance, 2)
        best.closest(rows, fcs, d, b, -1.0, backface_distance, 3)


def cast_normals(mesh_vertices, faces, origins, normals, t_max, max_angle, border_distance=0.0,
                 backface_distance=0.0, intersector=None, tree=None, fnormals=None):
    """Nearest acceptable hit of the lines origins + t·normals, |t| ≤ t_max (DESIGN.md §2.4).

    Embree (float32) hits are re-intersected exactly in float64. Lines Embree
    reports no hit for are tested exactly against the triangles around the 6
    scan vertices nearest to the origin (Embree misses some lines through an
    edge or a vertex). With ``border_distance`` > 0, a line that still has no
    hit but whose origin lies within ``border_distance`` mm of a triangle with
    an agreeing normal (a vertex at the rim of a hole or of the scan, whose
    line passes just beside the surface) takes that closest point. With
    ``backface_distance`` > 0, a line still without a hit may take the nearest
    hit or closest point on an opposing triangle within that distance.

    Parameters
    ----------
    mesh_vertices : (n, 3) float
        The mesh to hit (the warped scan), mm.
    faces : (m, 3) int
    origins, normals : (V, 3) float
        Line origins (mm) and unit directions.
    t_max : float
        mm.
    max_angle : float
        Degrees; the hit triangle's oriented normal must be within this of n.
    border_distance : float
        mm; 0 disables the closest-point fallback.
    backface_distance : float
        mm. A line with no hit on an agreeing triangle may take a hit (or the
        closest point) on an *opposing* triangle within this distance: the
        reference vertex is on the back of a thin sheet the scanner saw from
        the front (inner eyelid, inner lip). 0 disables.
    intersector, tree, fnormals : optional
        A prebuilt stages.geometry.rays.RayScene and stages.geometry.nearest.KDTree of mesh_vertices,
        and oriented unit face normals (m, 3), to reuse between calls.

    Returns
    -------
    triangle : (V,) int
        -1 = no hit.
    barycentric : (V, 3) float
    t : (V,) float
        Signed distance along the line (NaN = no hit); for a closest-point
        fallback, the signed normal offset of that point.
    kind : (V,) int8
        0 no hit, 1 ray hit, 2 closest-point fallback at a rim, 3 back of a
        thin sheet.
    """
    if fnormals is None:
        fnormals, _ = face_normals(mesh_vertices, faces)
    if intersector is None:
        intersector = RayScene(mesh_vertices, faces)
    if tree is None:
        tree = KDTree(mesh_vertices)
    best = _BestHits(origins, normals, mesh_vertices[faces], fnormals, t_max,
                     np.cos(np.deg2rad(max_angle)))
    embree_pairs = _embree_hits(best, intersector, origins, normals, t_max)
    miss = np.flatnonzero(best.f < 0)
    if len(miss):
        _exact_fallbacks(best, miss, embree_pairs, mesh_vertices, faces, tree, t_max,
                         border_distance, backface_distance)
    best.t[best.f < 0] = np.nan
    best.b[best.f < 0] = 0.0
    return best.f, best.b, best.t, best.kind


# ----------------------------------------------------------------------------- refinement

def _farthest_points(points, k, seed_index=0):
    """Indices (k,) of a farthest-point sample of (n, 3) points."""
    k = min(k, len(points))
    idx = np.empty(k, np.int64)
    idx[0] = seed_index
    d = np.linalg.norm(points - points[seed_index], axis=1)
    for i in range(1, k):
        idx[i] = int(np.argmax(d))
        np.minimum(d, np.linalg.norm(points - points[idx[i]], axis=1), out=d)
    return idx


def _sqdist(a, b):
    d2 = (np.einsum("ij,ij->i", a, a)[:, None] + np.einsum("ij,ij->i", b, b)[None, :]
          - 2.0 * a @ b.T)
    return np.maximum(d2, 0.0, out=d2)


def refine_reference(reference_vertices, reference_normals, scan_vertices, scan_faces, params,
                     tree=None, data_stride=3):
    """Smooth non-rigid ICP of the reference onto the (warped) scan.

    The displacement field is d(x) = Σ_k c_k exp(−||x − x_k||² / 2σ²) on
    ``params.refine_nodes`` farthest-point nodes x_k of the reference, fitted
    each round by ridge-regularised least squares to point-to-plane targets:
    every ``data_stride``-th moved reference vertex goes to its projection on
    the tangent plane of the nearest scan vertex; pairs are rejected by
    distance (> refine_max_distance or > 3 × median), normal (> 60°) and the
    scan border.

    Parameters
    ----------
    reference_vertices, reference_normals : (V, 3) float
        mm and unit normals.
    scan_vertices : (n, 3) float
        mm (warped frame).
    scan_faces : (m, 3) int
    params : ResampleParams

    Returns
    -------
    moved : (V, 3) float
        The refined reference, mm.
    normals : (V, 3) float
        The reference normals (the displacement is small and smooth).
    """
    from scipy.linalg import cho_factor, cho_solve

    X = reference_vertices
    if tree is None:
        tree = KDTree(scan_vertices)
    snormals = vertex_normals(scan_vertices, scan_faces)
    border = boundary_vertices(scan_faces, len(scan_vertices))
    pool = X[::4]                                            # FPS on a quarter: 4x faster
    nodes = pool[_farthest_points(pool, params.refine_nodes)]
    s2 = 2.0 * params.refine_sigma ** 2
    di = np.arange(0, len(X), data_stride)
    Xd, Nd = X[di], reference_normals[di]
    Phi = np.exp(-_sqdist(Xd, nodes) / s2)                  # (D, K)
    Knn = np.exp(-_sqdist(nodes, nodes) / s2)
    coef = np.zeros((len(nodes), 3))
    moved = Xd.copy()
    cos_min = np.cos(np.deg2rad(60.0))
    sign = None
    for _ in range(params.refine_iterations):
        dist, nn = tree.query(moved, k=1)
        sn = snormals[nn]
        if sign is None:
            sign = 1.0 if np.median(np.einsum("ij,ij->i", sn, Nd)) >= 0 else -1.0
        sn = sn * sign
        ok = (~border[nn]) & (np.einsum("ij,ij->i", sn, Nd) >= cos_min)
        if not ok.any():
            break
        lim = min(params.refine_max_distance, 3.0 * max(float(np.median(dist[ok])), 0.5))
        ok &= dist <= lim
        if ok.sum() < len(nodes):
            break
        off = np.einsum("ij,ij->i", scan_vertices[nn] - moved, sn)
        target = moved + off[:, None] * sn                   # tangent-plane projection
        A = Phi[ok]
        w = float(ok.sum())
        lhs = A.T @ A + (params.refine_smooth * w / len(nodes)) * Knn
        lhs[np.diag_indices_from(lhs)] += 1e-8 * w
        coef = cho_solve(cho_factor(lhs), A.T @ (target[ok] - Xd[ok]))
        moved = Xd + Phi @ coef
    full = X + np.exp(-_sqdist(X, nodes) / s2) @ coef
    return full, np.asarray(reference_normals, np.float64)


# ----------------------------------------------------------------------------- the place check

def placement(scan_points, reference_points, local=None):
    """How far a registration had to bend the scan, and squash the reference, to fit.

    Parameters
    ----------
    scan_points : (k, 3) float
        Registered vertices in the scan's frame (mm).
    reference_points : (k, 3) float
        The same points of the scan's surface after the warp (reference frame), mm.
    local : (L, 4, 4) float, optional
        The landmark stage's local affine maps T_a,i (relative to the global fit).

    Returns
    -------
    bend : float
        95th percentile (mm, reference frame) of | A s + b − p | over the points,
        (A, b) the least-squares affine map from ``scan_points`` to
        ``reference_points``: the thin-plate spline's non-affine part.
    patch_scale : float
        The smallest singular value of the local maps' 3×3 parts (1 when ``local``
        is None): how far a landmark patch was squashed.
    """
    S = np.asarray(scan_points, dtype=np.float64)
    P = np.asarray(reference_points, dtype=np.float64)
    if len(S) < 4:
        return 0.0, 1.0
    Sh = np.c_[S, np.ones(len(S))]
    A, *_ = np.linalg.lstsq(Sh, P, rcond=None)
    bend = float(np.percentile(np.linalg.norm(Sh @ A - P, axis=1), 95))
    if local is None:
        return bend, 1.0
    M = np.asarray(local, dtype=np.float64)[:, :3, :3]
    return bend, float(np.linalg.svd(M, compute_uv=False).min())


def _check_place(warped, vertices, faces, tri, bary, local, params):
    """The place check of :func:`resample` on its first cast (``tri`` (V,) int into
    ``faces``, -1 missing; ``bary`` (V, 3)): raises ScanError ``wrong_place``."""
    found = tri >= 0
    if local is None or params.max_bend <= 0 or found.sum() < 4:
        return
    corners = faces[tri[found]]
    bend, squash = placement(np.einsum("ij,ijk->ik", bary[found], vertices[corners]),
                             np.einsum("ij,ijk->ik", bary[found], warped[corners]), local)
    if bend > params.max_bend and squash < params.min_patch_scale:
        raise ScanError("resample", "wrong_place",
                        f"the landmarks lie on the wrong part of the scan: laying it on the "
                        f"reference bends it {bend:.1f} mm beyond an affine map (allowed "
                        f"{params.max_bend:g} mm) and squashes a landmark patch to "
                        f"{squash:.2f} of its size (allowed {params.min_patch_scale:g})")


# ----------------------------------------------------------------------------- the stage

def resample(warped_vertices, faces, vertices, reference, params=ResampleParams(), fill=None,
             local=None):
    """Resample the scan in the reference topology (DESIGN.md §2.4).

    Parameters
    ----------
    warped_vertices : (n, 3) float
        The scan after the warp (reference frame), mm.
    faces : (m, 3) int
        The scan's triangles.
    vertices : (n, 3) float
        The unwarped scan (scan frame), mm.
    reference : stages.template.reference.Reference
    params : ResampleParams
    fill : (V, 3) float or callable, optional
        Positions (scan frame, mm) for missing vertices, e.g. the reference
        carried back by the inverse warp; or a function mapping (k, 3) points
        of the warped frame to the scan frame (``WarpResult.to_scan``), applied
        to the ray origins of the missing vertices (the reference, or the
        refined reference). NaN if not given.
    local : (L, 4, 4) float, optional
        The landmark stage's local affine maps, for the place check
        (:func:`placement`); None skips it.

    Returns
    -------
    ResampleResult

    Raises
    ------
    ScanError
        Stage ``resample``: ``no_faces`` (nothing to hit), ``too_little_data``
        (fewer than 5% of the reference vertices found a hit), ``poor_fit``
        (median ray distance above ``max_residual``), ``wrong_place`` (the place
        check: bent beyond ``max_bend`` with a patch squashed below
        ``min_patch_scale``).
    """
    W = np.asarray(warped_vertices, dtype=np.float64)
    S = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces)
    if W.ndim != 2 or W.shape[1] != 3 or S.shape != W.shape:
        raise ValueError(f"warped_vertices {W.shape} and vertices {S.shape} must both be (n, 3)")
    if F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise ScanError("resample", "no_faces", "the scan has no triangles to cast rays on")
    if F.min() < 0 or F.max() >= len(W):
        raise ValueError("faces index out of range")
    if not (np.isfinite(W).all() and np.isfinite(S).all()):
        raise ValueError("warped_vertices/vertices contain NaN or Inf")
    F = F.astype(np.int64)
    V = reference.n_vertices
    if fill is not None and not callable(fill):
        fill = np.asarray(fill, dtype=np.float64)
        if fill.shape != (V, 3):
            raise ValueError(f"fill must have shape ({V}, 3), got {fill.shape}")

    ref_v = np.asarray(reference.vertices, dtype=np.float64)
    ref_n = np.asarray(reference.normals, dtype=np.float64)
    # only triangles that a line can reach: the reference's bounding box grown by
    # the farthest reach of a line or fallback plus the longest scan edge (the
    # neck, shoulders and back of the head of a scan are left out of the ray scene)
    Fall = F
    a, b, c = W[F[:, 0]], W[F[:, 1]], W[F[:, 2]]
    edge = float(np.sqrt(max(np.einsum("ij,ij->i", e, e).max() for e in (a - b, b - c, c - a))))
    reach = params.t_max + max(params.border_distance, params.backface_distance) + edge + 1.0
    inside = ((W >= ref_v.min(0) - reach) & (W <= ref_v.max(0) + reach)).all(1)
    kept = np.flatnonzero(inside[F].any(1))
    if len(kept) == 0:
        raise ScanError("resample", "too_little_data",
                        "no triangle of the warped scan lies near the reference")
    F = F[kept]
    fn, _ = face_normals(W, F)
    intersector = RayScene(W, F)
    tree = KDTree(W)
    # the scan's triangle winding may be either way round: orient by the nearest hits
    sub = np.arange(0, len(ref_v), 8)
    fi = intersector.first_hits(ref_v[sub] - params.t_max * ref_n[sub], ref_n[sub])
    ok = fi >= 0
    if ok.any() and np.median(np.einsum("ij,ij->i", fn[fi[ok]], ref_n[sub][ok])) < 0:
        fn = -fn

    def cast(o, n):
        return cast_normals(W, F, o, n, params.t_max, params.max_angle, params.border_distance,
                            params.backface_distance, intersector=intersector, tree=tree,
                            fnormals=fn)

    def check(tri, t, kind):
        valid = tri >= 0
        if valid.mean() < 0.05:
            raise ScanError("resample", "too_little_data",
                            f"only {int(valid.sum())} of {V} reference vertices hit the warped "
                            f"scan within {params.t_max:g} mm")
        hits = kind == 1
        if params.max_residual > 0 and hits.any():
            med = float(np.median(np.abs(t[hits])))
            if med > params.max_residual:
                raise ScanError("resample", "poor_fit",
                                f"the warped scan lies {med:.2f} mm (median) off the reference "
                                f"(allowed {params.max_residual:g} mm): landmarks misplaced or "
                                f"not a face")

    origins, dirs = ref_v, ref_n
    tri, bary, t, kind = cast(origins, dirs)
    check(tri, t, kind)   # judged on the reference itself, before any refinement
    _check_place(W, S, F, tri, bary, local, params)
    if params.method == "refined" and params.refine_iterations > 0:
        origins, dirs = refine_reference(ref_v, ref_n, W, Fall, params, tree=tree)
        tri, bary, t, kind = cast(origins, dirs)
        check(tri, t, kind)
    valid = tri >= 0
    tri = np.where(valid, kept[np.maximum(tri, 0)], -1)     # triangle ids of the whole scan
    F = Fall
    registered = np.full((V, 3), np.nan)
    registered[valid] = np.einsum("ij,ijk->ik", bary[valid], S[F[tri[valid]]])
    if callable(fill):
        if (~valid).any():
            registered[~valid] = np.asarray(fill(origins[~valid]), dtype=np.float64)
    elif fill is not None:
        registered[~valid] = fill[~valid]
    return ResampleResult(registered=registered, valid=valid, triangle=tri, barycentric=bary,
                          distance=t, origins=origins, kind=kind)
