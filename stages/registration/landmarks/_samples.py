"""Data the landmark stage derives from the reference alone (computed once per
reference and parameter set, cached by ``Reference.derived``): its forward and up
directions and its random samples (global, start-search, refinement,
coarse-score, affine subsets; geodesic distances; the landmark patches)."""
import numpy as np

from ._common import _vector_area
from ._global import _global_sample
from ._local import _geodesic_from_landmarks, _patches


def reference_data(reference, p):
    """((forward (3,), up (3,)), samples dict of :func:`_samples`), cached per reference."""
    frame = reference.derived("landmarks.frame", _reference_frame)
    S = reference.derived(("landmarks.samples",) + tuple(getattr(p, k) for k in _SAMPLE_KEYS),
                          lambda r: _samples(r, p))
    return frame, S


def _reference_frame(ref):
    """The reference's forward (vector area) and up (longest axis, chin -> forehead,
    orthogonal to forward) unit directions, each (3,) float."""
    fwd = _vector_area(ref.vertices, ref.faces)
    fwd = fwd / np.linalg.norm(fwd)
    _, _, Vt = np.linalg.svd(ref.vertices - ref.vertices.mean(0), full_matrices=False)
    up = Vt[0] - (Vt[0] @ fwd) * fwd
    return fwd, up / np.linalg.norm(up)


_SAMPLE_KEYS = ("seed", "global_points", "inner_fraction", "inner_radius", "init_points",
                "refine_points", "coarse_points", "pre_patch_radii", "patch_radius",
                "patch_points", "patch_metric", "blend_sigma")


def _samples(ref, p):
    """The reference samples of :func:`find_landmarks`, drawn from one random stream
    (``seed``) in a fixed order; they depend on the reference and the parameters in
    ``_SAMPLE_KEYS`` only, so they are computed once per reference (``derived``).

    Returns a dict: ``gsel`` global sample ids, ``inner`` (V,) bool inner-face mask,
    ``isel``/``rsel``/``csel`` the start-search, refinement and coarse-score subsets
    of ``gsel``, ``geodesic`` (L, V) float or None, ``patches`` [(ids, groups)] per
    local pass (``pre_patch_radii`` then ``patch_radius``)."""
    rng = np.random.default_rng(p.seed)
    gsel, inner = _global_sample(ref, p, rng)
    isel = gsel[np.sort(rng.choice(len(gsel), min(p.init_points, len(gsel)), replace=False))]
    rsel = gsel[np.sort(rng.choice(len(gsel), min(p.refine_points, len(gsel)), replace=False))]
    csel = isel[np.sort(rng.choice(len(isel), min(p.coarse_points, len(isel)), replace=False))]
    geo = None
    if p.patch_metric == "geodesic":
        limit = max((p.patch_radius,) + tuple(p.pre_patch_radii) + (4 * p.blend_sigma,))
        geo = _geodesic_from_landmarks(ref, limit)
    radii = tuple(p.pre_patch_radii) + (p.patch_radius,)
    patches = [_patches(ref, radius, p.patch_points, rng, geo) for radius in radii]
    return dict(gsel=gsel, inner=inner, isel=isel, rsel=rsel, csel=csel, geodesic=geo,
                patches=patches)
