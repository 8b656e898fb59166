"""Generic ICP machinery (DESIGN.md §2.2; Rusinkiewicz & Levoy 2001).

Building blocks of the three-stage landmark ICP (:mod:`stages.registration.landmarks`):
mesh checks, vertex normals and boundary vertices, 4x4 homogeneous transforms,
a k-d-tree-indexed target surface with robust correspondences (distance,
normal-angle and boundary rejection), point-to-plane similarity and affine
solvers (the affine one batched over groups of points, with Tikhonov
regularisation towards the identity), and an ICP loop.

Conventions: points are ``(n, 3)`` float in mm; a transform ``T`` is a
``(4, 4)`` homogeneous matrix acting on column vectors, ``x' = T[:3, :3] x + T[:3, 3]``.
The source (moving) points are matched to their nearest *vertex* of the target;
the error is measured along the target vertex normal (point-to-plane).
"""
import math
from dataclasses import dataclass

import numpy as np

from stages.geometry.mesh import _cross, boundary_vertices, vertex_normals
from stages.geometry.nearest import KDTree

__all__ = [
    "check_mesh", "vertex_normals", "boundary_vertices", "apply_transform",
    "transform_normals", "transform_grouped", "similarity_matrix", "rotation_from_vector",
    "decompose_similarity", "Target", "build_target", "Matches", "match",
    "solve_similarity", "solve_similarity_batched", "solve_affine", "IcpResult", "icp",
    "grouped_affine_icp",
]


# --------------------------------------------------------------------------- mesh
def check_mesh(vertices, faces, min_vertices=3):
    """Validate a mesh and return it as ``(float64 (n, 3), int64 (m, 3))``.

    Raises ``ValueError`` for wrong shapes/dtypes, non-finite coordinates or
    face indices out of range. Inputs are not modified (copies only if needed).
    """
    v = np.asarray(vertices)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {v.shape}")
    if not np.issubdtype(v.dtype, np.number) or np.iscomplexobj(v):
        raise ValueError(f"vertices must be real numbers, got dtype {v.dtype}")
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer vertex indices, got dtype {f.dtype}")
    v = v.astype(np.float64, copy=False)
    f = f.astype(np.int64, copy=False)
    if len(v) < min_vertices:
        raise ValueError(f"need at least {min_vertices} vertices, got {len(v)}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN or Inf")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices out of range [0, {len(v)})")
    return v, f






# ---------------------------------------------------------------------- transforms
def apply_transform(T, points):
    """``(n, 3)`` points mapped by the ``(4, 4)`` transform ``T``."""
    T = np.asarray(T, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def transform_normals(T, normals):
    """Unit normals ``(n, 3)`` mapped by ``T`` (inverse transpose of its linear part)."""
    M = np.linalg.inv(np.asarray(T, dtype=np.float64)[:3, :3]).T
    n = np.asarray(normals, dtype=np.float64) @ M.T
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def similarity_matrix(scale=1.0, rotation=None, translation=None):
    """``(4, 4)`` matrix of ``x -> scale * R x + t``."""
    T = np.eye(4)
    T[:3, :3] = scale * (np.eye(3) if rotation is None else np.asarray(rotation, float))
    if translation is not None:
        T[:3, 3] = translation
    return T


def rotation_from_vector(omega):
    """Rotation matrix ``(3, 3)`` of the rotation vector ``omega`` (axis * angle, rad; Rodrigues)."""
    x, y, z = (float(c) for c in np.asarray(omega, dtype=np.float64).reshape(3))
    theta = math.sqrt(x * x + y * y + z * z)
    if theta < 1e-12:
        return np.array([[1.0, -z, y], [z, 1.0, -x], [-y, x, 1.0]])
    x, y, z = x / theta, y / theta, z / theta
    s, c = math.sin(theta), math.cos(theta)
    C = 1.0 - c             # R = c I + s [k]x + (1 - c) k k^T
    return np.array([[c + C * x * x, C * x * y - s * z, C * x * z + s * y],
                     [C * x * y + s * z, c + C * y * y, C * y * z - s * x],
                     [C * x * z - s * y, C * y * z + s * x, c + C * z * z]])


def rotations_from_vectors(omega):
    """Rotation matrices ``(H, 3, 3)`` of rotation vectors ``omega`` ``(H, 3)`` (rad),
    :func:`rotation_from_vector` of each row at once (Rodrigues)."""
    omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
    th = np.linalg.norm(omega, axis=1)
    k = omega / np.maximum(th, 1e-12)[:, None]
    K = np.zeros((len(omega), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def decompose_similarity(T):
    """Split a (near-)similarity ``T`` into ``(scale, R (3, 3), t (3,))``.

    ``R`` is the closest rotation to the linear part (polar decomposition) and
    ``scale`` the mean singular value.
    """
    T = np.asarray(T, dtype=np.float64)
    U, s, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return float(s.mean()), U @ D @ Vt, T[:3, 3].copy()


# ------------------------------------------------------------------ correspondences
@dataclass(frozen=True, eq=False)
class Target:
    """A target surface indexed for nearest-vertex queries.

    Attributes
    ----------
    vertices : (n, 3) float, mm
    normals : (n, 3) float, unit (zero where undefined)
    boundary : (n,) bool, vertices on a border or hole rim
    tree : stages.geometry.nearest.KDTree over ``vertices``
    """

    vertices: np.ndarray
    normals: np.ndarray
    boundary: np.ndarray
    tree: KDTree

    def flipped(self):
        """The same target with every normal reversed."""
        return Target(self.vertices, -self.normals, self.boundary, self.tree)

    def subsampled(self, stride):
        """Every ``stride``-th vertex (a coarser, cheaper target; ``stride`` 1: self)."""
        if stride <= 1:
            return self
        sl = slice(0, None, int(stride))
        return Target(self.vertices[sl], self.normals[sl], self.boundary[sl],
                      KDTree(self.vertices[sl]))


def build_target(vertices, faces, normals=None):
    """Index a mesh as an ICP :class:`Target` (normals, boundary, k-d tree)."""
    v, f = check_mesh(vertices, faces)
    n = vertex_normals(v, f) if normals is None else np.asarray(normals, dtype=np.float64)
    if n.shape != v.shape:
        raise ValueError(f"normals must have shape {v.shape}, got {n.shape}")
    b = boundary_vertices(f, len(v))
    b |= ~(np.abs(n).sum(1) > 0)  # vertices without a normal are never matched
    return Target(v, n, b, KDTree(v))


@dataclass(frozen=True, eq=False)
class Matches:
    """Correspondences of source points to target vertices.

    Attributes
    ----------
    index : (k,) int, target vertex of each source point (``len(target)`` if none)
    distance : (k,) float, Euclidean distance to it, mm (inf if none)
    inlier : (k,) bool, accepted pairs
    residual : (k,) float, signed point-to-plane distance (source - target)·n_target, mm
    """

    index: np.ndarray
    distance: np.ndarray
    inlier: np.ndarray
    residual: np.ndarray

    @property
    def inlier_fraction(self):
        return float(self.inlier.mean()) if len(self.inlier) else 0.0


def match(target, points, normals=None, *, max_distance=np.inf, k_median=3.0,
          min_cutoff=1.0, max_angle_deg=45.0, reject_boundary=True, unsigned=False):
    """Nearest-vertex correspondences with robust rejection.

    Parameters
    ----------
    target : Target
    points : (k, 3) float
        Source points (already moved by the current transform), mm.
    normals : (k, 3) float, optional
        Source unit normals; pairs whose normals differ by more than
        ``max_angle_deg`` are rejected (``unsigned``: compare ``|cos|``).
    max_distance : float
        Absolute cut-off, mm.
    k_median, min_cutoff : float
        Pairs farther than ``max(k_median * median distance, min_cutoff)`` are
        rejected (median over the pairs that passed the other tests).
    reject_boundary : bool
        Reject pairs whose target vertex is on a border/hole rim.

    Returns
    -------
    Matches
    """
    pts = np.asarray(points, dtype=np.float64)
    ub = max_distance if np.isfinite(max_distance) else np.inf
    d, j = target.tree.query(pts, k=1, distance_upper_bound=ub)
    ok = np.isfinite(d)
    jj = np.where(ok, j, 0)
    if reject_boundary:
        ok &= ~target.boundary[jj]
    tn = target.normals[jj]
    if normals is not None:
        c = np.einsum("ij,ij->i", np.asarray(normals, dtype=np.float64), tn)
        if unsigned:
            c = np.abs(c)
        ok &= c >= np.cos(np.deg2rad(max_angle_deg))
    if ok.any() and np.isfinite(k_median):
        cut = max(k_median * float(np.median(d[ok])), min_cutoff)
        ok &= d <= cut
    res = np.einsum("ij,ij->i", pts - target.vertices[jj], tn)
    res[~np.isfinite(d)] = np.inf
    return Matches(j, d, ok, res)


def _equal_groups(groups, G, k):
    """Rows per group P when the k rows form G contiguous groups of equal size
    (``groups`` = 0,..,0, 1,..,1, ...), else 0: such groups take reshaped, batched
    matrix products instead of per-row gathers."""
    P = k // G if G else 0
    if P and P * G == k and np.array_equal(groups, np.repeat(np.arange(G), P)):
        return P
    return 0


def transform_grouped(T, groups, points, normals):
    """Points (k, 3) and unit normals (k, 3) moved by their group's transform
    ``T[groups]`` (T (G, 4, 4); normals by the inverse transpose, renormalised, zero
    if degenerate). ``groups`` (k,) int sorted ascending; equal-size groups take
    batched matrix products."""
    G, k = len(T), len(points)
    A, t = T[:, :3, :3], T[:, :3, 3]
    lin = np.linalg.inv(A)                                   # n' = A^-T n: rows n @ A^-1
    P = _equal_groups(groups, G, k)
    if P:
        y = (np.matmul(points.reshape(G, P, 3), A.transpose(0, 2, 1)) + t[:, None]).reshape(k, 3)
        yn = np.matmul(normals.reshape(G, P, 3), lin).reshape(k, 3)
    else:
        y = np.einsum("kij,kj->ki", A[groups], points) + t[groups]
        yn = np.einsum("kji,kj->ki", lin[groups], normals)
    nrm = np.sqrt(np.einsum("ij,ij->i", yn, yn))[:, None]
    return y, np.divide(yn, nrm, out=np.zeros_like(yn), where=nrm > 0)


# -------------------------------------------------------------------------- solvers
def _group_sum(a, groups, G):
    """Sum rows of ``a`` (k, ...) per sorted group -> (G, ...)."""
    k = len(a)
    out = np.zeros((G,) + a.shape[1:])
    if k:
        starts = np.searchsorted(groups, np.arange(G))
        present = np.bincount(groups, minlength=G) > 0
        out[present] = np.add.reduceat(a, starts[present], axis=0)
    return out


def solve_similarity(src, dst, dst_normals, weights=None, *, scale=True):
    """One linearised point-to-plane similarity step.

    Minimises ``sum w ((s R x + t - q) · n)^2`` for small rotation, log-scale
    and translation about the weighted centroid of ``src`` (7 or 6 unknowns).

    Parameters
    ----------
    src, dst, dst_normals : (k, 3) float
        Paired source points, target points and target unit normals.
    weights : (k,) float, optional
    scale : bool
        Estimate the scale (similarity) or keep it (rigid).

    Returns
    -------
    (4, 4) float
        The increment, to be left-multiplied onto the current transform.
    """
    if len(src) < (7 if scale else 6):
        raise ValueError(f"need at least {7 if scale else 6} pairs, got {len(src)}")
    return solve_similarity_batched(src, dst, dst_normals, weights, scale=scale)[0]


def _paired(src, dst, dst_normals, weights, groups, n_groups):
    """Common input handling of the batched solvers: float arrays, default unit
    weights, one group by default; groups must be sorted ascending.

    Returns src, dst, normals (k, 3), weights (k,), groups (k,) int, G."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    n = np.asarray(dst_normals, float)
    k = len(src)
    w = np.ones(k) if weights is None else np.asarray(weights, float)
    if groups is None:
        groups, n_groups = np.zeros(k, dtype=np.int64), 1
    groups = np.asarray(groups, dtype=np.int64)
    if n_groups is None:
        n_groups = int(groups.max()) + 1 if k else 0
    if k and np.any(np.diff(groups) < 0):
        raise ValueError("groups must be sorted ascending")
    return src, dst, n, w, groups, int(n_groups)


def solve_similarity_batched(src, dst, dst_normals, weights=None, *, groups=None,
                             n_groups=None, scale=True):
    """:func:`solve_similarity` for many independent groups of pairs at once.

    Parameters
    ----------
    src, dst, dst_normals : (k, 3) float
    weights : (k,) float, optional
        0 for rejected pairs.
    groups : (k,) int, optional
        Group of each pair, sorted ascending (default: one group).
    n_groups : int, optional
    scale : bool

    Returns
    -------
    (G, 4, 4) float
        One increment per group (identity for a group without weight).
    """
    src, dst, n, w, groups, G = _paired(src, dst, dst_normals, weights, groups, n_groups)
    k = len(src)
    P = _equal_groups(groups, G, k)
    regular = P > 0
    if regular:                     # equal group sizes: sums over reshaped rows

        def gsum(a):
            return a.reshape((G, P) + a.shape[1:]).sum(1)
    else:

        def gsum(a):
            return _group_sum(a, groups, G)
    wsum = gsum(w)
    ok = wsum > 0
    c = gsum(w[:, None] * src) / np.where(ok, wsum, 1.0)[:, None]
    p = src - (np.repeat(c, P, axis=0) if regular else c[groups])
    m = 7 if scale else 6
    J = np.empty((k, m))
    J[:, :3] = _cross(p, n)
    J[:, 3:6] = n
    if scale:
        J[:, 6] = np.einsum("ij,ij->i", p, n)
    b = -np.einsum("ij,ij->i", src - dst, n)
    if regular:
        Jr = J.reshape(G, P, m)
        A = np.matmul((Jr * w.reshape(G, P, 1)).transpose(0, 2, 1), Jr)
    else:
        A = _group_sum(w[:, None, None] * J[:, :, None] * J[:, None, :], groups, G)
    rhs = gsum((w * b)[:, None] * J)
    tr = np.trace(A, axis1=1, axis2=2)
    A[:, np.arange(m), np.arange(m)] += (1e-9 * tr / m + 1e-12)[:, None]
    x = np.zeros((G, m))
    if ok.any():
        x[ok] = np.linalg.solve(A[ok], rhs[ok][:, :, None])[:, :, 0]
    T = np.tile(np.eye(4), (G, 1, 1))
    for g in np.flatnonzero(ok):
        R = rotation_from_vector(x[g, :3])
        s = np.exp(x[g, 6]) if scale else 1.0
        T[g, :3, :3] = s * R
        T[g, :3, 3] = c[g] + x[g, 3:6] - s * R @ c[g]
    return T


def solve_affine(src, dst, dst_normals, weights=None, *, groups=None, n_groups=None,
                 centres=None, radius=None, regularization=0.0, point_weight=0.0):
    """Point-to-plane affine fit of one or many groups of points (batched).

    Per group ``g`` solves for the affine ``y = x + B (x - c_g) + t`` (12 unknowns
    ``theta = [B * h | t]``, ``h`` the group radius) minimising::

        sum_k w_k [ ((y_k - q_k) · n_k)^2 + mu |y_k - q_k|^2 ] / sum_k w_k
            + lambda * |theta|^2

    i.e. point-to-plane error, an optional point-to-point term (weight ``mu``)
    and Tikhonov regularisation of the difference from the identity (DESIGN.md
    §2.2: local affines regularised towards the global transform).

    Parameters
    ----------
    src, dst, dst_normals : (k, 3) float
        Paired points (source already moved by the current transform).
    weights : (k,) float, optional
        0 for rejected pairs.
    groups : (k,) int, optional
        Group of each pair, **sorted ascending** (default: one group).
    n_groups : int, optional
    centres : (G, 3) float, optional
        ``c_g`` (default: the weighted centroid of the group's sources).
    radius : float or (G,) float, optional
        ``h`` in mm (default: RMS distance of the group's sources to ``c_g``).
    regularization : float or (G,) float
        ``lambda`` (dimensionless; an offset of 1 mm costs like 1 mm of RMS error
        squared times ``lambda``).
    point_weight : float
        ``mu``.

    Returns
    -------
    (G, 4, 4) float
        The affine of each group (identity for a group without weight).
    """
    src, dst, n, w, groups, G = _paired(src, dst, dst_normals, weights, groups, n_groups)
    k = len(src)
    wsum = np.bincount(groups, weights=w, minlength=G)
    safe = np.where(wsum > 0, wsum, 1.0)
    if centres is None:
        centres = np.stack([np.bincount(groups, weights=w * src[:, a], minlength=G)
                            for a in range(3)], 1) / safe[:, None]
    centres = np.asarray(centres, float).reshape(G, 3)
    u = src - centres[groups]
    if radius is None:
        radius = np.sqrt(np.bincount(groups, weights=w * (u * u).sum(1), minlength=G) / safe)
        radius = np.where(radius > 0, radius, 1.0)
    h = np.broadcast_to(np.asarray(radius, float), (G,))
    ut = np.concatenate([u / h[groups, None], np.ones((k, 1))], axis=1)  # (k, 4)
    wn = w / safe[groups]
    g = (n[:, :, None] * ut[:, None, :]).reshape(k, 12)                # kron(n, ut)
    r0 = np.einsum("ij,ij->i", src - dst, n)

    def gsum(a):
        return _group_sum(a, groups, G)

    P = _equal_groups(groups, G, k)
    if P:
        # equal-size contiguous groups: batched matrix products, no (k, 12, 12) temporary
        gw = (g * wn[:, None]).reshape(G, P, 12)
        A = np.matmul(gw.transpose(0, 2, 1), g.reshape(G, P, 12))
    else:
        A = gsum(wn[:, None, None] * g[:, :, None] * g[:, None, :])
    b = gsum(-(wn * r0)[:, None] * g)
    if point_weight:
        U = gsum(wn[:, None, None] * ut[:, :, None] * ut[:, None, :])   # (G, 4, 4)
        A += point_weight * np.einsum("ab,gij->gaibj", np.eye(3), U).reshape(G, 12, 12)
        e = dst - src                                                    # (k, 3)
        b += point_weight * gsum((wn[:, None, None] * e[:, :, None] * ut[:, None, :])
                                 .reshape(k, 12))
    reg = np.broadcast_to(np.asarray(regularization, float), (G,))
    A[:, np.arange(12), np.arange(12)] += (reg + 1e-9)[:, None]
    theta = np.zeros((G, 12))
    ok = wsum > 0
    if ok.any():
        theta[ok] = np.linalg.solve(A[ok], b[ok][:, :, None])[:, :, 0]
    M = theta.reshape(G, 3, 4)
    B = M[:, :, :3] / h[:, None, None]
    t = M[:, :, 3]
    T = np.tile(np.eye(4), (G, 1, 1))
    T[:, :3, :3] += B
    T[:, :3, 3] = t - np.einsum("gij,gj->gi", B, centres)
    return T


# ------------------------------------------------------------------------ ICP loop
@dataclass(frozen=True, eq=False)
class IcpResult:
    """Outcome of :func:`icp`.

    Attributes
    ----------
    transform : (4, 4) float, source -> target
    rms : float, RMS point-to-plane residual of the final inliers, mm
    trimmed : float, mean of the smallest ``trim`` fraction of distances, mm
        (unmatched/rejected points count as ``max_distance``)
    inlier_fraction : float
    n_iterations : int
    matches : Matches (at the final transform)
    """

    transform: np.ndarray
    rms: float
    trimmed: float
    inlier_fraction: float
    n_iterations: int
    matches: Matches


def _trimmed(m, trim, cap):
    d = np.where(m.inlier, np.minimum(m.distance, cap), cap)
    kk = max(1, int(round(trim * len(d))))
    return float(np.partition(d, kk - 1)[:kk].mean())


def icp(source, source_normals, target, T0=None, *, model="similarity", n_iter=30,
        tol=1e-3, max_distance=np.inf, k_median=3.0, min_cutoff=1.0,
        max_angle_deg=45.0, reject_boundary=True, unsigned=False, trim=0.8,
        min_pairs=12, scale_bounds=None):
    """Iterative closest points, source -> target, point-to-plane.

    Parameters
    ----------
    source : (k, 3) float
        Points to move, mm.
    source_normals : (k, 3) float or None
        Their unit normals (for normal rejection; moved with the transform).
    target : Target
    T0 : (4, 4) float, optional
        Start transform (identity).
    model : {'rigid', 'similarity', 'affine'}
    n_iter : int
        Maximum number of iterations (the loop is bounded).
    tol : float
        Stop when no source point moved more than ``tol`` mm in an iteration.
    max_distance, k_median, min_cutoff, max_angle_deg, reject_boundary, unsigned :
        Rejection rules, see :func:`match`.
    trim : float
        Fraction of points in the trimmed residual.
    min_pairs : int
        Stop (keep the current transform) when fewer inliers remain.
    scale_bounds : (lo, hi), optional
        Keep the scale of a similarity/affine transform within these bounds
        (rescaled about the moved points' centroid after each step).

    Returns
    -------
    IcpResult
    """
    if model not in ("rigid", "similarity", "affine"):
        raise ValueError(f"unknown ICP model {model!r}")
    src = np.asarray(source, float)
    T = np.eye(4) if T0 is None else np.array(T0, dtype=float)
    opts = dict(max_distance=max_distance, k_median=k_median, min_cutoff=min_cutoff,
                max_angle_deg=max_angle_deg, reject_boundary=reject_boundary,
                unsigned=unsigned)
    it = 0
    for it in range(1, n_iter + 1):
        x = apply_transform(T, src)
        nx = None if source_normals is None else transform_normals(T, source_normals)
        m = match(target, x, nx, **opts)
        if m.inlier.sum() < min_pairs:
            break
        i = m.inlier
        q, qn = target.vertices[m.index[i]], target.normals[m.index[i]]
        if model == "affine":
            D = solve_affine(x[i], q, qn)[0]
        else:
            D = solve_similarity(x[i], q, qn, scale=(model == "similarity"))
        T = D @ T
        if scale_bounds is not None:
            s = np.cbrt(abs(np.linalg.det(T[:3, :3])))
            fix = np.clip(s, *scale_bounds) / s
            if fix != 1.0:               # rescale about the moved sources' centroid
                c = apply_transform(T, src).mean(0)
                T[:3, :] *= fix
                T[:3, 3] += (1 - fix) * c
        step = np.abs(apply_transform(T, src) - x).max()
        if step < tol:
            break
    x = apply_transform(T, src)
    nx = None if source_normals is None else transform_normals(T, source_normals)
    m = match(target, x, nx, **opts)
    rms = float(np.sqrt(np.mean(m.residual[m.inlier] ** 2))) if m.inlier.any() else np.inf
    cap = max_distance if np.isfinite(max_distance) else 10.0
    return IcpResult(T, rms, _trimmed(m, trim, cap), m.inlier_fraction, it, m)


def grouped_affine_icp(source, source_normals, target, groups=None, n_groups=None, *,
                       centres=None, radius=None, regularization=0.0, point_weight=0.0,
                       n_iter=10, tol=1e-3, max_distance=np.inf, k_median=3.0,
                       min_cutoff=1.0, max_angle_deg=45.0, reject_boundary=True,
                       matcher=None):
    """Regularised affine ICP of one or many groups of points at once.

    Each group ``g`` gets its own affine ``T_g`` (about ``c_g``, see
    :func:`solve_affine`); every iteration re-matches all points and solves all
    groups for their *total* deviation from the identity, so the Tikhonov term
    pulls each ``T_g`` towards the start (the transform that produced ``source``).

    Parameters
    ----------
    source : (k, 3) float
        Points already moved by the start transform, mm.
    source_normals : (k, 3) float
    target : Target
    groups : (k,) int, sorted ascending (default: one group)
    n_groups, centres, radius, regularization, point_weight :
        See :func:`solve_affine`.
    n_iter, tol :
        At most ``n_iter`` iterations; stop when no point moved more than ``tol`` mm.
    max_distance, k_median, min_cutoff, max_angle_deg, reject_boundary :
        Rejection rules, see :func:`match`.
    matcher : callable (points (k, 3), normals (k, 3)) -> Matches, optional
        The correspondences at each iterate instead of :func:`match` with the rules
        above (the landmark stage's oriented matching).

    Returns
    -------
    T : (G, 4, 4) float
    matches : Matches at the final transforms
    n_iterations : int
    """
    x = np.asarray(source, float)
    xn = np.asarray(source_normals, float)
    k = len(x)
    if groups is None:
        groups, n_groups = np.zeros(k, dtype=np.int64), 1
    groups = np.asarray(groups, dtype=np.int64)
    G = int(groups.max()) + 1 if n_groups is None else int(n_groups)
    opts = dict(max_distance=max_distance, k_median=k_median, min_cutoff=min_cutoff,
                max_angle_deg=max_angle_deg, reject_boundary=reject_boundary)
    if matcher is None:
        def matcher(points, normals):
            return match(target, points, normals, **opts)

    def moved(T):
        return transform_grouped(T, groups, x, xn)

    T = np.tile(np.eye(4), (G, 1, 1))
    y, yn = x, xn
    m = matcher(y, yn)
    it = 0
    for it in range(1, n_iter + 1):
        j = np.where(m.inlier, m.index, 0)
        Tn = solve_affine(x, target.vertices[j], target.normals[j], m.inlier.astype(float),
                          groups=groups, n_groups=G, centres=centres, radius=radius,
                          regularization=regularization, point_weight=point_weight)
        y_new, yn = moved(Tn)
        step = np.abs(y_new - y).max() if k else 0.0
        T, y = Tn, y_new
        m = matcher(y, yn)
        if step < tol:
            break
    return T, m, it
