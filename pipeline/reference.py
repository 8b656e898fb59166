"""Loading the shipped reference template and ICT blendshapes (package data)."""
import json
import os
from functools import lru_cache
from importlib import resources

import numpy as np

from stages.errors import InputError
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


REFERENCE_ARRAYS = ("vertices", "faces", "normals", "landmarks", "landmark_names")


def save_reference(path, reference, **provenance):
    """Write ``reference`` to an npz (the format ``mfm --reference REF.npz`` reads).

    Parameters
    ----------
    path : str
        Output ``.npz``; written atomically.
    reference : stages.reference.Reference
    provenance : JSON-able values
        Stored as the ``provenance`` entry (e.g. how the landmarks were calibrated).
    """
    arrays = {k: np.asarray(getattr(reference, k)) for k in REFERENCE_ARRAYS}
    if reference.landmark_triangles is not None:
        arrays["landmark_triangles"] = np.asarray(reference.landmark_triangles, np.int64)
        arrays["landmark_barycentric"] = np.asarray(reference.landmark_barycentric, np.float64)
    for k, v in (reference.extras or {}).items():
        arrays[f"extra_{k}"] = np.asarray(v)
    arrays["provenance"] = np.array(json.dumps(provenance, sort_keys=True))
    tmp = f"{path}.{os.getpid()}.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def read_reference(path):
    """A reference written by :func:`save_reference` (``REF.npz``), or the shipped
    one for ``None`` / ``"builtin"``.

    Raises InputError (naming the file) for a missing or malformed file."""
    if path is None or str(path) == "builtin":
        return load_reference()
    try:
        with np.load(path, allow_pickle=False) as d:
            missing = [k for k in REFERENCE_ARRAYS if k not in d.files]
            if missing:
                raise InputError(f"{path}: not an mfm reference (missing {', '.join(missing)})")
            ref = dict(vertices=d["vertices"].astype(np.float64),
                       faces=d["faces"].astype(np.int64),
                       normals=d["normals"].astype(np.float64),
                       landmarks=d["landmarks"].astype(np.int64),
                       landmark_names=d["landmark_names"])
            if "landmark_triangles" in d.files:
                ref.update(landmark_triangles=d["landmark_triangles"].astype(np.int64),
                           landmark_barycentric=d["landmark_barycentric"].astype(np.float64))
            extras = {k[len("extra_"):]: d[k] for k in d.files if k.startswith("extra_")}
    except InputError:
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"{path}: cannot read the reference ({type(exc).__name__}: {exc})")
    for a in ref.values():
        a.setflags(write=False)
    return Reference(**ref, extras=extras)
