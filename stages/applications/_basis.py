"""The model as an affine map and its prior (DESIGN.md §2.5 step 5, §2.7).

The blended reconstruction is affine in the parameters: with W (c, K) flattened
as ``w = W.reshape(-1)`` (index i·K + k for component i of region k),

    reconstruct(W) = φ + B w,        φ (V, 3) blended mean, B (3V, cK),

so every application (fit, repair, sample) works on the blended basis B. The prior
of w is N(0, Σ) with Σ = L Lᵀ (per-region variances, or a joint covariance of the
training parameters, :func:`parameter_covariance`).
"""
from dataclasses import dataclass

import numpy as np

from stages.model import pca
from stages.errors import InputError, ScanError

MIN_VALID = 30          # fewest valid vertices a fit/repair accepts


@dataclass(frozen=True, eq=False)
class ModelBasis:
    """The blended model as φ + B w (see module docstring).

    Attributes
    ----------
    mean : (V, 3) float, mm          blended mean face φ
    basis : (3V, cK) float           B, column i·K + k = reconstruct(e_ik) − φ
    prior_sd : (cK,) float, mm       σ of each parameter (√ of the model variances)
    shape : (c, K)
    """

    mean: np.ndarray
    basis: np.ndarray
    prior_sd: np.ndarray
    shape: tuple


def model_basis(model):
    """The affine map W -> reconstruct(model, W) as a :class:`ModelBasis`.

    Built from ``stages.model.pca.reconstruct`` itself (cK + 1 calls), so it follows the
    model's blending exactly."""
    c, K = model.n_components, model.n_regions
    W = np.zeros((c, K))
    mean = pca.reconstruct(model, W)
    B = np.empty((mean.size, c * K))
    for i in range(c):
        for k in range(K):
            W[i, k] = 1.0
            B[:, i * K + k] = (pca.reconstruct(model, W) - mean).reshape(-1)
            W[i, k] = 0.0
    sd = np.sqrt(np.maximum(np.stack([np.asarray(v[:c], float) for v in model.variances],
                                     axis=1), 0.0)).reshape(-1)
    return ModelBasis(mean, B, sd, (c, K))



def prior_root(mb, prior_cov):
    """L (cK, cK) with L Lᵀ = Σ (the prior covariance of w, mm²)."""
    if prior_cov is None:
        return np.diag(mb.prior_sd)
    C = np.asarray(prior_cov, float)
    n = mb.basis.shape[1]
    if C.shape != (n, n):
        raise ValueError(f"prior_cov must be ({n}, {n}), got {C.shape}")
    ev, U = np.linalg.eigh(0.5 * (C + C.T))
    return U * np.sqrt(np.maximum(ev, 0.0))


def parameter_covariance(W):
    """Sample covariance (cK, cK) mm² of training parameters W (n, c, K) (flattened i·K + k).

    A joint prior for :func:`repair`: the regions' parameters are correlated (a wide
    face has a wide chin), which the per-region variances alone do not say."""
    W = np.asarray(W, float)
    X = W.reshape(len(W), -1)
    X = X - X.mean(0)
    return X.T @ X / max(len(W) - 1, 1)

def residual_variance(model, faces, valid=None):
    """The variance (V,) mm² per vertex and coordinate that the truncated model cannot
    explain (probabilistic PCA's residual σ², here per vertex): the mean over aligned,
    complete training faces (N, V, 3) mm (model frame) of ‖x_i − g_i‖² / 3, g = the
    face's projection W = [P_kᵀ(m_k − φ_k)] reconstructed (DESIGN.md §2.5 step 5), over
    the faces where vertex i was measured (``valid`` (N, V) bool: a vertex filled by the
    model itself has no residual); a vertex measured in none gets the median."""
    faces = np.asarray(faces, float)
    valid = np.ones(faces.shape[:2], bool) if valid is None else np.asarray(valid, bool)
    acc = np.zeros(faces.shape[1])
    for f, ok in zip(faces, valid):
        d = np.sum((f - pca.reconstruct(model, pca.project(model, f))) ** 2, axis=1)
        acc += np.where(ok, d, 0.0)
    cnt = valid.sum(0)
    out = np.divide(acc, 3.0 * cnt, out=np.full(len(acc), np.nan), where=cnt > 0)
    return np.where(np.isfinite(out), out, np.nanmedian(out) if np.isfinite(out).any() else 0.0)


def effective_measurements(residual_eigenvalues):
    """A principled data weight ν of the surface fit (``SurfaceFitParams.data_weight``,
    the effective independent measurements per used point): the residual the truncated
    model leaves is correlated over the face, with n_eff = (Σλ)² / Σλ² independent
    directions (the participation ratio of the discarded components' variances λ of
    each region, summed over regions); ν = n_eff / V.

    residual_eigenvalues : list of K (r_k,) float mm² (variances of components c+1 …)
    Returns n_eff (float)."""
    n = 0.0
    for lam in residual_eigenvalues:
        lam = np.asarray(lam, float)
        lam = lam[lam > 0]
        if len(lam):
            n += float(lam.sum() ** 2 / np.sum(lam ** 2))
    return n


def _rows(vertex_ids):
    return (3 * np.asarray(vertex_ids)[:, None] + np.arange(3)).reshape(-1)



def _check_face(model, face, valid, what):
    face = np.asarray(face, dtype=np.float64)
    if face.shape != (model.n_vertices, 3):
        raise InputError(f"{what} has shape {face.shape}; the model needs "
                         f"({model.n_vertices}, 3) vertices on the reference topology")
    if valid is None:
        valid = np.ones(len(face), bool)
    valid = np.asarray(valid, bool) & np.isfinite(face).all(axis=1)
    if valid.shape != (model.n_vertices,):
        raise InputError(f"valid mask has shape {valid.shape}, expected ({model.n_vertices},)")
    n = int(valid.sum())
    if n < MIN_VALID:
        raise ScanError("fit", "too_little_data",
                        f"only {n} valid face vertices ({100.0 * n / len(face):.1f}% of the "
                        f"face); at least {MIN_VALID} are needed to fit the model")
    return np.where(valid[:, None], face, 0.0), valid

