"""Model outlierness (DESIGN.md §2.6, the LSFM approach) and the model figures of
DESIGN.md §4: compactness C(c), generalisation G(c), specificity S(c).

Outlierness: a face aligned to the model frame is projected, W = [P_kᵀ (m_k − φ_k)]
(c, K), and whitened, z = W / σ (K·c values). In a global PCA the z_i are
uncorrelated and ‖z‖² ~ χ²_{Kc} (LSFM). The regions of a regional model overlap
and faces vary jointly across them, so the z of different regions are correlated:
the score is the Mahalanobis form d² = (z − z̄)ᵀ C⁻¹ (z − z̄) with z̄, C the mean and
covariance of the training faces' z (C = I gives back ‖z‖²). Its p-value is exact for
Gaussian data and finite N (the χ²_{Kc} limit as N → ∞): a face in the training set
has N d² / (N − 1)² ~ Beta(p/2, (N − p − 1)/2), a face outside it has
d² N (N − p) / (p (N² − 1)) ~ F(p, N − p), p = K·c. With too few training faces
(N ≤ p + 2) C is not estimable and d² = ‖z‖² against χ²_p is used. Faces with a
p-value below a threshold are flagged and the model is rebuilt without them.
"""
import numpy as np
# the upper tails of χ², Beta and F straight from scipy.special (what scipy.stats' sf
# calls, the same numbers): importing scipy.stats costs ~1.8 s of every model build
from scipy.special import betaincc, chdtrc, fdtrc

from .pca import project, project_partial, reconstruct, sample_parameters, truncate, whitened
from stages.geometry.surface import point_to_surface


def whitened_parameters(model, faces):
    """z = W / σ for faces (N, V, 3) mm aligned to the model frame: (N, K·c) unitless
    (region-major: z[:, k·c + j] = W[j, k] / σ_kj)."""
    faces = np.asarray(faces, dtype=np.float64)
    if not len(faces):
        return np.zeros((0, model.n_components * model.n_regions))
    return np.stack([whitened(model, project(model, f)).T.reshape(-1) for f in faces])


def outlier_scores(Z, in_training):
    """Outlier scores d² and p-values of whitened parameters.

    Parameters
    ----------
    Z : (N, p) float — :func:`whitened_parameters` of N faces
    in_training : (N,) bool — the faces the model (and C) were built from

    Returns
    -------
    d2 : (N,) float — Mahalanobis squared norm (unitless)
    p : (N,) float — upper-tail probability (Beta / F / χ², see module docs)
    dof : int — p = K·c
    """
    Z = np.asarray(Z, dtype=np.float64)
    tr = np.asarray(in_training, dtype=bool)
    N, dof = int(tr.sum()), Z.shape[1]
    if N <= dof + 2:
        d2 = (Z ** 2).sum(axis=1)
        return d2, chdtrc(dof, d2), dof
    mu = Z[tr].mean(axis=0)
    C = np.cov(Z[tr], rowvar=False)
    D = Z - mu
    d2 = np.einsum("ij,ij->i", D, np.linalg.lstsq(C, D.T, rcond=None)[0].T)
    p = np.empty(len(Z))
    p[tr] = betaincc(dof / 2, (N - dof - 1) / 2, np.clip(N * d2[tr] / (N - 1) ** 2, 0, 1))
    out = ~tr
    p[out] = fdtrc(dof, N - dof, d2[out] * N * (N - dof) / (dof * (N ** 2 - 1)))
    return d2, p, dof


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


def _surface_mean(points, face, triangles, valid=None):
    """Mean distance (mm) of points (V, 3) to the surface of ``face`` (V, 3) with
    ``triangles`` (its triangles with an invalid corner left out), over ``valid``."""
    f = np.asarray(face, np.float64)
    if valid is not None and not np.all(valid):
        f = np.where(np.asarray(valid)[:, None], f, np.nan)
    d = point_to_surface(points if valid is None else points[valid], f, triangles)
    return float(np.mean(d))


def generalisation(model, faces, valid=None, c_values=(5,), regions=None, triangles=None):
    """G(c): mean per-vertex error (mm) of reconstructing held-out faces.

    Faces (N, V, 3) are aligned to the model frame; each is projected with the
    first c components per region (W = P⁺(m − φ); for a face with invalid vertices,
    the least-squares fit to its valid vertices only, so that no filled vertex enters)
    and reconstructed (blended); the error is the mean over faces of the mean
    per-vertex distance on its valid vertices.
    ``regions`` (list of vertex-id arrays) also gives per-region errors.
    ``triangles`` (F, 3) also gives the surface error (DESIGN.md §4): the mean distance
    of the reconstruction's valid vertices to the held-out face's surface (point to
    triangle), which does not count a slide along the surface.

    Returns dict: 'G' (len(c_values),), with ``regions`` 'G_region' (len(c), R), with
    ``triangles`` 'G_surface' (len(c_values),).
    """
    faces = np.asarray(faces, dtype=np.float64)
    valid = np.ones(faces.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    G = np.zeros(len(c_values))
    GR = np.zeros((len(c_values), len(regions) if regions else 0))
    GS = np.zeros(len(c_values))
    for j, c in enumerate(c_values):
        m = truncate(model, c)
        errs, rerrs, serrs = [], [], []
        for f, v in zip(faces, valid):
            W = project(m, f) if v.all() else project_partial(m, f, v, beta=1e-9)
            r = reconstruct(m, W)
            d = np.linalg.norm(r - f, axis=1)
            errs.append(d[v].mean())
            if triangles is not None:
                serrs.append(_surface_mean(r, f, triangles, v))
            if regions:
                rerrs.append([d[ids][v[ids]].mean() if v[ids].any() else np.nan
                              for ids in regions])
        G[j] = np.mean(errs)
        if triangles is not None:
            GS[j] = np.mean(serrs)
        if regions:
            GR[j] = np.nanmean(np.asarray(rerrs), axis=0)
    out = {"G": G}
    if regions:
        out["G_region"] = GR
    if triangles is not None:
        out["G_surface"] = GS
    return out


def specificity(model, train_faces, c_values=(5,), n_samples=100, seed=0, regions=None,
                triangles=None, surface_candidates=3):
    """S(c): mean over random model samples of the mean per-vertex distance (mm) to the
    nearest training face (faces (N, V, 3) in the model frame).

    With ``triangles`` (F, 3), also the surface figure (DESIGN.md §4): the mean distance
    of the sample's vertices to the nearest training face's surface, the nearest among
    the ``surface_candidates`` training faces nearest per vertex.

    Returns dict: 'S' (len(c_values),), with ``regions`` 'S_region' (len(c), R)
    (nearest training face per region), with ``triangles`` 'S_surface' (len(c_values),)."""
    T = np.asarray(train_faces, dtype=np.float64)
    S = np.zeros(len(c_values))
    SR = np.zeros((len(c_values), len(regions) if regions else 0))
    SS = np.zeros(len(c_values))
    for j, c in enumerate(c_values):
        m = truncate(model, c)
        Ws = sample_parameters(m, n_samples, np.random.default_rng(seed))
        dmin, rmin, smin = [], [], []
        for W in Ws:
            g = reconstruct(m, W)
            d = np.linalg.norm(T - g[None], axis=2)              # (N, V)
            dmin.append(d.mean(axis=1).min())
            if triangles is not None:
                near = np.argsort(d.mean(axis=1))[:surface_candidates]
                smin.append(min(_surface_mean(g, T[i], triangles) for i in near))
            if regions:
                rmin.append([d[:, ids].mean(axis=1).min() for ids in regions])
        S[j] = np.mean(dmin)
        if triangles is not None:
            SS[j] = np.mean(smin)
        if regions:
            SR[j] = np.mean(rmin, axis=0)
    out = {"S": S}
    if regions:
        out["S_region"] = SR
    if triangles is not None:
        out["S_surface"] = SS
    return out
