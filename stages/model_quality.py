"""Model outlierness (DESIGN.md §2.6, the LSFM approach) and the model figures of
DESIGN.md §4: compactness C(c), generalisation G(c), specificity S(c).

Outlierness: a face aligned to the model frame is projected, W = [P_kᵀ (m_k − φ_k)]
(c, K); its whitened parameters z = W / σ have squared norm χ² = Σ z², compared with
the χ² distribution with K·c degrees of freedom (p = P[χ²_{Kc} ≥ score]). Faces
with p below a threshold are flagged, the model is rebuilt without them.
"""
import numpy as np
from scipy.stats import chi2

from .pca import project, reconstruct, sample_parameters, truncate, whitened


def outlier_scores(model, faces):
    """χ² outlier scores of faces aligned to the model frame.

    Parameters
    ----------
    model : stages.pca.RegionalModel
    faces : (N, V, 3) float, mm

    Returns
    -------
    score : (N,) float
        Σ of squared whitened parameters (unitless).
    p : (N,) float
        Upper-tail probability under χ² with ``dof`` degrees of freedom.
    dof : int
        K·c (only components with positive variance count).
    """
    faces = np.asarray(faces, dtype=np.float64)
    Z = np.stack([whitened(model, project(model, f)) for f in faces]) if len(faces) \
        else np.zeros((0, model.n_components, model.n_regions))
    dof = int(sum(int(np.count_nonzero(v > 0)) for v in model.variances))
    score = (Z ** 2).sum(axis=(1, 2))
    return score, chi2.sf(score, max(dof, 1)), dof


def select_outliers(p, threshold=1e-4, max_fraction=0.1):
    """Boolean mask (N,) of faces to flag: p < threshold, at most ``max_fraction``·N
    of them (the smallest p first: "flag the worst")."""
    p = np.asarray(p, dtype=np.float64)
    cand = np.flatnonzero(p < threshold)
    cap = int(np.floor(max_fraction * len(p)))
    keep = cand[np.argsort(p[cand], kind="stable")][:cap]
    mask = np.zeros(len(p), dtype=bool)
    mask[keep] = True
    return mask


def per_vertex_error(a, b, valid=None):
    """Mean Euclidean distance (mm) between faces a, b (V, 3), over ``valid`` vertices."""
    d = np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1)
    return float(d.mean() if valid is None else d[valid].mean())


def compactness(variances, total_variance, c_max):
    """C(c) = Σ_{i ≤ c} σ²_i / total variance, for c = 1..c_max: (c_max,) float."""
    v = np.zeros(c_max)
    n = min(c_max, len(variances))
    v[:n] = np.asarray(variances)[:n]
    return np.cumsum(v) / total_variance if total_variance > 0 else np.ones(c_max)


def generalisation(model, faces, valid=None, c_values=(5,), regions=None):
    """G(c): mean per-vertex error (mm) of reconstructing held-out faces.

    Faces (N, V, 3) are aligned to the model frame; each is projected with the
    first c components per region and reconstructed (blended); the error is the
    mean over faces of the mean per-vertex distance on its valid vertices.
    ``regions`` (list of vertex-id arrays) also gives per-region errors.

    Returns dict: 'G' (len(c_values),) and, with ``regions``, 'G_region' (len(c), R).
    """
    faces = np.asarray(faces, dtype=np.float64)
    valid = np.ones(faces.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    G = np.zeros(len(c_values))
    GR = np.zeros((len(c_values), len(regions) if regions else 0))
    for j, c in enumerate(c_values):
        m = truncate(model, c)
        errs, rerrs = [], []
        for f, v in zip(faces, valid):
            d = np.linalg.norm(reconstruct(m, project(m, f)) - f, axis=1)
            errs.append(d[v].mean())
            if regions:
                rerrs.append([d[ids][v[ids]].mean() if v[ids].any() else np.nan
                              for ids in regions])
        G[j] = np.mean(errs)
        if regions:
            GR[j] = np.nanmean(np.asarray(rerrs), axis=0)
    out = {"G": G}
    if regions:
        out["G_region"] = GR
    return out


def specificity(model, train_faces, c_values=(5,), n_samples=100, seed=0, regions=None):
    """S(c): mean over random model samples of the mean per-vertex distance (mm) to the
    nearest training face (faces (N, V, 3) in the model frame).

    Returns dict: 'S' (len(c_values),) and, with ``regions``, 'S_region' (len(c), R)
    (nearest training face per region)."""
    T = np.asarray(train_faces, dtype=np.float64)
    S = np.zeros(len(c_values))
    SR = np.zeros((len(c_values), len(regions) if regions else 0))
    for j, c in enumerate(c_values):
        m = truncate(model, c)
        Ws = sample_parameters(m, n_samples, np.random.default_rng(seed))
        dmin, rmin = [], []
        for W in Ws:
            g = reconstruct(m, W)
            d = np.linalg.norm(T - g[None], axis=2)              # (N, V)
            dmin.append(d.mean(axis=1).min())
            if regions:
                rmin.append([d[:, ids].mean(axis=1).min() for ids in regions])
        S[j] = np.mean(dmin)
        if regions:
            SR[j] = np.mean(rmin, axis=0)
    out = {"S": S}
    if regions:
        out["S_region"] = SR
    return out
