"""Fit of the model to a registered face (DESIGN.md §2.7 fit, projection form):
W = [P_k⁺ (m_k − φ_k)] of the face aligned to the model frame."""
from dataclasses import dataclass

import numpy as np

from stages import pca
from stages.procrustes import apply_similarity, invert_similarity, similarity_procrustes

from ._basis import _check_face
from ._repair import repair


@dataclass(frozen=True, eq=False)
class FitResult:
    """Result of :func:`fit`.

    Attributes
    ----------
    params : (c, K) float, mm        W = [P_k⁺ (m_k − φ_k)] of the aligned face
    variances : (c, K) float, mm²    the model's σ²_k beside them
    reconstruction : (V, 3) float    model face φ + P w, blended, in the scan frame (mm)
    aligned : (V, 3) float           the face that was projected (model frame, mm)
    transform : (s, R, t)            similarity scan frame -> model frame
    residual : (V,) float, mm        |reconstruction − registered| (NaN where invalid)
    rms : float, mm                  RMS of residual over valid vertices
    filled : (V,) bool               vertices filled by the model before projecting
    """

    params: np.ndarray
    variances: np.ndarray
    reconstruction: np.ndarray
    aligned: np.ndarray
    transform: tuple
    residual: np.ndarray
    rms: float
    filled: np.ndarray


def fit(model, registered, valid=None, *, basis=None, prior_cov=None):
    """Fit the model to a registered face (paper §3; DESIGN.md §2.7 fit).

    The face is similarity-aligned to the model mean on its valid vertices
    (as the training faces were), missing vertices (if any) are filled by
    :func:`repair` (the model itself, DESIGN.md §2.5.2), and the aligned face is
    projected: W[:, k] = P_kᵀ (m_k − φ_k) (:func:`stages.pca.project`).
    Reconstruction g_k = φ_k + P_k w_k, blended, is returned in the scan frame.

    Parameters
    ----------
    model : RegionalModel
    registered : (V, 3) float, mm, scan frame
    valid : (V,) bool, optional (default: all finite vertices)
    prior_cov : (cK, cK) float, optional, mm² — prior of the fill (see :func:`repair`)
    Returns
    -------
    FitResult
    """
    x, valid = _check_face(model, registered, valid, "registered face")
    mean = pca.reconstruct(model, np.zeros((model.n_components, model.n_regions)))
    filled = ~valid
    if filled.any():
        rep = repair(model, x, valid, keep_measured=False, basis=basis, prior_cov=prior_cov)
        x = np.where(valid[:, None], x, rep.model_face)
    T = similarity_procrustes(x[valid], mean[valid])
    aligned = apply_similarity(x, *T)
    W = pca.project(model, aligned)
    recon = apply_similarity(pca.reconstruct(model, W), *invert_similarity(*T))
    res = np.linalg.norm(recon - np.asarray(registered, float), axis=1)
    res[~valid] = np.nan
    c = W.shape[0]
    var = np.stack([np.asarray(v[:c], float) for v in model.variances], axis=1)
    return FitResult(W, var, recon, aligned, T, res, float(np.sqrt(np.nanmean(res ** 2))),
                     filled)


