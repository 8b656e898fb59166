"""Animation of a face on the reference topology by the ICT expression blendshapes
(DESIGN.md §2.7 animate)."""
import difflib

import numpy as np

from stages.errors import InputError
from stages.geometry.procrustes import similarity_procrustes


def expression_weights(names, spec):
    """Blendshape weight vector from {name: weight}.

    Parameters
    ----------
    names : (E,) str       the blendshape names (53 ICT / ARKit-style)
    spec : dict or iterable of (name, weight)
    Returns
    -------
    (E,) float in [0, 1]
    Raises
    ------
    InputError  unknown name (with the closest names), weight not in [0, 1]
    """
    names = [str(n) for n in names]
    index = {n: i for i, n in enumerate(names)}
    lower = {n.lower(): n for n in names}
    w = np.zeros(len(names))
    items = spec.items() if isinstance(spec, dict) else spec
    for name, weight in items:
        key = index.get(name, index.get(lower.get(str(name).lower(), ""), None))
        if key is None:
            close = difflib.get_close_matches(str(name), names, n=3, cutoff=0.5)
            hint = f" (did you mean {', '.join(close)}?)" if close else \
                " (`mfm animate --list` names them)"
            raise InputError(f"unknown expression {name!r}{hint}")
        weight = float(weight)
        if not (np.isfinite(weight) and 0.0 <= weight <= 1.0):
            raise InputError(f"expression {name}: weight {weight:g} is outside [0, 1]")
        w[key] = weight
    return w


def animate(face, reference_vertices, modes, weights):
    """Apply expression blendshapes to a face on the reference topology.

    face' = face + s · (Σ_j w_j D_j) Rᵀ, where D_j (V, 3) are the blendshape
    displacements defined on the neutral reference and (s, R) the similarity
    reference -> face (least squares over all vertices): the displacements are
    scaled to the face's size and turned into its pose.

    Parameters
    ----------
    face : (V, 3) float, mm
    reference_vertices : (V, 3) float, mm
    modes : (E, V, 3) float, mm
    weights : (E,) float
    Returns
    -------
    (V, 3) float, mm
    """
    face = np.asarray(face, float)
    ref = np.asarray(reference_vertices, float)
    if face.shape != ref.shape:
        raise InputError(f"face has {len(face)} vertices; animate needs a face on the "
                         f"reference topology ({len(ref)} vertices), e.g. from mfm fit")
    w = np.asarray(weights, float).reshape(-1)
    nz = np.flatnonzero(w)
    if not len(nz):
        return face.copy()
    s, R, _ = similarity_procrustes(ref, face)
    disp = np.tensordot(w[nz], np.asarray(modes, float)[nz], axes=1)
    return face + s * disp @ R.T


