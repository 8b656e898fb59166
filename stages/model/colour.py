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
