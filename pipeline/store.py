"""The build's Zarr v3 store: every intermediate of every (scan, stage), the model
and the build's metadata. Layout (also in README ``## Store layout``)::

    /                      attrs: mfm_store (format), code_version, catalog, rejected, ...
    /scans/<scan_id>/      attrs: source, failure (or absent), flags (list, model/QC)
    /scans/<scan_id>/<stage>/<array>   one chunk per array (no two workers share a chunk)
                           stage attrs: fingerprint, version, params, seconds,
                           output_hash, committed (the commit marker, written last)
    /model/                the model (written by pipeline.modelbuild)

A stage's output is visible only once its ``committed`` attribute is true: the
arrays are written first and the commit marker last, so a write interrupted at any
moment leaves the stage invisible (``stage_fingerprint`` -> None) and it is redone.
"""
import os
import re
import shutil
import traceback as _tb

import numpy as np

from stages.errors import InputError, ScanError

STORE_FORMAT = 1
SCAN_ID_RE = re.compile(r"^[A-Za-z0-9._-]+$")


def is_url(path):
    """True for an fsspec URL (``s3://``, ``memory://``, ...), False for a local path."""
    s = os.fspath(path)
    return "://" in s and not s.startswith("file://")


def _local(path):
    s = os.fspath(path)
    return s[len("file://"):] if s.startswith("file://") else s


def open_store(url, mode="a", storage_options=None):
    """Open (mode ``a``/``w``: create if absent) or read (mode ``r``) the store.

    ``url`` is a local path or an fsspec URL (``s3://bucket/path``, ``memory://x``,
    ...) opened through zarr's FsspecStore. Returns the root ``zarr.Group``.
    Raises InputError when the store cannot be opened or is not an mfm store."""
    import zarr
    from zarr.storage import FsspecStore, LocalStore

    if mode not in ("r", "a", "w"):
        raise InputError(f"store mode must be r, a or w, not {mode!r}")
    url = os.fspath(url)
    try:
        if is_url(url):
            store = FsspecStore.from_url(url, storage_options=storage_options,
                                         read_only=(mode == "r"))
        else:
            path = _local(url)
            if os.path.exists(path) and not os.path.isdir(path):
                raise InputError(f"store {url!r} is a file, not a Zarr store folder")
            if mode == "r" and not os.path.isdir(path):
                raise InputError(f"no store at {url!r} (run `mfm build` first)")
            store = LocalStore(path, read_only=(mode == "r"))
        if mode == "w":
            root = zarr.open_group(store=store, mode="w", zarr_format=3)
        elif mode == "r":
            root = zarr.open_group(store=store, mode="r", zarr_format=3)
        else:
            root = zarr.open_group(store=store, mode="a", zarr_format=3)
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(f"no store at {url!r} (run `mfm build` first)")
    except Exception as exc:
        msg = str(exc).splitlines()[0] if str(exc) else ""
        raise InputError(f"cannot open store {url!r}: {type(exc).__name__}: {msg}")
    fmt = root.attrs.get("mfm_store")
    if fmt is None:
        if mode == "r":
            raise InputError(f"{url!r} is a Zarr group but not an mfm store")
        if len(list(root.keys())):
            raise InputError(f"{url!r} holds a Zarr group that is not an mfm store; "
                             "refusing to write into it")
        root.attrs["mfm_store"] = STORE_FORMAT
    elif fmt != STORE_FORMAT:
        raise InputError(f"store {url!r} has format {fmt}, this mfm writes {STORE_FORMAT}")
    return root


def check_scan_id(scan_id):
    """Raise InputError unless ``scan_id`` uses only letters, digits and ``._-``."""
    if not isinstance(scan_id, str) or not SCAN_ID_RE.match(scan_id) or scan_id in (".", ".."):
        raise InputError(f"bad scan id {scan_id!r}: use letters, digits and ._- only")
    return scan_id


def _scan_group(root, scan_id, create=False):
    check_scan_id(scan_id)
    if create:
        return root.require_group(f"scans/{scan_id}")
    try:
        return root[f"scans/{scan_id}"]
    except KeyError:
        return None


def _stage_group(root, scan_id, stage):
    try:
        return root[f"scans/{scan_id}/{stage}"]
    except KeyError:
        return None


def write_stage(root, scan_id, stage, arrays, attrs, fingerprint):
    """Write one (scan, stage) output: arrays first, the commit marker last.

    ``arrays``: name -> ndarray (each stored as one chunk); ``attrs``: JSON-able
    metadata (version, params, seconds, output_hash, ...). The previous output of
    the stage, if any, is first made invisible, then replaced."""
    if not isinstance(fingerprint, str) or not fingerprint:
        raise ValueError("fingerprint must be a non-empty string")
    scan = _scan_group(root, scan_id, create=True)
    grp = scan.require_group(stage)
    grp.attrs.put({"committed": False})          # invisible from here on
    old = set(grp.array_keys())
    for name, value in arrays.items():
        a = np.asarray(value)
        a = np.ascontiguousarray(a) if a.ndim else a
        chunks = tuple(max(1, n) for n in a.shape) if a.ndim else ()
        grp.create_array(name, shape=a.shape, dtype=a.dtype, chunks=chunks or "auto",
                         overwrite=True)
        if a.size:
            grp[name][...] = a
        elif a.ndim == 0:
            grp[name][()] = a
    for name in old - set(arrays):
        del grp[name]
    meta = dict(attrs)
    meta.update(fingerprint=fingerprint, arrays=sorted(arrays), committed=True)
    grp.attrs.put(_jsonable(meta))               # the commit marker, last


def stage_attrs(root, scan_id, stage):
    """The committed stage's attrs, or None (absent, uncommitted or unreadable)."""
    try:
        grp = _stage_group(root, scan_id, stage)
        if grp is None:
            return None
        a = grp.attrs.asdict()
    except Exception:
        return None
    return a if a.get("committed") is True else None


def stage_fingerprint(root, scan_id, stage):
    """Fingerprint of the committed (scan, stage) output, None unless committed."""
    a = stage_attrs(root, scan_id, stage)
    return a.get("fingerprint") if a else None


def read_stage(root, scan_id, stage, names=None):
    """``(arrays, attrs)`` of a committed (scan, stage); ``names`` limits the arrays.

    Raises KeyError when the stage is not committed."""
    attrs = stage_attrs(root, scan_id, stage)
    if attrs is None:
        raise KeyError(f"scan {scan_id!r} has no committed stage {stage!r}")
    grp = root[f"scans/{scan_id}/{stage}"]
    keys = attrs.get("arrays") or sorted(grp.array_keys())
    if names is not None:
        missing = set(names) - set(keys)
        if missing:
            raise KeyError(f"stage {stage!r} of {scan_id!r} has no arrays {sorted(missing)}")
        keys = list(names)
    return {k: np.asarray(grp[k][...]) for k in keys}, attrs


def list_scans(root):
    """Sorted ids of every scan present in the store (whatever its state)."""
    try:
        return sorted(root["scans"].group_keys())
    except KeyError:
        return []


def scan_attrs(root, scan_id):
    """The scan group's attrs (source, failure, flags, ...), {} when absent."""
    grp = _scan_group(root, scan_id)
    return grp.attrs.asdict() if grp is not None else {}


def update_scan_attrs(root, scan_id, **values):
    """Merge ``values`` into the scan group's attrs (creating the group)."""
    grp = _scan_group(root, scan_id, create=True)
    grp.attrs.update(_jsonable(values))


def record_failure(root, scan_id, stage, exc, fingerprint=None, reason=None):
    """Record that ``scan_id`` failed ``stage`` with ``exc`` (kept in the scan attrs).

    A ScanError keeps its own stage (e.g. ``read`` inside the cleanup task) and
    reason; any other exception gets reason ``exception`` (or ``reason``)."""
    if isinstance(exc, ScanError):
        stage_, reason, message = exc.stage, reason or exc.reason, exc.message
    else:
        stage_, reason = stage, reason or "exception"
        message = (str(exc).splitlines() or [""])[0]
    tb = "".join(_tb.format_exception(type(exc), exc, exc.__traceback__))
    failure = {"stage": stage_, "task": stage, "reason": reason,
               "exception": type(exc).__name__, "message": message,
               "traceback": tb[-8000:], "fingerprint": fingerprint}
    update_scan_attrs(root, scan_id, failure=failure)
    return failure


def clear_failure(root, scan_id):
    """Forget a recorded failure of ``scan_id`` (it is being rebuilt)."""
    grp = _scan_group(root, scan_id)
    if grp is not None and "failure" in grp.attrs:
        del grp.attrs["failure"]


def scan_failure(root, scan_id):
    """The failure record of ``scan_id`` (stage, reason, exception, message,
    traceback, ...) or None."""
    try:
        return scan_attrs(root, scan_id).get("failure")
    except InputError:
        return None


def remove_stage(root, scan_id, stage):
    """Delete one (scan, stage) output."""
    grp = _scan_group(root, scan_id)
    if grp is not None and stage in grp:
        del grp[stage]


def remove_scan(root, scan_id):
    """Delete a scan and everything stored for it."""
    check_scan_id(scan_id)
    try:
        scans = root["scans"]
    except KeyError:
        return
    if scan_id in scans:
        del scans[scan_id]
        _rmtree_local(root, f"scans/{scan_id}")


def _rmtree_local(root, path):
    """zarr leaves empty folders behind on a LocalStore; tidy them."""
    from zarr.storage import LocalStore

    store = root.store
    if isinstance(store, LocalStore):
        p = os.path.join(str(store.root), root.path, path)
        shutil.rmtree(p, ignore_errors=True)


def _jsonable(obj):
    """Convert numpy scalars/arrays and tuples in ``obj`` to plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None if np.isnan(obj) else (1e308 if obj > 0 else -1e308)
    return obj
