"""Repair of a defective registered face (DESIGN.md §2.7 repair): the regularised
joint pose + shape fit w = (B_vᵀ B_v + β Σ⁻¹)⁻¹ B_vᵀ (m_v − φ_v) on the blended
basis (:mod:`._basis`), β by spatial cross-validation, and the smooth transition
from the measured part to the model face.

For non-overlapping regions and Σ = diag(σ²) the fit is exactly the per-region
formula of :func:`stages.model.pca.project_partial`.
"""
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from stages.geometry.icp import rotation_from_vector
from stages.errors import InputError
from stages.geometry.mesh import vertex_normals
from stages.geometry.nearest import KDTree
from stages.registration.warp import apply_tps, fit_tps
from stages.geometry.procrustes import apply_similarity, invert_similarity, similarity_procrustes

from ._basis import MIN_VALID, _check_face, _rows, model_basis, prior_root

BETA_GRID = np.logspace(-3, 4, 29)   # candidate β in mm² for cross-validation
BETA_POSE_GRID = np.logspace(-2, 3.5, 12)   # candidate β (mm²) of the pose-refitting CV
BETA_START = 1.0                     # β (mm²) of the first joint fit before cross-validation


def _spatial_folds(points, n_folds, seed=0, n_iter=10):
    """k-means labels (n,) int of points (n, 3): spatially contiguous folds."""
    rng = np.random.default_rng(seed)
    n_folds = max(2, min(n_folds, len(points) // 5))
    centres = points[rng.choice(len(points), n_folds, replace=False)]
    for _ in range(n_iter):
        lab = KDTree(centres).query(points)[1]
        for f in range(n_folds):
            if np.any(lab == f):
                centres[f] = points[lab == f].mean(0)
    return KDTree(centres).query(points)[1]


def choose_beta(A, r, labels, betas=BETA_GRID):
    """β by spatial cross-validation over the valid vertices.

    For each fold f, z_f(β) = (A_{¬f}ᵀ A_{¬f} + β I)⁻¹ A_{¬f}ᵀ r_{¬f} (whitened
    parameters, w = L z), scored by the squared error on the held-out fold.

    Parameters
    ----------
    A : (3n, m) float           whitened basis rows B_v L of the n valid vertices
    r : (3n,) float, mm         m_v − φ_v
    labels : (n,) int           fold of each valid vertex
    betas : (b,) float, mm²     candidates
    Returns
    -------
    beta : float (mm²), errors : (b,) float (mean squared held-out error, mm²)
    """
    lab3 = np.repeat(labels, 3)
    G, g = A.T @ A, A.T @ r
    m = A.shape[1]
    err = np.zeros(len(betas))
    for f in np.unique(labels):
        sel = lab3 == f
        Af, rf = A[sel], r[sel]
        Gt, gt = G - Af.T @ Af, g - Af.T @ rf
        for j, b in enumerate(betas):
            z = np.linalg.solve(Gt + b * np.eye(m), gt)
            err[j] += np.sum((Af @ z - rf) ** 2)
    err /= len(r)
    return float(betas[int(np.argmin(err))]), err


def choose_beta_posed(phi, A, meas, labels, start, betas=BETA_POSE_GRID, n_iter=6):
    """β by spatial cross-validation with the pose refitted per fold.

    For each fold f and candidate β, the joint pose + shape fit (:func:`_gauss_newton`,
    warm-started at ``start`` = (s, R, t, z)) on the other folds predicts the held-out
    vertices in the scan frame; the held-out squared error scores β. Refitting the
    pose matters when the valid part is one patch: pose and shape then trade off.

    phi : (n, 3) mean at the valid vertices; A : (3n, m) whitened basis rows;
    meas : (n, 3) measured valid vertices (scan frame, mm); labels : (n,) folds.
    Returns beta (mm²), errors (b,) mm².
    """
    n, m = len(phi), A.shape[1]
    A3 = A.reshape(n, 3, m)
    err = np.zeros(len(betas))
    for f in np.unique(labels):
        te, tr = labels == f, labels != f
        Atr = A3[tr].reshape(-1, m)
        for j, b in enumerate(betas):
            s, R, t, z, _ = _gauss_newton(phi[tr], Atr, meas[tr], b, *start, n_iter)
            pred = s * (phi[te] + (A3[te] @ z)) @ R.T + t
            err[j] += np.sum((pred - meas[te]) ** 2)
    err /= 3 * n
    return float(betas[int(np.argmin(err))]), err


def fit_partial(mb, face, valid, beta, L=None):
    """Regularised fit to valid vertices (DESIGN.md §2.7) on the blended basis.

    w = L z,  z = (Lᵀ B_vᵀ B_v L + β I)⁻¹ Lᵀ B_vᵀ (m_v − φ_v)
    (= (B_vᵀ B_v + β Σ⁻¹)⁻¹ B_vᵀ (m_v − φ_v) with Σ = L Lᵀ).

    Parameters
    ----------
    mb : ModelBasis
    face : (V, 3) float, mm, aligned to the model frame (invalid rows ignored)
    valid : (V,) bool
    beta : float, mm² (0 = least squares)
    L : (cK, cK) float, optional prior root (default diag σ)
    Returns
    -------
    W : (c, K) float, mm
    """
    L = np.diag(mb.prior_sd) if L is None else L
    rows = _rows(np.flatnonzero(valid))
    A = mb.basis[rows] @ L
    r = (np.asarray(face, float) - mb.mean)[valid].reshape(-1)
    m = A.shape[1]
    if beta > 0:
        z = np.linalg.solve(A.T @ A + beta * np.eye(m), A.T @ r)
    else:
        z = np.linalg.lstsq(A, r, rcond=None)[0]
    return (L @ z).reshape(mb.shape)


# candidate transitions measured -> model, chosen by cross-validation:
# ("none",), ("tps", λ) thin-plate spline of the residual, ("gp", ℓ mm) Gaussian process
TRANSITIONS = (("none", 0.0), ("tps", 0.0), ("tps", 10.0), ("gp", 4.0), ("gp", 8.0),
               ("gp", 16.0))
GP_NOISE = 0.05          # noise / signal variance ratio of the residual GP
FIELD_MAX_POINTS = 300   # valid vertices that carry the residual field


def _gauss(a, b, ell):
    d2 = (np.einsum("ij,ij->i", a, a)[:, None] + np.einsum("ij,ij->i", b, b)[None, :]
          - 2.0 * a @ b.T)
    return np.exp(-np.maximum(d2, 0.0) / (2.0 * ell * ell))


def _field(kind, par, X, d, Y):
    """Residual d (n, 3) at X (n, 3) carried to Y (m, 3) by one transition."""
    if kind == "none":
        return np.zeros((len(Y), 3))
    if kind == "tps":
        return apply_tps(fit_tps(X, X + d, par), Y) - Y
    K = _gauss(X, X, par) + GP_NOISE * np.eye(len(X))
    alpha = scipy.linalg.cho_solve(scipy.linalg.cho_factor(K, check_finite=False), d,
                                   check_finite=False)
    return np.vstack([_gauss(Y[i:i + 4096], X, par) @ alpha for i in range(0, len(Y), 4096)])


def residual_field(points, valid, residual, labels, fold_models=None, transitions=TRANSITIONS,
                   max_points=FIELD_MAX_POINTS, seed=0):
    """Smooth transition measured -> model: the residual carried over the face.

    The residual d_i = m_i − g_i (measured minus model face, model frame) on the
    valid vertices becomes a field over every vertex, one of
    - ``tps``: the thin-plate spline f(x) = x + Σ w_j ‖x − x_j‖ + a_0 + A x with
      f(x_j) = x_j + d_j (DESIGN.md §2.3, smoothing λ), which also absorbs a residual
      affine misfit and reproduces the measurement on the valid part;
    - ``gp``: d(x) = k(x, X)(K + ηI)⁻¹ d, k = exp(−‖x − y‖²/2ℓ²), which decays to
      the model face a few ℓ away from the data;
    - ``none``: the model face alone,
    chosen by spatial cross-validation over the folds ``labels``: for fold f the
    model face ``fold_models[f]`` fitted without fold f gives the training residual,
    the transition carries it to fold f, and the held-out squared error of model +
    field against the measurement scores it (without ``fold_models`` the full fit's
    residual is used, which favours ``none``).

    Parameters
    ----------
    points : (V, 3) float, mm      the model face (model frame)
    valid : (V,) bool
    residual : (V, 3) float, mm    measured − model face (rows of invalid vertices ignored)
    labels : (n_valid,) int        fold of each valid vertex
    fold_models : dict fold -> (n_valid, 3) float, optional
        Model face at the valid vertices fitted without that fold.
    Returns
    -------
    field : (V, 3) float, mm ; choice : str ; errors : (len(transitions),) mm²
    """
    vid = np.flatnonzero(valid)
    rng = np.random.default_rng(seed)
    X = points[vid]
    meas = X + residual[vid]
    errs = np.zeros(len(transitions))
    cnt = 0
    for f in (np.unique(labels) if len(transitions) > 1 else ()):
        te, tr = np.flatnonzero(labels == f), np.flatnonzero(labels != f)
        if len(tr) < 8:
            continue
        tr = tr[rng.choice(len(tr), min(max_points, len(tr)), replace=False)]
        g = X if fold_models is None else fold_models[f]
        d = meas - g
        for j, (kind, par) in enumerate(transitions):
            try:
                pred = g[te] + _field(kind, par, X[tr], d[tr], X[te])
            except (ValueError, np.linalg.LinAlgError):
                pred = np.full((len(te), 3), np.inf)
            errs[j] += np.sum((pred - meas[te]) ** 2)
        cnt += len(te)
    errs /= max(cnt, 1)
    j = int(np.argmin(errs))
    kind, par = transitions[j]
    sub = vid[rng.choice(len(vid), min(max_points, len(vid)), replace=False)]
    try:
        field = _field(kind, par, points[sub], residual[sub], points)
    except (ValueError, np.linalg.LinAlgError):
        kind, field = "none", np.zeros_like(points)
    name = kind if kind == "none" else (f"tps lambda={par:g}" if kind == "tps" else
                                         f"gp length={par:g}mm")
    return field, name, errs


def _fold_models(phi, A, r, labels, beta):
    """{fold: (n, 3) model face at the valid vertices fitted without that fold}."""
    lab3 = np.repeat(labels, 3)
    G, g = A.T @ A, A.T @ r
    m = A.shape[1]
    out = {}
    for f in np.unique(labels):
        sel = lab3 == f
        z = np.linalg.solve(G - A[sel].T @ A[sel] + max(beta, 1e-9) * np.eye(m),
                            g - A[sel].T @ r[sel])
        out[f] = phi + (A @ z).reshape(-1, 3)
    return out


@dataclass(frozen=True, eq=False)
class RepairResult:
    """Result of :func:`repair`.

    Attributes
    ----------
    vertices : (V, 3) float, mm     the repaired face in the scan frame
    model_face : (V, 3) float, mm   the model reconstruction alone, scan frame
    params : (c, K) float, mm       fitted parameters W
    beta : float, mm²               β used (chosen by cross-validation unless given)
    cv_errors : (b,) float, mm²     held-out error per candidate β (empty if β given)
    transform : (s, R, t)           similarity scan frame -> model frame
    transition : str                residual transfer chosen (:func:`residual_field`)
    iterations : int
    """

    vertices: np.ndarray
    model_face: np.ndarray
    params: np.ndarray
    beta: float
    cv_errors: np.ndarray
    transform: tuple
    transition: str
    iterations: int


def _skew_rows(q):
    """(n, 3) -> (n, 3, 3): the matrices −[q_i]× (d(ω × q_i)/dω)."""
    z = np.zeros(len(q))
    return -np.stack([np.stack([z, -q[:, 2], q[:, 1]], 1),
                      np.stack([q[:, 2], z, -q[:, 0]], 1),
                      np.stack([-q[:, 1], q[:, 0], z], 1)], 1)


def _gauss_newton(phi, A, meas, beta, s, R, t, z, n_iter, tol=1e-7):
    """Joint pose + shape fit in the scan frame (Gauss-Newton).

    Minimises Σ_i ‖s R (φ_i + A_i z) + t − m_i‖² / s² + β ‖z‖² over the similarity
    (s, R, t) (model -> scan) and the whitened parameters z (w = L z): the regularised
    fit of DESIGN.md §2.7 with the pose estimated together with the shape.

    phi : (n, 3) mean of the valid vertices; A : (3n, m) whitened basis rows;
    meas : (n, 3) measured valid vertices (scan frame, mm).
    Returns s, R, t, z, iterations.
    """
    n, m = len(phi), A.shape[1]
    A3 = A.reshape(n, 3, m)
    k = 0
    for k in range(1, n_iter + 1):
        y = phi + (A @ z).reshape(n, 3)
        q = s * y @ R.T                                   # rotated, scaled model points
        r = (meas - q - t).reshape(-1) / s
        J = np.empty((n, 3, 7 + m))
        J[:, :, 0:3] = np.eye(3)                          # δt
        J[:, :, 3:6] = _skew_rows(q)                      # δω (rotation left of R)
        J[:, :, 6] = q                                    # δ log s
        J[:, :, 7:] = s * np.einsum("ab,nbm->nam", R, A3)  # δz
        J = J.reshape(-1, 7 + m) / s
        H = J.T @ J
        g = J.T @ r
        H[7:, 7:] += beta * np.eye(m)
        g[7:] -= beta * z
        H[np.arange(7), np.arange(7)] *= 1 + 1e-9
        d = np.linalg.solve(H, g)
        t = t + d[0:3]
        R = rotation_from_vector(d[3:6]) @ R
        s = s * np.exp(d[6])
        z = z + d[7:]
        if np.sqrt(np.mean(np.sum((J @ d).reshape(n, 3) ** 2, 1))) < tol:
            break
    return s, R, t, z, k


def repair(model, registered, valid, *, beta=None, keep_measured=True, transition="tps",
           prior_cov=None, n_iter=30, n_folds=5, seed=0, basis=None, cv_pose="refit"):
    """Complete a defective registered face from its valid vertices (DESIGN.md §2.7).

    Fits the similarity model -> scan and the regularised parameters together
    (:func:`_gauss_newton`: w = (B_vᵀB_v + βΣ⁻¹)⁻¹B_vᵀ(m_v − φ_v) at the optimal pose),
    with β chosen by spatial cross-validation over the valid vertices (:func:`choose_beta`)
    unless given. The model face goes back to the scan frame; valid vertices keep
    their measured position with a smooth transition to the model face: the
    residual (measured − model) carried over the face by a thin-plate spline
    (``transition='tps'``, the default: it reproduces the measurement on the valid
    part and bends the model face smoothly towards it around), a Gaussian process
    (``'gp'``), or the candidate chosen by the cross-validation folds (``'cv'``),
    see :func:`residual_field`.

    Parameters
    ----------
    model : RegionalModel
    registered : (V, 3) float, mm, scan frame (invalid rows ignored, may be NaN)
    valid : (V,) bool
    beta : float, optional, mm²
    keep_measured : bool
    transition : {'tps', 'gp', 'cv'}
    cv_pose : {'refit', 'fixed'}
        Cross-validation of β refitting the pose per fold (:func:`choose_beta_posed`,
        default) or at the fixed current pose (:func:`choose_beta`, faster).
    prior_cov : (cK, cK) float, optional, mm²   joint prior Σ (default diag σ²)
    n_iter : int                Gauss-Newton steps per round (stops earlier on convergence)
    basis : ModelBasis, optional (precomputed :func:`model_basis`)
    Returns
    -------
    RepairResult
    Raises
    ------
    ScanError  (stage ``fit``, reason ``too_little_data``) with < MIN_VALID valid vertices
    """
    x, valid = _check_face(model, registered, valid, "registered face")
    mb = model_basis(model) if basis is None else basis
    L = prior_root(mb, prior_cov)
    vid = np.flatnonzero(valid)
    rows = _rows(vid)
    Bv = mb.basis[rows] @ L
    labels = _spatial_folds(mb.mean[vid], n_folds, seed)
    m = Bv.shape[1]
    xv = x[valid]
    z = np.zeros(m)
    # model -> scan similarity (s, R, t); start: the mean face onto the valid part
    s_, R, t = similarity_procrustes(mb.mean[valid], xv)
    cv = np.zeros(0)
    # β given: one joint fit. Otherwise start with a mild prior (BETA_START), then
    # alternate β by cross-validation at the current pose and the joint fit until β
    # settles (a strong prior at a poor start pose would otherwise confirm itself).
    b = BETA_START if beta is None else beta
    s_, R, t, z, it = _gauss_newton(mb.mean[valid], Bv, xv, b, s_, R, t, z, n_iter)
    for rnd in range(4 if (beta is None and cv_pose == "fixed") else 0):
        aligned = apply_similarity(x, *invert_similarity(s_, R, t))
        b_new, cv = choose_beta(Bv, (aligned - mb.mean)[valid].reshape(-1), labels)
        if rnd and b_new == b:
            break
        b = b_new
        s_, R, t, z, k = _gauss_newton(mb.mean[valid], Bv, xv, b, s_, R, t, z, n_iter)
        it += k
    if beta is None and cv_pose == "refit":
        b, cv = choose_beta_posed(mb.mean[valid], Bv, xv, labels, (s_, R, t, z))
        s_, R, t, z, k = _gauss_newton(mb.mean[valid], Bv, xv, b, s_, R, t, z, n_iter)
        it += k
    T = invert_similarity(s_, R, t)
    target = mb.mean + (mb.basis @ (L @ z)).reshape(-1, 3)
    aligned = apply_similarity(x, *T)
    W = (L @ z).reshape(mb.shape)
    model_scan = apply_similarity(target, s_, R, t)
    choice = "none"
    if keep_measured:
        res = np.where(valid[:, None], aligned - target, 0.0)
        folds = _fold_models(mb.mean[valid], Bv, (aligned - mb.mean)[valid].reshape(-1),
                             labels, b)
        cands = {"tps": (("tps", 0.0),), "gp": (("gp", 8.0),), "cv": TRANSITIONS}
        if transition not in cands:
            raise InputError(f"transition must be one of {', '.join(cands)}, not {transition!r}")
        field, choice, _ = residual_field(target, valid, res, labels, folds, cands[transition],
                                          seed=seed)
        out = apply_similarity(target + field, s_, R, t)
    else:
        out = model_scan
    return RepairResult(out, model_scan, W, float(b), cv, T, choice, it)


def scan_correspondences(face, triangles, scan_points, max_distance=3.0, max_tangential=1.5):
    """Closest-point correspondences of a complete face estimate on a (partial) scan.

    For every face vertex: the nearest scan point p; the vertex is valid when p
    lies within ``max_distance`` mm along the vertex normal n and within
    ``max_tangential`` mm across it (a vertex beyond the scan's border finds the
    border point off to the side and is left out). Its measured position is the
    point-to-plane foot f + n nᵀ(p − f) (moves along the normal only: the scan says
    where the surface is, not which point of it is vertex i).

    face : (V, 3) mm, triangles : (m, 3) int, scan_points : (n, 3) mm (same frame).
    Returns (measured (V, 3) mm, NaN where invalid; valid (V,) bool).
    """
    face = np.asarray(face, np.float64)
    pts = np.asarray(scan_points, np.float64)
    pts = pts[np.isfinite(pts).all(1)]
    V = len(face)
    if len(pts) == 0:
        return np.full((V, 3), np.nan), np.zeros(V, bool)
    n = vertex_normals(face, triangles)
    _, idx = KDTree(pts).query(face)
    d = pts[idx] - face
    along = np.einsum("ij,ij->i", d, n)
    across = np.linalg.norm(d - along[:, None] * n, axis=1)
    valid = (np.abs(along) <= max_distance) & (across <= max_tangential)
    meas = np.where(valid[:, None], face + along[:, None] * n, np.nan)
    return meas, valid


def repair_scan(model, registered, valid, scan_points, *, passes=2, max_distance=3.0,
                max_tangential=1.5, **kw):
    """Repair a partial scan in ``passes`` rounds (DESIGN.md §2.7).

    Pass 1 is :func:`repair` of the registration (registered (V, 3) mm, valid (V,)).
    Each further pass re-measures the valid part on the scan itself
    (:func:`scan_correspondences` from the previous pass's model face — a complete,
    better-posed face than the registration had from a small piece of scan) and
    repairs again; the pass is kept only if it finds at least as many valid
    vertices (a pose that lost the scan is not trusted).

    scan_points : (n, 3) mm, the (cleaned) scan in the same frame.
    Other keywords go to :func:`repair`. Returns (RepairResult, valid (V,) of the
    last accepted pass, list of dicts per pass: n_valid, beta).
    """
    res = repair(model, registered, valid, **kw)
    info = [{"pass": 1, "n_valid": int(np.sum(valid)), "beta_mm2": res.beta}]
    cur = np.asarray(valid, bool)
    for p in range(2, passes + 1):
        meas, ok = scan_correspondences(res.model_face, model.faces, scan_points,
                                        max_distance, max_tangential)
        if ok.sum() < max(MIN_VALID, 0.8 * cur.sum()):
            info.append({"pass": p, "n_valid": int(ok.sum()), "accepted": False})
            break
        res = repair(model, meas, ok, **kw)
        cur = ok
        info.append({"pass": p, "n_valid": int(ok.sum()), "beta_mm2": res.beta, "accepted": True})
    return res, cur, info


def keep_measured(face, measured, foot, length_mm=8.0, max_points=FIELD_MAX_POINTS, seed=0):
    """The measured geometry kept where trusted, with a smooth transition to the model face.

    d_i = foot_i − face_i (the point-to-plane foot of vertex i on the scan minus the
    model face) on the trusted vertices becomes a field over the face by the Gaussian
    process of :func:`residual_field` (length ``length_mm``): the trusted part moves
    onto the scan, the rest follows smoothly and returns to the model face a few
    lengths away from the data.

    face : (V, 3) float, mm; measured : (V,) bool; foot : (V, 3) float, mm (NaN elsewhere).
    Returns (V, 3) float, mm (same frame as face).
    """
    face = np.asarray(face, float)
    measured = np.asarray(measured, bool) & np.isfinite(foot).all(1)
    if measured.sum() < 3:
        return face.copy()
    res = np.where(measured[:, None], np.asarray(foot, float) - face, 0.0)
    field, _, _ = residual_field(face, measured, res, np.zeros(int(measured.sum()), int), None,
                                 (("gp", float(length_mm)),), max_points=max_points, seed=seed)
    return face + field
