"""Loading the shipped reference template and ICT blendshapes (package data)."""
from functools import lru_cache
from importlib import resources

import numpy as np

from stages.reference import Reference


def data_path(name):
    """Path of a file shipped in ``pipeline/data``."""
    return resources.files("pipeline").joinpath("data", name)


@lru_cache(maxsize=None)
def load_reference():
    """The shipped reference template as a :class:`stages.reference.Reference`.

    Region weights (``regions.npz``, when present) go to ``extras``."""
    with data_path("reference.npz").open("rb") as fh:
        d = np.load(fh)
        ref = dict(vertices=d["vertices"], faces=d["faces"].astype(np.int64),
                   normals=d["normals"], landmarks=d["landmarks"].astype(np.int64),
                   landmark_names=d["landmark_names"])
    extras = {}
    regions = data_path("regions.npz")
    if regions.is_file():
        with regions.open("rb") as fh:
            r = np.load(fh, allow_pickle=False)
            extras = {k: r[k] for k in r.files}
    for a in ref.values():
        a.setflags(write=False)
    return Reference(**ref, extras=extras)


@lru_cache(maxsize=None)
def load_blendshapes():
    """The 53 ICT expression blendshapes on the reference vertices.

    Returns
    -------
    names : (53,) str
    modes : (53, V, 3) float32
        Displacements in mm for the neutral reference.
    """
    with data_path("ict_blendshapes.npz").open("rb") as fh:
        d = np.load(fh)
        return d["names"], d["modes"]
