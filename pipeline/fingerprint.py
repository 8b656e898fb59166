"""Content hashes for resume. A (scan, stage) fingerprint hashes the stage name,
its version, its parameters and the *content* hashes of its inputs (the raw file's
bytes, or the ``output_hash`` recorded by the upstream stage when it wrote its
arrays), so a rerun skips exactly the work whose inputs, parameters and code are
unchanged, and an upstream stage that reruns but gives the same arrays does not
invalidate what follows it."""
import hashlib
import json
import os
import re
import time

import numpy as np

_DIGEST = 20  # bytes of blake2b: 160-bit hex fingerprints
#: strings JSON writes as they are (no escapes): hex hashes, scan ids, units; what lets
#: the fingerprints of planning and QC be formatted directly (the same canonical JSON)
PLAIN = re.compile(r"^[A-Za-z0-9._-]*$")


def _hasher():
    return hashlib.blake2b(digest_size=_DIGEST)


def hash_bytes(data):
    """Hex content hash of ``data`` (bytes)."""
    h = _hasher()
    h.update(data)
    return h.hexdigest()


def _is_url(path):
    return "://" in str(path) and not str(path).startswith("file://")


def hash_file(path, block=1 << 20, storage_options=None):
    """Hex content hash of a file's bytes (streamed); ``path`` may be an fsspec URL."""
    h = _hasher()
    if _is_url(path):
        import fsspec  # lazy: fsspec (0.2 s), only for remote URLs
        opener = fsspec.open(path, "rb", **(storage_options or {}))
    else:
        opener = open(str(path).removeprefix("file://"), "rb")
    with opener as fh:
        for chunk in iter(lambda: fh.read(block), b""):
            h.update(chunk)
    return h.hexdigest()


# keys of fsspec ``info()`` that name one version of an object, best first
_VERSION_KEYS = ("VersionId", "version_id", "generation", "ETag", "etag", "md5Hash", "md5")
_MTIME_KEYS = ("LastModified", "last_modified", "mtime", "updated", "created")
RACY_SECONDS = 2.0   # a file modified this recently is hashed but its hash not cached


def file_stat_key(path, storage_options=None):
    """What identifies the current version of a file without reading it, or None.

    A local file: ``local:<size>:<mtime_ns>:<inode>:<device>`` (as DVC and
    Snakemake: any write changes the mtime, a replaced file its inode). An fsspec
    URL: its ``info()`` version id / ETag (else size and modification time);
    None when the store gives neither (the file is then always hashed)."""
    if not _is_url(path):
        s = os.stat(str(path).removeprefix("file://"))
        return f"local:{s.st_size}:{s.st_mtime_ns}:{s.st_ino}:{s.st_dev}"
    import fsspec  # lazy: fsspec (0.2 s), only for remote URLs
    fs, p = fsspec.core.url_to_fs(path, **(storage_options or {}))
    info = fs.info(p)
    size = info.get("size")
    for k in _VERSION_KEYS:
        if info.get(k):
            return f"object:{size}:{k}={str(info[k]).strip(chr(34))}"
    for k in _MTIME_KEYS:
        if info.get(k):
            return f"object:{size}:{k}={info[k]}"
    return None


def cached_file_hash(path, entry=None, storage_options=None):
    """Content hash of a file, reusing ``entry`` when the file is unchanged.

    ``entry`` is a previous return's cache entry (``{"stat": key, "hash": hex}``,
    e.g. kept in the store) or None. The file is read and hashed only when its
    :func:`file_stat_key` differs from the entry's; a file whose key changes
    while it is read, or whose mtime is less than ``RACY_SECONDS`` old (a write
    in the same mtime tick could go unseen, git's "racy clean" case), is hashed
    but not cached.

    Returns
    -------
    (hash, new_entry)
        ``new_entry`` is the entry to store, or None when ``entry`` is still
        right or the hash must not be cached.
    """
    key = file_stat_key(path, storage_options)
    if key is not None and isinstance(entry, dict) and entry.get("stat") == key \
            and isinstance(entry.get("hash"), str):
        return entry["hash"], None
    start = time.time_ns()
    digest = hash_file(path, storage_options=storage_options)
    if key is None or file_stat_key(path, storage_options) != key:
        return digest, None
    if key.startswith("local:") and int(key.split(":")[2]) > start - RACY_SECONDS * 1e9:
        return digest, None
    return digest, {"stat": key, "hash": digest}


def hash_arrays(arrays):
    """Hex content hash of a dict of arrays: names, dtypes, shapes and bytes."""
    h = _hasher()
    for name in sorted(arrays):
        a = np.ascontiguousarray(np.asarray(arrays[name]))
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def canonical_json(obj):
    """Deterministic JSON text of ``obj`` (sorted keys, numpy converted)."""
    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        if hasattr(o, "to_dict"):
            return o.to_dict()
        raise TypeError(f"cannot fingerprint {type(o).__name__}")
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=default)


def hash_params(params):
    """Hex hash of a JSON-able parameter structure (dataclasses with ``to_dict`` too)."""
    return hash_bytes(canonical_json(params).encode())


def stage_fingerprint(stage, version, params, inputs):
    """Fingerprint of one (scan, stage): ``inputs`` maps input name -> content hash."""
    if not isinstance(inputs, dict) or not all(isinstance(v, str) for v in inputs.values()):
        raise TypeError("inputs must map names to content-hash strings")
    return hash_params({"stage": stage, "version": str(version), "params": params,
                        "inputs": inputs})
