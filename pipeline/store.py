"""The build's Zarr v3 store: every intermediate of every (scan, stage), the model
and the build's metadata. Layout (also in README ``## Store layout``)::

    /                      attrs: mfm_store (format), code_version, catalog, rejected, ...
    /scans/<scan_id>/      attrs: source, failure (or absent), flags (list, model/QC)
    /scans/<scan_id>/<stage>/<array>   one chunk per array (no two workers share a chunk)
                           stage attrs: fingerprint, version, params, seconds,
                           output_hash, arrays (every array's name), small_arrays
                           (arrays of <= SMALL_ARRAY_ELEMENTS elements: dtype, shape,
                           base64 bytes), committed (the commit marker, written last)
    /model/                the model (written by pipeline.modelbuild)
    /index/                the consolidated index (see :func:`load_index`): attrs format;
                           ``index/rows.json.gz`` one gzip JSON object (every scan's
                           attrs and committed stages' fingerprint, output_hash,
                           seconds) and ``index/dirty/<scan_id>`` markers

A stage's output is visible only once its ``committed`` attribute is true: the
arrays are written first and the commit marker last, so a write interrupted at any
moment leaves the stage invisible (``stage_fingerprint`` -> None) and it is redone.

The per-scan groups are the truth; the index is a cache of them that planning,
``mfm status`` and the report read in a few requests instead of ~16 per scan. Every
writer of a scan's state here (:func:`write_stage`, :func:`update_scan_attrs`,
:func:`remove_stage`, :func:`remove_scan`, ...) first writes the scan's dirty marker
``index/dirty/<scan_id>``; :func:`load_index` reads the index blob, lists the markers
and the scans, and reads back from their groups the scans that are marked, new,
or missing from it (all of them when the blob is absent, unreadable or of another
format: :func:`rebuild_index`); :func:`save_index` writes the blob whole (one
object, gzip-checked) and only then deletes the markers it covers. So a build killed
at any moment leaves an index that is right once its markers are applied. The blob
also keeps every entry's :func:`entry_digest` (what the report's no-op check hashes,
:meth:`ScanIndex.content_key`); :func:`open_metadata` reads a local store's attrs and
index without importing zarr (``mfm status``).
"""
import base64
import gzip
import json
import functools
import os
import re
import shutil
import traceback as _tb
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from stages.errors import InputError, ScanError

from .fingerprint import canonical_json, hash_bytes

STORE_FORMAT = 2
#: formats this mfm reads and writes (format 1 kept every array as a Zarr array; a
#: format-1 store opened for writing is marked 2: its new stages keep small arrays in attrs)
READABLE_FORMATS = (1, 2)
#: arrays of at most this many elements are kept in their stage's attrs (``small_arrays``:
#: dtype, shape, base64 of the bytes), not as Zarr arrays of their own: a Zarr array costs
#: two objects and ~15 ms CPU to write; the landmarks and the warp's coefficients are
#: 14 of a scan's 26 arrays
SMALL_ARRAY_ELEMENTS = 4096
SCAN_ID_RE = re.compile(r"^[A-Za-z0-9._-]+$")


def is_url(path):
    """True for an fsspec URL (``s3://``, ``memory://``, ...), False for a local path."""
    s = os.fspath(path)
    return "://" in s and not s.startswith("file://")


def _local(path):
    s = os.fspath(path)
    return s[len("file://"):] if s.startswith("file://") else s


def open_store_cached(url, mode="a", storage_options=None):
    """:func:`open_store`, opened once per process for each (url, mode, options): what a
    task on a Dask worker uses (the build's stages and QC, the report's thumbnails)."""
    return _open_cached(os.fspath(url), mode, canonical_json(storage_options))


@functools.lru_cache(maxsize=8)
def _open_cached(url, mode, options_json):
    return open_store(url, mode=mode, storage_options=json.loads(options_json))


def open_store(url, mode="a", storage_options=None):
    """Open (mode ``a``/``w``: create if absent) or read (mode ``r``) the store.

    ``url`` is a local path or an fsspec URL (``s3://bucket/path``, ``memory://x``,
    ...) opened through zarr's FsspecStore. Returns the root ``zarr.Group``.
    Raises InputError when the store cannot be opened or is not an mfm store."""
    import zarr  # lazy: zarr, `mfm status` runs without it
    from zarr.storage import FsspecStore, LocalStore  # lazy: zarr, `mfm status` runs without it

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
    elif fmt not in READABLE_FORMATS:
        raise InputError(f"store {url!r} has format {fmt}, this mfm reads formats "
                         f"{', '.join(map(str, READABLE_FORMATS))}")
    elif fmt != STORE_FORMAT and mode != "r":
        root.attrs["mfm_store"] = STORE_FORMAT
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
    mark_dirty(root, scan_id)
    scan = _scan_group(root, scan_id, create=True)
    grp = scan.require_group(stage)
    grp.attrs.put({"committed": False})          # invisible from here on
    old = set(grp.array_keys())
    small, big = {}, set()
    for name, value in arrays.items():
        a = np.asarray(value)
        if a.size <= SMALL_ARRAY_ELEMENTS and a.dtype.kind in "biufc":
            small[name] = _encode_small(a)
            continue
        big.add(name)
        a = np.ascontiguousarray(a) if a.ndim else a
        chunks = tuple(max(1, n) for n in a.shape) if a.ndim else ()
        arr = grp.create_array(name, shape=a.shape, dtype=a.dtype, chunks=chunks or "auto",
                               overwrite=True)
        if a.size:
            arr[...] = a
        elif a.ndim == 0:
            arr[()] = a
    for name in old - big:
        del grp[name]
    meta = dict(attrs)
    meta.update(fingerprint=fingerprint, arrays=sorted(arrays), committed=True)
    meta = _jsonable(meta)
    if small:
        meta["small_arrays"] = small
    grp.attrs.put(meta)                          # the commit marker, last


def write_array(grp, name, a):
    """One array into a Zarr group as a single chunk (replacing one of that name): the
    model groups' writer (a stage's arrays go through :func:`write_stage`)."""
    a = np.ascontiguousarray(np.asarray(a))
    grp.create_array(name, shape=a.shape, dtype=a.dtype,
                     chunks=tuple(max(1, n) for n in a.shape) if a.ndim else "auto",
                     overwrite=True)
    if a.size:
        grp[name][...] = a


def _encode_small(a):
    """A small array as JSON: ``{dtype, shape, data}`` (data: base64 of its C-order
    bytes, so every value, NaN included, and the dtype come back exactly)."""
    return {"dtype": a.dtype.str, "shape": list(a.shape),          # tobytes: C order
            "data": base64.b64encode(a.tobytes()).decode("ascii")}


def _decode_small(d):
    return np.frombuffer(base64.b64decode(d["data"]), dtype=np.dtype(d["dtype"])) \
        .reshape(tuple(d["shape"])).copy()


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


def read_stage(root, scan_id, stage, names=None, optional=()):
    """``(arrays, attrs)`` of a committed (scan, stage); ``names`` limits the arrays,
    ``optional`` adds those of its names that the stage wrote.

    Raises KeyError when the stage is not committed."""
    attrs = stage_attrs(root, scan_id, stage)
    if attrs is None:
        raise KeyError(f"scan {scan_id!r} has no committed stage {stage!r}")
    small = attrs.pop("small_arrays", None) or {}
    keys = attrs.get("arrays")
    if optional and names is not None:
        have = set(keys) if keys else set(small) | set(root[f"scans/{scan_id}/{stage}"].array_keys())
        names = list(names) + [n for n in optional if n in have and n not in names]
    grp = None
    if not keys or any(k not in small for k in (names if names is not None else keys)):
        grp = root[f"scans/{scan_id}/{stage}"]
        keys = keys or sorted(grp.array_keys())
    if names is not None:
        missing = set(names) - set(keys)
        if missing:
            raise KeyError(f"stage {stage!r} of {scan_id!r} has no arrays {sorted(missing)}")
        keys = list(names)
    return {k: _decode_small(small[k]) if k in small else np.asarray(grp[k][...])
            for k in keys}, attrs


def list_scans(root):
    """Sorted ids of every scan present in the store (whatever its state): one
    listing of ``scans/`` (not one metadata read per scan, as ``group_keys``)."""
    return sorted(k for k in _list_dir(root, "scans") if k != "zarr.json" and
                  SCAN_ID_RE.match(k) and k not in (".", ".."))


def scan_attrs(root, scan_id):
    """The scan group's attrs (source, failure, flags, ...), {} when absent."""
    grp = _scan_group(root, scan_id)
    return grp.attrs.asdict() if grp is not None else {}


def update_scan_attrs(root, scan_id, **values):
    """Merge ``values`` into the scan group's attrs (creating the group)."""
    mark_dirty(root, scan_id)
    grp = _scan_group(root, scan_id, create=True)
    grp.attrs.update(_jsonable(values))


def record_failure(root, scan_id, stage, exc, fingerprint=None, reason=None, optional=False):
    """Record that ``scan_id`` failed ``stage`` with ``exc`` (kept in the scan attrs:
    ``failure``, or for an ``optional`` stage ``stage_failures[stage]``: the scan stays
    registered).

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
    if optional:
        others = dict(scan_attrs(root, scan_id).get("stage_failures") or {})
        update_scan_attrs(root, scan_id, stage_failures=dict(others, **{stage: failure}))
    else:
        update_scan_attrs(root, scan_id, failure=failure)
    return failure


def clear_failure(root, scan_id, stage=None):
    """Forget a recorded failure of ``scan_id`` (it is being rebuilt): the scan's
    ``failure``, or with ``stage`` that optional stage's entry of ``stage_failures``."""
    grp = _scan_group(root, scan_id)
    if grp is None:
        return
    if stage is None:
        if "failure" in grp.attrs:
            mark_dirty(root, scan_id)
            del grp.attrs["failure"]
        return
    others = dict(grp.attrs.get("stage_failures") or {})
    if stage in others:
        mark_dirty(root, scan_id)
        others.pop(stage)
        if others:
            grp.attrs["stage_failures"] = others
        else:
            del grp.attrs["stage_failures"]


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
        mark_dirty(root, scan_id)
        del grp[stage]


def remove_scan(root, scan_id):
    """Delete a scan and everything stored for it."""
    check_scan_id(scan_id)
    try:
        scans = root["scans"]
    except KeyError:
        return
    if scan_id in scans:
        mark_dirty(root, scan_id)
        del scans[scan_id]
        _rmtree_local(root, f"scans/{scan_id}")


def _rmtree_local(root, path):
    """zarr leaves empty folders behind on a LocalStore; tidy them."""
    from zarr.storage import LocalStore  # lazy: zarr, `mfm status` runs without it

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


# ----------------------------------------------------------------------------- the index

INDEX_FORMAT = 2          # 2: + every entry's digest (1: read, the digests computed)
INDEX_BLOB = "index/rows.json.gz"
INDEX_DIRTY = "index/dirty"
#: the stage attrs an index entry keeps (what planning, status and the report read)
INDEX_STAGE_KEYS = ("fingerprint", "output_hash", "seconds")


def _key(root, path):
    return f"{root.path}/{path}" if root.path else path


def _sync(coro):
    from zarr.core.sync import sync  # lazy: zarr, `mfm status` runs without it
    return sync(coro)


def _local_dir(root):
    """The folder of a local store's root group, or None (an object store)."""
    if isinstance(root, MetadataView):
        return root.folder
    from zarr.storage import LocalStore  # lazy: zarr, `mfm status` runs without it

    if isinstance(root.store, LocalStore):
        return os.path.join(str(root.store.root), root.path)
    return None


def _list_dir(root, path):
    """Names directly under ``path`` (one listing request; [] when absent)."""
    folder = _local_dir(root)
    if folder is not None:                  # 10,000 names: os.listdir 15x faster
        try:
            return os.listdir(os.path.join(folder, path))
        except (FileNotFoundError, NotADirectoryError):
            return []

    async def go():
        return [k.rstrip("/") async for k in root.store.list_dir(_key(root, path))]
    try:
        return _sync(go())
    except FileNotFoundError:
        return []


def _get_bytes(root, path):
    folder = _local_dir(root)
    if folder is not None:
        try:
            with open(os.path.join(folder, path), "rb") as fh:
                return fh.read()
        except (FileNotFoundError, NotADirectoryError):
            return None
    from zarr.core.buffer import default_buffer_prototype  # lazy: zarr, `mfm status` runs without it
    buf = _sync(root.store.get(_key(root, path), prototype=default_buffer_prototype()))
    return None if buf is None else buf.to_bytes()


class _Attrs(dict):
    """A group's attrs as read from its ``zarr.json`` (``asdict`` as zarr's)."""

    def asdict(self):
        return dict(self)


class MetadataView:
    """A local store opened for reading its root attrs, its index and listings with
    plain file reads, without importing zarr (~0.5 s of `mfm status`): ``attrs``, and
    ``view[path]`` (a scan group that must be read back, say) from the zarr group,
    opened then. Made by :func:`open_metadata`."""

    path = ""

    def __init__(self, folder, attrs):
        self.folder, self.attrs = folder, _Attrs(attrs)
        self.store = self           # read_only, as a zarr store says it
        self.read_only = True
        self._group = None

    def __getitem__(self, key):
        if self._group is None:
            self._group = open_store(self.folder, mode="r")
        return self._group[key]


def open_metadata(url, storage_options=None):
    """The store read-only for what planning-free readers use (its attrs and index,
    :func:`load_index`, :func:`list_scans`): a :class:`MetadataView` of a local store,
    else :func:`open_store` ``(url, "r")``. Raises InputError as :func:`open_store`."""
    if is_url(url):
        return open_store(url, mode="r", storage_options=storage_options)
    folder = _local(os.fspath(url))
    try:
        with open(os.path.join(folder, "zarr.json"), "rb") as fh:
            meta = json.loads(fh.read())
    except (OSError, ValueError):
        return open_store(url, mode="r")          # its errors, word for word
    attrs = meta.get("attributes") if isinstance(meta, dict) else None
    if not isinstance(attrs, dict) or meta.get("zarr_format") != 3 or \
            meta.get("node_type") != "group" or attrs.get("mfm_store") not in READABLE_FORMATS:
        return open_store(url, mode="r")
    return MetadataView(folder, attrs)


def _set_bytes(root, path, data):
    from zarr.core.buffer import default_buffer_prototype  # lazy: zarr, `mfm status` runs without it
    _sync(root.store.set(_key(root, path), default_buffer_prototype().buffer.from_bytes(data)))


def _delete_keys(root, paths):
    """Delete raw keys, concurrently (a handful of requests for thousands of keys)."""
    import asyncio  # lazy: asyncio (0.1 s), only beside zarr

    store, paths = root.store, [_key(root, p) for p in paths]

    async def go():
        for i in range(0, len(paths), 64):
            await asyncio.gather(*(store.delete(p) for p in paths[i:i + 64]))
    if paths:
        _sync(go())


def mark_dirty(root, scan_id):
    """Write the marker ``index/dirty/<scan_id>``: the index entry of the scan may be
    stale (called by every writer of this module before it changes the scan)."""
    if getattr(root.store, "read_only", False):
        return
    _set_bytes(root, f"{INDEX_DIRTY}/{check_scan_id(scan_id)}", b"1")


def dirty_scans(root):
    """Ids of the scans marked dirty (one listing)."""
    return set(_list_dir(root, INDEX_DIRTY))


def scan_entry(root, scan_id):
    """The index entry of one scan, read from its group (the truth), or None when the
    scan is not in the store: ``{"attrs": scan attrs (a failure without its
    traceback), "stages": {stage: {fingerprint, output_hash, seconds}}}`` with only
    the committed stages."""
    try:
        grp = root[f"scans/{check_scan_id(scan_id)}"]
        attrs = grp.attrs.asdict()
        stages = {}
        for name, g in grp.groups():
            a = g.attrs.asdict()
            if a.get("committed") is True:
                stages[name] = {k: a.get(k) for k in INDEX_STAGE_KEYS}
    except KeyError:
        return None
    if isinstance(attrs.get("failure"), dict):
        attrs["failure"] = {k: v for k, v in attrs["failure"].items() if k != "traceback"}
    return _jsonable({"attrs": attrs, "stages": stages})


def entry_digest(entry):
    """Content hash of an index entry without the scan file's cache entry (``file_cache``:
    a fact about the file that nothing shown or built from the scan depends on; a touched
    file changes it and nothing else): what a step that reads the index, the report,
    can compare instead of the entries themselves."""
    attrs = entry["attrs"]
    if "file_cache" in attrs:
        attrs = {k: v for k, v in attrs.items() if k != "file_cache"}
    return hash_bytes(canonical_json({"attrs": attrs, "stages": entry["stages"]}).encode())


class ScanIndex:
    """Every scan's attrs and committed stages' summary, in memory (see
    :func:`load_index`). ``entries``: scan_id -> entry (:func:`scan_entry`);
    ``generation``: how many times the blob was saved; ``refreshed``: the ids read
    back from their groups when it was loaded; ``covered``: the dirty markers the
    entries account for (deleted by :func:`save_index`); ``digests``: scan_id ->
    :func:`entry_digest` of its entry (saved with the blob, computed when missing)."""

    def __init__(self, entries, generation=0, refreshed=(), covered=(), rebuilt=False,
                 digests=None):
        self.entries, self.generation = dict(entries), generation
        self.refreshed, self.covered, self.rebuilt = set(refreshed), set(covered), rebuilt
        self.digests = {k: v for k, v in (digests or {}).items() if k in self.entries}

    def __contains__(self, scan_id):
        return scan_id in self.entries

    def __len__(self):
        return len(self.entries)

    def scan_ids(self):
        """Sorted ids of the scans in the store."""
        return sorted(self.entries)

    def attrs(self, scan_id):
        """The scan's attrs (source, failure without traceback, flags, quality, ...)."""
        e = self.entries.get(scan_id)
        return e["attrs"] if e else {}

    def stage(self, scan_id, stage):
        """``{fingerprint, output_hash, seconds}`` of a committed stage, else None."""
        e = self.entries.get(scan_id)
        return (e["stages"].get(stage) if e else None)

    def fingerprint(self, scan_id, stage):
        """Fingerprint of the committed (scan, stage) output, None unless committed."""
        s = self.stage(scan_id, stage)
        return s.get("fingerprint") if s else None

    def digest(self, scan_id):
        """:func:`entry_digest` of the scan's entry (None for a scan not in the index)."""
        d = self.digests.get(scan_id)
        if d is None and scan_id in self.entries:
            d = self.digests[scan_id] = entry_digest(self.entries[scan_id])
        return d

    def content_key(self, scan_ids=None):
        """One hash of the entries of ``scan_ids`` (default: every scan), file caches
        aside: equal keys, equal entries (a step reading only these entries has nothing
        to redo). Microseconds per scan: the entries' digests are kept."""
        ids = sorted(self.entries if scan_ids is None else scan_ids)
        return hash_bytes("\n".join(f"{s} {self.digest(s)}" for s in ids).encode())

    def refresh(self, root, scan_ids, threads=16):
        """Read ``scan_ids`` back from their groups (absent ones are dropped)."""
        ids = sorted(set(scan_ids))
        for sid, e in zip(ids, _map(lambda s: scan_entry(root, s), ids, threads)):
            self.digests.pop(sid, None)
            if e is None:
                self.entries.pop(sid, None)
            else:
                self.entries[sid] = e
        self.refreshed |= set(ids)
        return self


def _map(fn, items, threads):
    items = list(items)
    if threads > 1 and len(items) > 1:
        with ThreadPoolExecutor(min(threads, len(items))) as ex:
            return list(ex.map(fn, items))
    return [fn(x) for x in items]


def _read_blob(root):
    """(entries, generation, digests) of the saved index (digests None in a blob of
    format 1), or None (absent, torn, other format)."""
    try:
        data = _get_bytes(root, INDEX_BLOB)
        if data is None:
            return None
        doc = json.loads(gzip.decompress(data))
    except Exception:       # a torn write: the gzip CRC / length or the JSON breaks
        return None
    if not isinstance(doc, dict) or doc.get("format") not in (1, INDEX_FORMAT) or \
            not isinstance(doc.get("scans"), dict):
        return None
    digests = doc.get("digests") if doc.get("format") == INDEX_FORMAT else None
    return doc["scans"], int(doc.get("generation", 0)), \
        digests if isinstance(digests, dict) else None


def rebuild_index(root, threads=16):
    """The index read from every scan group (the truth): a :class:`ScanIndex`."""
    dirty = dirty_scans(root)
    return ScanIndex({}, covered=dirty, rebuilt=True).refresh(root, list_scans(root), threads)


def load_index(root, threads=16, save=None, present=None):
    """The store's :class:`ScanIndex`, up to date: the saved blob (1 request), the
    dirty markers (1 listing) and the scans (1 listing; ``present``: that listing,
    :func:`list_scans`, when the caller has it); the marked, new and vanished
    scans are read back from their groups; without a readable blob every scan is
    (:func:`rebuild_index`). ``save``: write the repaired index back when anything was
    read back or the blob is of format 1 (default: when the store is writable)."""
    dirty = dirty_scans(root)
    blob = _read_blob(root)
    present = set(list_scans(root) if present is None else present)
    if blob is None:
        index = ScanIndex({}, covered=dirty, rebuilt=True).refresh(root, present, threads)
    else:
        entries, gen, digests = blob
        index = ScanIndex(entries, gen, covered=dirty, digests=digests)
        gone = set(entries) - present
        for sid in gone:
            index.entries.pop(sid, None)
            index.digests.pop(sid, None)
        stale = (dirty & present) | (present - set(entries))
        index.refresh(root, stale, threads)
        if gone:
            index.refreshed |= gone
    if save is None:
        save = not getattr(root.store, "read_only", False)
    if save and (index.refreshed or index.covered or blob is None or blob[2] is None):
        save_index(root, index)
    return index


def save_index(root, index):
    """Write ``index`` as the store's blob (one object, whole), then delete the dirty
    markers it covers. Returns the new generation."""
    root.require_group("index").attrs.put({"format": INDEX_FORMAT, "blob": INDEX_BLOB})
    index.generation += 1
    doc = {"format": INDEX_FORMAT, "generation": index.generation, "n_scans": len(index),
           "scans": index.entries, "digests": {s: index.digest(s) for s in index.entries}}
    data = gzip.compress(json.dumps(doc, separators=(",", ":")).encode(), compresslevel=3)
    _set_bytes(root, INDEX_BLOB, data)
    _delete_keys(root, [f"{INDEX_DIRTY}/{s}" for s in sorted(index.covered)])
    index.covered = set()
    return index.generation


def update_index(root, index, exclude=(), threads=16):
    """Apply the dirty markers written since ``index`` was loaded (e.g. by a build's
    tasks) except those of ``exclude`` (scans still being written), then save."""
    dirty = dirty_scans(root) - set(exclude)
    if dirty or index.covered:
        index.refresh(root, dirty, threads)
        index.covered |= dirty
        save_index(root, index)
    return index
