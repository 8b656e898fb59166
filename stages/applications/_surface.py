"""Model-based surface fit (DESIGN.md §2.7 fit / repair): the model's similarity pose and
its 5×5 regional parameters fitted to a scan's *surface*.

The model face in the scan frame is

    q_i(θ) = s R (φ_i + B_i L z) + t,     θ = (t, ω, log s, z),  w = L z,

and the fit minimises, by Gauss-Newton / IRLS,

    E(θ) = Σ_{d ∈ {A, B}} (ν / n_d) Σ_{i ∈ d} ρ_i r_i² / σ²  +  ‖z‖²  +  (log s / σ_s)²

over point-to-plane residuals in both directions:

- A (model → scan): each used model vertex q_i against its nearest scan vertex p,
  r = n_iᵀ(q_i − p) (model normal n_i: a noisy scan's normals are not trusted; the scan's
  smoothed normal only checks the orientation); a match on the scan's border is
  dropped, so a partial scan pulls only where it has data;
- B (scan → model): each used scan vertex p against its nearest model vertex q_k,
  r = n_kᵀ(q_k − p) (model normal); a match on the model's border is dropped (hair,
  neck, ears beyond the face).

ρ_i is the posterior probability that residual i is an inlier of a Gaussian N(0, σ²)
against a uniform outlier density on [−c, c] (c the capture distance of the level);
σ and the inlier share are estimated from the residuals themselves by EM
(:func:`robust_scale`), so a scan of which only 20% is right still pins σ to the right
part. A scan whose noise differs from place to place (a large part of it much rougher
than the rest: :class:`ScanSurface` ``noise``) has each residual's σ scaled by its scan
vertex's local noise relative to the scan's clean level, (nᵢ / n₀)^p
(``SurfaceFitParams.noise_power``): a rough part of the scan (a part measured wrongly)
weighs little, whatever its bumps. ν is the effective number of independent measurements of a direction (the
residuals of neighbouring vertices are correlated; ``SurfaceFitParams.data_weight``).
The fit runs coarse to fine: few points and a wide capture distance first (pose only),
then more points, the shape parameters, and a tighter capture distance.
"""
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.special import chdtrc

from stages.geometry.icp import rotation_from_vector
from stages.geometry.mesh import boundary_vertices, vertex_normals
from stages.geometry.nearest import KDTree

ORIENTATION_CONFIDENCE = 0.2   # |o| of :func:`outward_orientation` that fixes a scan's winding
ORIENTATION_RADIUS_MM = 30.0   # its neighbourhood (the scale of a face's parts)
NOISE_NEIGHBOURS = 8           # scan vertices whose plane gives a vertex's local noise
NOISE_CLEAN_QUANTILE = 10      # percentile of the local noise taken as the scan's clean level n0
NOISY_FACTOR = 3.0             # a vertex is rough when its local noise exceeds this x n0
NOISE_FLOOR_MM = 0.08          # least n0: on a mesh cleaner than a scanner (a noise-free model
                               # face, 2.5 mm vertex spacing) the local plane's RMS is curvature


@dataclass(frozen=True)
class Level:
    """One coarse-to-fine level of :func:`surface_fit`.

    model_stride : int     every k-th model vertex is used in direction A
    scan_points : int      at most this many scan vertices are used in direction B
    capture_mm : float     correspondences farther than this are dropped (the outlier range c)
    iterations : int       Gauss-Newton steps
    shape : bool           fit the shape parameters z (else the pose only)
    """

    model_stride: int
    scan_points: int
    capture_mm: float
    iterations: int
    shape: bool = True


DEFAULT_LEVELS = (Level(8, 800, 20.0, 6, False), Level(4, 2000, 10.0, 6, True),
                  Level(2, 4000, 6.0, 5, True), Level(1, 8000, 4.0, 4, True))


@dataclass(frozen=True)
class SurfaceFitParams:
    """Parameters of :func:`surface_fit`.

    levels : tuple of Level     coarse to fine schedule
    data_weight : float         ν / n: effective independent measurements per used point
                                (correlation of neighbouring residuals); weighs data
                                against the prior ‖z‖²
    scale_sd : float            σ_s of the prior on log s (the model frame has the
                                reference's size; faces differ by ~10%)
    min_sigma_mm : float        floor of the inlier scale σ (scan noise)
    outlier_range_mm : float    half-width c of the uniform outlier density (at least the
                                level's capture distance)
    normal_cos : float          matches whose normals make a larger angle are dropped
    seed : int                  the random subset of scan points
    fix_pose : bool             keep the start pose, fit the parameters only (an oracle
                                pose in benchmarks: the pose penalty, DESIGN.md §4)
    noise_power : float         p of the per-residual scale (nᵢ / n₀)^p on a scan with
                                heterogeneous noise (module docstring; 0 = off)
    noisy_share : float         least share of rough scan vertices (local noise > NOISY_FACTOR
                                n₀) that makes the noise heterogeneous (the scans measured
                                wrongly over 80% of the face: 0.34-0.46; every other defect
                                profile: 0.01-0.14)
    """

    levels: tuple = DEFAULT_LEVELS
    data_weight: float = 0.05
    scale_sd: float = 0.1
    min_sigma_mm: float = 0.15
    outlier_range_mm: float = 0.0
    normal_cos: float = 0.5
    seed: int = 0
    fix_pose: bool = False
    noise_power: float = 3.0
    noisy_share: float = 0.25


@dataclass(frozen=True, eq=False)
class SurfaceFit:
    """Result of :func:`surface_fit` (model frame -> scan frame).

    Attributes
    ----------
    pose : (s, R (3, 3), t (3,))     similarity model frame -> scan frame
    z : (cK,) float                  whitened parameters (w = L z)
    params : (c, K) float, mm        W
    face : (V, 3) float, mm          model face in the scan frame
    normals : (V, 3) float           its unit vertex normals
    measured : (V,) bool             model vertices whose scan match is an inlier (ρ > ½)
    foot : (V, 3) float, mm          their point-to-plane foot on the scan (NaN elsewhere)
    sigma : float, mm                robust inlier scale of the last level
    inlier_share : float             estimated share of inlier residuals (both directions)
    scan_used : float                share of the scan vertices used in B that are inliers
    robust_rms : float, mm           RMS of the inlier residuals (weighted by ρ)
    chi2 : float                     ‖z‖² (χ² with cK degrees of freedom under the prior)
    p : float                        its upper-tail probability
    cost : float                     final value of E
    history : list of dict           per Gauss-Newton step: level, counts, σ, cost, step
    """

    pose: tuple
    z: np.ndarray
    params: np.ndarray
    face: np.ndarray
    normals: np.ndarray
    measured: np.ndarray
    foot: np.ndarray
    sigma: float
    inlier_share: float
    scan_used: float
    robust_rms: float
    chi2: float
    p: float
    cost: float
    history: list = field(default_factory=list)


def _start_sigma(r, capture, min_sigma):
    """EM start of :func:`robust_scale`: σ of the shortest interval holding 20% of the
    residuals r (n,) (the right part may be as little as 20% of the points; a Gaussian's
    central 20% spans ±0.2533 σ); with few residuals their MAD, with none ``capture``."""
    rs = np.sort(r)
    k = max(int(0.2 * len(rs)), 2)
    if len(rs) > k:
        return max(float(np.min(rs[k:] - rs[:-k])) / (2 * 0.2533), min_sigma)
    if len(rs):
        return max(1.4826 * float(np.median(np.abs(rs))), min_sigma)
    return max(float(capture), min_sigma)


def robust_scale(r, capture, min_sigma=0.15, n_iter=30):
    """Inlier scale and weights of residuals r by EM of a Gaussian + uniform mixture.

    p(r) = π N(r; 0, σ²) + (1 − π) / (2c) on [−c, c]. Starts from σ of the shortest
    interval that holds 20% of the residuals (robust to 80% outliers), then alternates ρ_i = π N / (π N + (1 − π)/2c) and
    σ² = Σ ρ r² / Σ ρ (at most 1.5× the start), π = mean ρ.

    r : (n,) float, mm; capture : float c, mm.
    Returns sigma (mm), rho (n,) in [0, 1], pi.
    """
    r = np.asarray(r, float)
    if len(r) == 0:
        return float(capture), np.zeros(0), 0.0
    sigma = _start_sigma(r, capture, min_sigma)
    # outliers concentrated in a band (not uniform) would let EM widen σ over them: σ
    # stays within 1.5× the start
    sigma_cap = 1.5 * sigma
    pi = 0.5
    out = 1.0 / (2.0 * capture)
    rho = np.ones_like(r)
    r2 = r * r
    for _ in range(n_iter):
        pin = np.exp(r2 * (-0.5 / sigma ** 2))
        pin *= pi / (np.sqrt(2 * np.pi) * sigma)
        rho = pin / (pin + (1.0 - pi) * out)
        sw = rho.sum()
        if sw <= 1e-9:
            break
        new = min(max(np.sqrt(rho @ r2 / sw), min_sigma), sigma_cap)
        pi = min(max(sw / len(r), 1e-3), 1 - 1e-3)
        if abs(new - sigma) < 1e-4 * sigma:
            sigma = new
            break
        sigma = new
    return float(sigma), rho, float(pi)


def robust_scale_rows(r, ok, capture, min_sigma=0.15, n_iter=30):
    """:func:`robust_scale` of every row of r (H, n) over its ``ok`` (H, n) entries at
    once (a row converges, or runs out of weight, on its own; the same values as
    :func:`robust_scale` of the row's ok entries). For the pose search's many small
    batched fits: on one row of a surface fit's residuals its per-iteration array
    overhead makes it ~2x slower than :func:`robust_scale`, which stays the fit's.

    Returns sigma (H,) mm, rho (H, n) (0 where not ok), pi (H,)."""
    H = len(r)
    sigma = np.array([_start_sigma(r[h, ok[h]], capture, min_sigma) for h in range(H)])
    # outliers concentrated in a band (not uniform) would let EM widen σ over them: σ
    # stays within 1.5× the start
    cap = 1.5 * sigma
    pi = np.full(H, 0.5)
    out = 1.0 / (2.0 * capture)
    r2 = r * r
    mask = None if ok.all() else ok
    cnt = np.maximum(ok.sum(1), 1)
    rho = ok.astype(float)
    live = np.ones(H, bool)
    for _ in range(n_iter):
        pin = np.exp(r2 * (-0.5 / sigma[:, None] ** 2))
        pin *= (pi / (np.sqrt(2 * np.pi) * sigma))[:, None]
        new_rho = pin / (pin + (1.0 - pi[:, None]) * out)
        if mask is not None:
            new_rho *= mask
        if live.all():
            rho = new_rho
        else:
            rho[live] = new_rho[live]
        sw = rho.sum(1)
        live &= sw > 1e-9
        new = np.minimum(np.maximum(np.sqrt(np.einsum("hn,hn->h", rho, r2)
                                            / np.maximum(sw, 1e-12)), min_sigma), cap)
        pi = np.where(live, np.clip(sw / cnt, 1e-3, 1 - 1e-3), pi)
        done = np.abs(new - sigma) < 1e-4 * sigma
        sigma = np.where(live, new, sigma)
        live &= ~done
        if not live.any():
            break
    return sigma, rho, pi


def _smoothed_normals(vertices, faces, passes):
    """Vertex normals (n, 3) averaged ``passes`` times over the faces' corners (a noisy
    scan's normals are only used to check that a match faces the same way)."""
    n = vertex_normals(vertices, faces)
    for _ in range(passes):
        fn = n[faces].sum(1)
        acc = np.zeros_like(n)
        for c in range(3):
            acc[:, c] = np.bincount(faces.ravel(), weights=np.repeat(fn[:, c], 3),
                                    minlength=len(n))
        norm = np.linalg.norm(acc, axis=1, keepdims=True)
        n = np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)
    return n


def outward_orientation(vertices, normals, radius_mm=ORIENTATION_RADIUS_MM, n_points=600,
                        confident=ORIENTATION_CONFIDENCE, n_pool=1000):
    """+1 / −1 when the normals (n, 3) of a scan's vertices (n, 3) mm point mostly out of /
    into the surface's convex side, 0 when neither is clear.

    A face is convex at the scale of its parts (forehead, cheeks, nose, chin; the eye
    sockets are smaller), so an outward normal points away from the centroid c_i of the
    scan within ``radius_mm`` of vertex i: o = Σ nᵢᵀ(vᵢ − cᵢ) / Σ |nᵢᵀ(vᵢ − cᵢ)| over
    ``n_points`` vertices. The sign of o is the winding (scanners and exporters differ);
    |o| ≥ ``confident`` makes it usable (0.28–0.9 on face scans, pieces and halves
    included). Each c_i is the mean of a random pool of ``n_pool`` scan vertices within
    the ball (the same o to ~0.02 on scans of every defect profile, at a tenth or less
    of the cost of every vertex)."""
    rng = np.random.default_rng(0)
    sub = rng.choice(len(vertices), min(n_points, len(vertices)), replace=False)
    pool = vertices[rng.choice(len(vertices), min(n_pool, len(vertices)), replace=False)]
    nb = cKDTree(pool).query_ball_point(vertices[sub], radius_mm)
    c = np.array([pool[i].mean(0) if len(i) else vertices[j] for i, j in zip(nb, sub)])
    d = np.einsum("ij,ij->i", normals[sub], vertices[sub] - c)
    o = float(d.sum() / max(np.abs(d).sum(), 1e-12))
    return int(np.sign(o)) if abs(o) >= confident else 0


def local_noise(vertices, k=NOISE_NEIGHBOURS):
    """Local noise (n,) mm of a scan's vertices (n, 3) mm: the RMS distance of each vertex's
    k nearest neighbours from their least-squares plane (√ of the smallest eigenvalue of
    their covariance), then the median of that over the same neighbours (one spike does not
    make its neighbours rough). On the synthetic scans: 0.12 mm median where the range
    noise is 0.2 mm, 0.54 where 1.5 mm more is added (the profile measured wrongly)."""
    v = np.asarray(vertices, float)
    k = int(min(k, len(v)))
    _, nb = cKDTree(v).query(v, k=k)
    X = v[nb] - v[nb].mean(1, keepdims=True)
    lam = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", X, X) / k)[:, 0]
    return np.median(np.sqrt(np.maximum(lam, 0.0))[nb], axis=1)


class ScanSurface:
    """A scan indexed for :func:`surface_fit`: vertices (n, 3) mm, faces (m, 3) int.

    Attributes: vertices, normals (n, 3) (smoothed; outward when ``oriented``), oriented
    (bool: :func:`outward_orientation` was clear, so the pose search can tell a model
    placed inside out: :mod:`._pose`), border (n,) bool, tree (KDTree), noise (n,) mm
    (:func:`local_noise`), noise_ratio (n,) = max(noise / n₀, 1) with n₀ the scan's clean
    level (its NOISE_CLEAN_QUANTILE-th percentile, at least NOISE_FLOOR_MM), noisy_share (share of vertices with
    noise > NOISY_FACTOR n₀). The fit itself only checks that matched normals are
    parallel (a noisy scan's normals are unsure)."""

    def __init__(self, vertices, faces, smooth_passes=2):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        self.faces = f
        n = _smoothed_normals(self.vertices, f, smooth_passes)
        o = outward_orientation(self.vertices, n)
        self.oriented = o != 0
        self.normals = -n if o < 0 else n
        used = np.zeros(len(self.vertices), bool)
        used[f.ravel()] = True
        self.border = boundary_vertices(f, len(self.vertices)) | ~used
        self.tree = KDTree(self.vertices)
        self.noise = local_noise(self.vertices)
        n0 = max(float(np.percentile(self.noise, NOISE_CLEAN_QUANTILE)), NOISE_FLOOR_MM)
        self.noise_ratio = np.maximum(self.noise / n0, 1.0)
        self.noisy_share = float(np.mean(self.noise_ratio > NOISY_FACTOR))


class ModelSurface:
    """The model as a posable surface: mean (V, 3), whitened basis A = B L (3V, m),
    triangles, border (V,) bool. ``face(z)`` -> (V, 3) model frame.

    ``error_var`` (V,) mm², optional: the variance the truncated model cannot explain at
    each vertex (probabilistic PCA's residual variance, per vertex: the training faces'
    squared residual after projection, per coordinate). With it the data term weighs a
    residual at vertex i by (σ₀² + e_i)⁻¹, normalised to mean 1 over the residuals of a
    step (the robust scale σ keeps the overall level): the fit leans on the parts of a
    face the model can follow (σ₀ = ``SurfaceFitParams.min_sigma_mm``, the scan noise)."""

    def __init__(self, mb, L, triangles, error_var=None):
        self.mean = mb.mean
        self.L = L
        self.A = mb.basis @ L
        self.shape = mb.shape
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.border = boundary_vertices(self.triangles, len(self.mean))
        self.error_var = None if error_var is None else np.asarray(error_var, float)

    def face(self, z):
        return self.mean + (self.A @ z).reshape(-1, 3)


def _pose_face(ms, pose, z):
    s, R, t = pose
    return s * ms.face(z) @ R.T + t


def _correspondences(ms, scan, q, nq, model_ids, scan_ids, cap, normal_cos, rigid=None):
    """Both directions' matches at the posed model face q (V, 3) with normals nq.

    ``rigid`` = (KDTree of the unposed face, pose): q is that face posed, so direction B
    queries the scan points moved into the model frame instead of a tree of q (the same
    nearest vertices: a similarity keeps distance order).
    Returns (ia, pa, na, ja), (kb, pb, nb, jb): model vertex ids, scan points, the plane
    normal of each residual r = nᵀ(q_i − p) and the scan vertex ids."""
    d, j = scan.tree.query(q[model_ids], distance_upper_bound=cap)
    ok = np.isfinite(d)
    j = np.where(ok, j, 0)
    ok &= ~scan.border[j]
    ok &= np.abs(np.einsum("ij,ij->i", scan.normals[j], nq[model_ids])) > normal_cos
    A = (model_ids[ok], scan.vertices[j[ok]], nq[model_ids[ok]], j[ok])
    p = scan.vertices[scan_ids]
    if rigid is None:
        d, k = KDTree(q).query(p, distance_upper_bound=cap)
    else:
        tree, (s, R, t) = rigid
        d, k = tree.query((p - t) @ R / s, distance_upper_bound=cap / s)
    ok = np.isfinite(d)
    k = np.where(ok, k, 0)
    ok &= ~ms.border[k]
    ok &= np.abs(np.einsum("ij,ij->i", scan.normals[scan_ids], nq[k])) > normal_cos
    B = (k[ok], p[ok], nq[k[ok]], np.asarray(scan_ids)[ok])
    return A, B


def noise_scale(scan, scan_ids, params):
    """The per-residual σ scale (nᵢ / n₀)^p (k,) of the residuals at scan vertices
    ``scan_ids`` (k,), or None when the scan's noise is homogeneous (noisy_share below
    ``params.noisy_share``) or ``params.noise_power`` is 0 (module docstring)."""
    ratio = getattr(scan, "noise_ratio", None)
    if ratio is None or params.noise_power <= 0 or scan.noisy_share < params.noisy_share:
        return None
    return ratio[scan_ids] ** params.noise_power


def _linearize(ms, scan, A3, pose, z, model_ids, scan_ids, capture, params, shape,
               fixed=None):
    """Correspondences, residuals, IRLS weights and Jacobian at (pose, z) (module docstring).

    ``fixed`` = (face (V, 3), its normals, its KDTree) at this z, for a pose-only level
    (:func:`_fixed_face`: computed once, posed here).
    Returns dict: q (V, 3) posed face, nq its normals, ia / kb (model vertex of each
    residual, directions A / B), ids (n,) model vertex of every residual, r (n,) mm,
    rho (n,), sigma, pi, wdir (n,) ν / n_d, c (3,) centre of the pose update, J (n, 7 [+ m])."""
    s, R, t = pose
    V, m = len(ms.mean), A3.shape[2]
    if fixed is None:
        q = s * ms.face(z) @ R.T + t
        nq = vertex_normals(q, ms.triangles)
        rigid = None
    else:                       # normals of a similarity-posed face are the rotated ones
        q = s * fixed[0] @ R.T + t
        nq = fixed[1] @ R.T
        rigid = (fixed[2], pose)
    (ia, pa, na, ja), (kb, pb, nb, jb) = _correspondences(ms, scan, q, nq, model_ids,
                                                          scan_ids, capture, params.normal_cos,
                                                          rigid)
    ids = np.r_[ia, kb]
    nrm = np.r_[na, nb]
    r = np.einsum("ij,ij->i", nrm, q[ids] - np.r_[pa, pb])
    out = dict(q=q, nq=nq, ia=ia, kb=kb, ids=ids, r=r, na=na)
    if len(r) < 12:
        return out
    scale = noise_scale(scan, np.r_[ja, jb], params)
    sigma, rho, pi = robust_scale(r if scale is None else r / scale,
                                  max(capture, params.outlier_range_mm), params.min_sigma_mm)
    # ν / n_d: a direction's weight per used point is ν V / (points queried), so the
    # weight of the data does not depend on the level's subsampling
    wdir = np.r_[np.full(len(ia), V / len(model_ids)),
                 np.full(len(kb), V / max(len(scan_ids), 1))]
    if scale is not None:                   # heterogeneous scan noise: σᵢ = σ (nᵢ / n₀)^p
        wdir = wdir / scale ** 2
    if ms.error_var is not None:            # the model's own error, per vertex
        inv = 1.0 / (params.min_sigma_mm ** 2 + ms.error_var[ids])
        wdir = wdir * (inv / inv.mean())
    c = q.mean(0)
    qc = q[ids] - c
    J = np.empty((len(ids), 7 + (m if shape else 0)))
    J[:, 0:3] = nrm                                            # δt
    J[:, 3:6] = np.cross(qc, nrm)                                # δω about c: nᵀ(δω × q)
    J[:, 6] = np.einsum("na,na->n", nrm, qc)                     # δ log s about c
    if shape:
        J[:, 7:] = s * np.einsum("nb,nbm->nm", nrm @ R, A3[ids])
    out.update(sigma=sigma, rho=rho, pi=pi, wdir=wdir, c=c, J=J)
    return out


def _weights(lin, params):
    """IRLS weight (n,) of each residual: (ν / n_d) ρ_i / σ²."""
    return params.data_weight * lin["rho"] * lin["wdir"] / lin["sigma"] ** 2


def _normal_equations(lin, pose, z, params):
    """Gauss-Newton normal equations (H, g) of E at the linearization ``lin``."""
    J, r = lin["J"], lin["r"]
    w = _weights(lin, params)
    H = J.T @ (J * w[:, None])
    g = -J.T @ (w * r)
    logs = np.log(pose[0])
    H[6, 6] += 1.0 / params.scale_sd ** 2
    g[6] -= logs / params.scale_sd ** 2
    if J.shape[1] > 7:
        H[7:, 7:] += np.eye(len(z))
        g[7:] -= z
    H[np.diag_indices(len(H))] *= 1.0 + 1e-6
    H[np.diag_indices(len(H))] += 1e-9
    return H, g


def _update(pose, z, d, c):
    """The pose and parameters after the step d (δt, δω, δ log s about c [, δz])."""
    s, R, t = pose
    Rd = rotation_from_vector(d[3:6])
    e = np.exp(d[6])
    pose = (s * e, Rd @ R, e * (Rd @ (t - c)) + c + d[0:3])
    return pose, (z + d[7:] if len(d) > 7 else z)


def _fixed_face(ms, z):
    """The model face (V, 3) at z, its vertex normals and KDTree (model frame)."""
    face = ms.face(z)
    return face, vertex_normals(face, ms.triangles), KDTree(face)


def _iterate(ms, scan, A3, pose, z, model_ids, scan_ids, lev, params, history):
    """``lev.iterations`` Gauss-Newton / IRLS steps at one level; returns pose, z, cost."""
    cost = np.inf
    if params.fix_pose and not lev.shape:
        return pose, z, cost
    fixed = None if lev.shape else _fixed_face(ms, z)
    for _ in range(lev.iterations):
        lin = _linearize(ms, scan, A3, pose, z, model_ids, scan_ids, lev.capture_mm, params,
                         lev.shape, fixed)
        if "J" not in lin:
            break
        H, g = _normal_equations(lin, pose, z, params)
        w = _weights(lin, params)
        cost = float(np.sum(w * lin["r"] ** 2) + z @ z
                     + (np.log(pose[0]) / params.scale_sd) ** 2)
        if params.fix_pose:
            d = np.zeros(len(g))
            d[7:] = np.linalg.solve(H[7:, 7:], g[7:])
        else:
            d = np.linalg.solve(H, g)
        pose, z = _update(pose, z, d, lin["c"])
        step = np.sqrt(np.sum(d[0:3] ** 2) + np.sum((d[3:6] * 80.0) ** 2)
                       + (d[6] * 80.0) ** 2)
        history.append(dict(level=lev.capture_mm, n_a=int(len(lin["ia"])),
                            n_b=int(len(lin["kb"])), sigma=lin["sigma"], inliers=lin["pi"],
                            cost=cost, step_mm=float(step)))
        if step < 0.01 and (not lev.shape or np.linalg.norm(d[7:]) < 1e-3):
            break
    return pose, z, cost


def _finish(ms, scan, pose, z, params, scan_ids, cost, history):
    """The :class:`SurfaceFit` at (pose, z): final correspondences at full resolution."""
    V, m = len(ms.mean), ms.A.shape[1]
    cap = params.levels[-1].capture_mm
    lin = _linearize(ms, scan, ms.A.reshape(V, 3, m), pose, z, np.arange(V), scan_ids, cap,
                     params, False)
    q, nq, ia, kb, r = lin["q"], lin["nq"], lin["ia"], lin["kb"], lin["r"]
    if "rho" in lin:            # the linearization's own robust scale of these residuals
        sigma, rho, pi = lin["sigma"], lin["rho"], lin["pi"]
    else:
        sigma, rho, pi = robust_scale(r, max(cap, params.outlier_range_mm), params.min_sigma_mm)
    ra = r[:len(ia)]
    inl = rho[:len(ia)] > 0.5
    measured = np.zeros(V, bool)
    measured[ia[inl]] = True
    foot = np.full((V, 3), np.nan)
    foot[ia[inl]] = q[ia[inl]] - ra[inl, None] * lin["na"][inl]
    scan_used = float(np.mean(rho[len(ia):] > 0.5)) if len(kb) else 0.0
    scan_used *= len(kb) / max(len(scan_ids), 1)
    rr = float(np.sqrt(np.sum(rho * r * r) / max(rho.sum(), 1e-9))) if len(r) else np.inf
    chi2 = float(z @ z)
    return SurfaceFit(pose=pose, z=z, params=(ms.L @ z).reshape(ms.shape), face=q,
                      normals=nq, measured=measured, foot=foot, sigma=sigma, inlier_share=pi,
                      scan_used=scan_used, robust_rms=rr, chi2=chi2,
                      p=float(chdtrc(m, chi2)), cost=cost, history=history)


def surface_fit(ms, scan, pose, z=None, params=SurfaceFitParams()):
    """Fit the model's pose and parameters to a scan's surface (module docstring).

    Parameters
    ----------
    ms : ModelSurface
    scan : ScanSurface
    pose : (s, R, t)        start similarity model frame -> scan frame
    z : (m,) float, optional  start whitened parameters (default 0: the mean face)
    params : SurfaceFitParams
    Returns
    -------
    SurfaceFit
    """
    history = []
    pose, z, cost = refine(ms, scan, pose, z, params, history)
    order = np.random.default_rng(params.seed).permutation(len(scan.vertices))
    return _finish(ms, scan, pose, z, params, order[:params.levels[-1].scan_points], cost,
                   history)


def refine(ms, scan, pose, z=None, params=SurfaceFitParams(), history=None):
    """The Gauss-Newton / IRLS levels of :func:`surface_fit` without its final full-resolution
    correspondences: (pose (s, R, t), z (m,), cost); ``history`` (a list) gets the steps."""
    pose = (float(pose[0]), np.array(pose[1], float), np.array(pose[2], float))
    m = ms.A.shape[1]
    z = np.zeros(m) if z is None else np.array(z, float)
    V = len(ms.mean)
    order = np.random.default_rng(params.seed).permutation(len(scan.vertices))
    A3 = ms.A.reshape(V, 3, m)
    history = [] if history is None else history
    cost = np.inf
    for lev in params.levels:
        pose, z, cost = _iterate(ms, scan, A3, pose, z, np.arange(0, V, lev.model_stride),
                                 order[:lev.scan_points], lev, params, history)
    return pose, z, cost
