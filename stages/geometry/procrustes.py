"""Similarity Procrustes alignment (Umeyama 1991) and generalised Procrustes of
registered faces before PCA (DESIGN.md §2.5 step 1)."""
import numpy as np


def similarity_procrustes(source, target, weights=None):
    """Least-squares similarity transform taking source onto target.

    Minimises Σ_i w_i ‖s R x_i + t − y_i‖² over scale s > 0, rotation R (det +1)
    and translation t (Umeyama 1991).

    Parameters
    ----------
    source, target : (n, 3) float, mm
        Corresponding points x_i, y_i.
    weights : (n,) float ≥ 0, optional
        Per-point weights (e.g. 0/1 for valid vertices).

    Returns
    -------
    s : float
    R : (3, 3) float
    t : (3,) float, mm
        so that ``apply_similarity(source, s, R, t) ≈ target``.
    """
    X = np.asarray(source, dtype=np.float64)
    Y = np.asarray(target, dtype=np.float64)
    if X.shape != Y.shape or X.ndim != 2 or X.shape[1] != 3:
        raise ValueError(f"source {X.shape} and target {Y.shape} must both be (n, 3)")
    w = np.ones(len(X)) if weights is None else np.asarray(weights, dtype=np.float64)
    wsum = w.sum()
    if wsum <= 0 or np.count_nonzero(w) < 3:
        raise ValueError("similarity_procrustes needs at least 3 points of positive weight")
    w = w / wsum
    mx, my = w @ X, w @ Y
    Xc, Yc = X - mx, Y - my
    cov = (Yc * w[:, None]).T @ Xc                       # (3, 3) Σ w y xᵀ
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    var_x = float(w @ np.einsum("ij,ij->i", Xc, Xc))
    s = float(D @ S) / var_x if var_x > 0 else 1.0
    t = my - s * R @ mx
    return s, R, t


def apply_similarity(points, s, R, t):
    """s R x + t for points (n, 3) -> (n, 3)."""
    return s * np.asarray(points, dtype=np.float64) @ np.asarray(R).T + np.asarray(t)


def invert_similarity(s, R, t):
    """The inverse (1/s, Rᵀ, −Rᵀt/s) of x' = s R x + t, so that
    ``apply_similarity(apply_similarity(x, s, R, t), *invert_similarity(s, R, t)) ≈ x``.

    s : float > 0; R : (3, 3) rotation; t : (3,) mm. Returns (s', R' (3, 3), t' (3,) mm)."""
    R = np.asarray(R, dtype=np.float64)
    return 1.0 / s, R.T, -(np.asarray(t, dtype=np.float64) @ R) / s


def generalized_procrustes(faces, valid, n_iter=5, reference=None, tol=1e-6):
    """Generalised Procrustes (similarity) of N faces on their valid vertices.

    Round 0 aligns every face to ``reference`` (or to the first face); each
    further round aligns every face to the current valid-weighted mean, itself
    re-aligned to the reference so that the frame and scale stay the reference's.

    Parameters
    ----------
    faces : (N, V, 3) float, mm
        Registered faces (invalid vertices may hold fills or anything finite).
    valid : (N, V) bool
        Vertices used for the fit.
    n_iter : int
        Rounds against the mean.
    reference : (V, 3) float, optional
        Frame to align to (e.g. the reference template).
    tol : float
        Stop when the mean moves less than this (mm, RMS per vertex).

    Returns
    -------
    aligned : (N, V, 3) float
        Every vertex (valid or not) transformed by its face's similarity.
    transforms : list of N (s, R, t)
    """
    faces = np.asarray(faces, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    N, V, _ = faces.shape
    anchor = faces[0] if reference is None else np.asarray(reference, dtype=np.float64)
    anchor_w = valid[0].astype(float) if reference is None else np.ones(V)
    target = anchor
    aligned = np.empty_like(faces)
    transforms = [None] * N
    for it in range(n_iter + 1):
        for i in range(N):
            wi = valid[i] * (anchor_w if it == 0 else 1.0)
            T = similarity_procrustes(faces[i], target, wi)
            transforms[i] = T
            aligned[i] = apply_similarity(faces[i], *T)
        cnt = valid.sum(axis=0)
        mean = np.einsum("nv,nvk->vk", valid.astype(float), aligned)
        has = cnt > 0
        new = target.copy()
        new[has] = mean[has] / cnt[has, None]
        new = apply_similarity(new, *similarity_procrustes(new, anchor, has * anchor_w))
        moved = np.sqrt(np.mean(np.sum((new - target) ** 2, axis=1)))
        target = new
        if it > 0 and moved < tol:
            break
    return aligned, transforms
