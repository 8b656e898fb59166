"""The reference template: the shipped one (ICT face, with its blendshapes), a REF.npz
(``mfm calibrate``, ``mfm reference``), the one a store was built with.

The reference travels explicitly: a command reads the one it was given
(:func:`read_reference`: ``builtin`` or a REF.npz) or the one its store was built with
(:func:`store_reference`) and passes it on; a build's tasks read theirs once per
process (:func:`task_reference`)."""
import json
import os
from functools import lru_cache
from importlib import resources

import numpy as np

from stages.errors import InputError
from stages.template.reference import Reference

from .fingerprint import hash_bytes
from .store import open_store


def data_path(name):
    """Path of a file shipped in ``pipeline/data``."""
    return resources.files("pipeline").joinpath("data", name)


def load_reference():
    """The shipped template (:func:`builtin_reference`): the default of the commands
    that take ``--reference``."""
    return builtin_reference()


@lru_cache(maxsize=None)
def builtin_reference():
    """The shipped reference template as a :class:`stages.template.reference.Reference`.

    Region weights (``regions.npz``, when present) and the ICT expression blendshapes
    (``expression_modes`` (53, V, 3) mm: the landmark stage's expression prior) go to
    ``extras``."""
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
    extras["expression_modes"] = load_blendshapes()[1]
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
    reference : stages.template.reference.Reference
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
        return builtin_reference()
    return _read_file(os.path.abspath(os.fspath(path)), os.path.getmtime(path)
                      if os.path.isfile(path) else None)


@lru_cache(maxsize=8)
def _read_file(path, mtime):
    """:func:`read_reference` of a file, cached per path and modification time."""
    if mtime is None:
        raise InputError(f"{path}: no such reference file")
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


def task_reference(reference="builtin"):
    """The reference a build's task uses (``builtin`` or a REF.npz path; read once per
    process and file version: :func:`read_reference`)."""
    return read_reference(reference)


def reference_hash(reference="builtin"):
    """Content hash of a reference file (the shipped one for ``builtin``): what the
    stages see of it; the store records it (a change of reference reruns what depends
    on it). Cached per path and modification time."""
    if str(reference) == "builtin":
        return _hash_file("builtin", None)
    try:
        mtime = os.path.getmtime(reference)
    except OSError as exc:
        raise InputError(f"cannot read the reference {reference!r}: {exc.strerror or exc}")
    return _hash_file(os.path.abspath(os.fspath(reference)), mtime)


@lru_cache(maxsize=8)
def _hash_file(reference, mtime):
    f = data_path("reference.npz") if str(reference) == "builtin" else None
    try:
        with (f.open("rb") if f is not None else open(reference, "rb")) as fh:
            return hash_bytes(fh.read())
    except OSError as exc:
        raise InputError(f"cannot read the reference {reference!r}: {exc.strerror or exc}")


def store_reference(store):
    """The reference a store was built with (root attrs ``reference`` and
    ``reference_hash``; ``builtin`` for a store that names none).

    ``store``: the root group, or a path/URL (opened read-only). A store built with
    ``builtin`` gets :func:`load_reference` (the shipped one). Raises InputError
    when that REF.npz is gone or its content changed since the build."""
    root = store
    if not hasattr(root, "attrs"):
        root = open_store(store, mode="r")
    a = root.attrs.asdict() if hasattr(root.attrs, "asdict") else dict(root.attrs)
    name = a.get("reference") or "builtin"
    if str(name) == "builtin":
        return load_reference()
    if not os.path.isfile(name):
        raise InputError(f"the store was built with the reference {name!r}, which no longer "
                         "exists (put it back, or rebuild with `mfm build --reference`)")
    want = a.get("reference_hash")
    if want and reference_hash(name) != want:
        raise InputError(f"the reference {name!r} changed since the store was built "
                         "(rebuild with `mfm build`)")
    return read_reference(name)
