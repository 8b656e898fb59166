"""Content hashes for resume. A (scan, stage) fingerprint hashes the stage name,
its version, its parameters and the *content* hashes of its inputs (the raw file's
bytes, or the ``output_hash`` recorded by the upstream stage when it wrote its
arrays), so a rerun skips exactly the work whose inputs, parameters and code are
unchanged, and an upstream stage that reruns but gives the same arrays does not
invalidate what follows it."""
import hashlib
import json

import numpy as np

_DIGEST = 20  # bytes of blake2b: 160-bit hex fingerprints


def _hasher():
    return hashlib.blake2b(digest_size=_DIGEST)


def hash_bytes(data):
    """Hex content hash of ``data`` (bytes)."""
    h = _hasher()
    h.update(data)
    return h.hexdigest()


def hash_file(path, block=1 << 20):
    """Hex content hash of a file's bytes (streamed)."""
    h = _hasher()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(block), b""):
            h.update(chunk)
    return h.hexdigest()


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
