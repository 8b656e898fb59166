"""Random plausible faces from the model (DESIGN.md §2.7 sample)."""
import numpy as np

from stages.errors import InputError

from ._basis import model_basis, prior_root


def sample(model, n, seed=0, sigma=1.0, prior_cov=None, basis=None):
    """Random faces from the model (DESIGN.md §2.7 sample).

    W ~ N(0, σ² Σ) with Σ = diag(σ²_k) per region (or ``prior_cov``), face =
    φ + B w (the blended reconstruction, model frame).

    Parameters
    ----------
    n : int
    seed : int or numpy Generator
    sigma : float ≥ 0   scale of the standard deviations (0 = the mean face)
    prior_cov : (cK, cK) float, optional, mm²
    Returns
    -------
    faces : (n, V, 3) float, mm
    params : (n, c, K) float, mm
    """
    if int(n) < 1:
        raise InputError(f"n must be at least 1, got {n}")
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"sigma must be finite and >= 0, got {sigma}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    mb = model_basis(model) if basis is None else basis
    L = prior_root(mb, prior_cov)
    z = rng.standard_normal((int(n), L.shape[1]))
    w = sigma * z @ L.T
    faces = mb.mean[None] + (w @ mb.basis.T).reshape(int(n), -1, 3)
    return faces, w.reshape((int(n),) + mb.shape)


