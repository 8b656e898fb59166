"""The per-region colour model (DESIGN.md §2.8): the shape model's machinery
(:mod:`stages.model.pca`) on (V, 3) colour arrays instead of (V, 3) coordinates: the
same regions, blending weights, incremental summaries, projection and reconstruction;
only the units differ (the chosen colour space instead of mm). The colour spaces and
CIEDE2000 live in :mod:`stages.geometry.colour` (re-exported here).
"""
import numpy as np

from stages.geometry.colour import (SPACES, VERSION, ciede2000, delta_e, error_summary,  # noqa: F401
                                    from_space, lab_to_linear, lab_to_srgb, linear_to_lab,
                                    linear_to_srgb, srgb_to_lab, srgb_to_linear, to_space)


# ----------------------------------------------------------------------------- colour model

def fill_missing(colour, valid, fill):
    """Colour (V, 3) with the invalid vertices taken from ``fill`` (V, 3) (e.g. the mean
    colour or the model's reconstruction, as missing shape is filled, §2.5 step 2)."""
    colour = np.asarray(colour, np.float64)
    valid = np.asarray(valid, bool)
    return np.where(valid[:, None], colour, np.asarray(fill, np.float64))


def fit_colour(model, space, srgb, valid, beta=1.0):
    """The colour model's parameters and face colour for measured colours (DESIGN.md
    §2.7, as repair's shape fit): W = (P_vᵀ P_v + β Σ⁻¹)⁻¹ P_vᵀ (c_v − φ_v) in the model's
    colour space over the valid vertices, c = φ + P W blended.

    Parameters
    ----------
    model : stages.model.pca.RegionalModel
        The colour model (means/components in ``space`` units).
    space : str
    srgb : (V, 3) float
        Measured sRGB colours (rows of invalid vertices ignored).
    valid : (V,) bool
    beta : float
        Prior weight (space units², e.g. ΔE-like units² for ``lab``).

    Returns
    -------
    W : (c, K) float
    colour : (V, 3) float
        sRGB in [0, 1]: the model's colour on every vertex.
    """
    from stages.model import pca

    x = to_space(np.clip(np.asarray(srgb, np.float64), 0, 1), space)
    W = pca.project_partial(model, x, np.asarray(valid, bool), beta)
    return W, from_space(pca.reconstruct(model, W), space)


def blend_measured(measured, valid, model_colour, faces, rings=4):
    """Measured colour kept, the model's elsewhere, with a transition (repair, §2.7): the
    weight of the measured colour is the valid mask averaged over the mesh's edge
    neighbours ``rings`` times, kept only on valid vertices (1 deep inside the measured
    part, falling to ~0.5 at its border, 0 outside); the blend is in CIELAB.

    measured, model_colour : (V, 3) sRGB; valid : (V,) bool; faces : (F, 3) int.
    Returns (V, 3) sRGB and the weights (V,)."""
    from scipy.sparse import coo_matrix

    valid = np.asarray(valid, bool)
    f = np.asarray(faces, np.int64)
    V = len(valid)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    A = coo_matrix((np.ones(len(i)), (i, j)), shape=(V, V)).tocsr()
    A.data[:] = 1.0
    A = A + coo_matrix((np.ones(V), (np.arange(V), np.arange(V))), shape=(V, V)).tocsr()
    deg = np.asarray(A.sum(1)).ravel()
    w = valid.astype(np.float64)
    for _ in range(int(rings)):
        w = (A @ w) / deg
    w = np.where(valid, w, 0.0)
    lab = w[:, None] * srgb_to_lab(measured) + (1 - w[:, None]) * srgb_to_lab(model_colour)
    return np.clip(lab_to_srgb(lab), 0, 1), w


# ----------------------------------------------------------------------------- model quality

def colour_compactness(model, train, c_max):
    """C(c) of a colour model, c = 1..c_max (DESIGN.md §4, as shape's
    ``stages.model.model_quality.compactness``): the variance its first c components
    per region keep over the training colours' total variance (in the model's colour
    space), pooled over the regions weighted by their total variance.

    model : RegionalModel (colour units); train : (N, V, 3) training colours in the
    model's space (complete: filled). Returns (c_max,) float in [0, 1], non-decreasing."""
    from stages.model import pca
    from stages.model.model_quality import compactness

    X = np.asarray(train, np.float64)
    tot = [float(np.sum(R.var(axis=0, ddof=1))) for R in pca.region_data(X, model.vertex_ids)]
    Ck = np.stack([compactness(v, t, c_max) for v, t in zip(model.variances, tot)], axis=1)
    return (Ck * np.asarray(tot)).sum(axis=1) / max(sum(tot), 1e-300)


def colour_generalisation(model, space, srgb, valid, c_values=(5,), beta=1e-9):
    """G(c) in ΔE: the held-out colours reconstructed with c components per region
    (``project_partial`` on each face's coloured vertices, β ≈ 0 as shape's G), mean
    CIEDE2000 (sRGB) over its coloured vertices, mean over faces; beside it the mean
    colour's same figure.

    srgb : (M, V, 3) held-out colours (sRGB in [0, 1]); valid : (M, V) bool.
    Returns dict: G (len(c),), G_median (len(c),) the median ΔE of all coloured
    vertices, mean_colour (the mean colour's G), mean_colour_median."""
    from stages.model import pca

    srgb = np.asarray(srgb, np.float64)
    valid = np.asarray(valid, bool)
    X = to_space(np.clip(srgb, 0, 1), space)
    mean = np.clip(from_space(model.mean_face(), space), 0, 1)
    G, Gm = np.zeros(len(c_values)), np.zeros(len(c_values))
    for j, c in enumerate(c_values):
        m = pca.truncate(model, c)
        de = [delta_e(np.clip(from_space(pca.reconstruct(m, pca.project_partial(
            m, x, ok, beta)), space), 0, 1)[ok], s[ok]) for x, s, ok in zip(X, srgb, valid)]
        G[j] = np.mean([d.mean() for d in de])
        Gm[j] = np.median(np.concatenate(de))
    dm = [delta_e(mean[ok], s[ok]) for s, ok in zip(srgb, valid)]
    return {"G": G, "G_median": Gm, "mean_colour": float(np.mean([d.mean() for d in dm])),
            "mean_colour_median": float(np.median(np.concatenate(dm)))}


def colour_specificity(model, space, train_srgb, c_values=(5,), n_samples=100, seed=0):
    """S(c) in ΔE: random colours of the model (c components per region, W ~ N(0, σ²))
    against the nearest training colour (nearest by the model space's Euclidean
    distance, the cheap stand-in), mean CIEDE2000 over the vertices, mean over samples.

    train_srgb : (N, V, 3) training colours (complete, sRGB). Returns (len(c),) float."""
    from stages.model import pca

    T = np.clip(np.asarray(train_srgb, np.float64), 0, 1)
    TX = to_space(T, space)
    S = np.zeros(len(c_values))
    for j, c in enumerate(c_values):
        m = pca.truncate(model, c)
        out = []
        for W in pca.sample_parameters(m, n_samples, np.random.default_rng(seed)):
            g = pca.reconstruct(m, W)
            near = int(np.argmin(np.sum((TX - g[None]) ** 2, axis=(1, 2))))
            out.append(delta_e(np.clip(from_space(g, space), 0, 1), T[near]).mean())
        S[j] = np.mean(out)
    return S
