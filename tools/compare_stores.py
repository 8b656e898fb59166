"""Bitwise comparison of two mfm stores (the check of a move that must change nothing).

    python tools/compare_stores.py A.zarr B.zarr

Walks both Zarr v3 stores with zarr alone (no mfm code, so the check does not
depend on the code being compared) and compares every array of every scan stage
and of the model byte for byte, plus each scan's status (failure reason, flags).
Prints one line per difference and a summary; exit status 0 when identical, 1 when
not, 2 when a store cannot be read.
"""
import hashlib
import sys

import numpy as np
import zarr


def _arrays(group, prefix=""):
    """{path: sha256 of dtype, shape and bytes} of every array under ``group``."""
    out = {}
    for name, item in sorted(group.members()):
        path = f"{prefix}{name}"
        if isinstance(item, zarr.Group):
            out.update(_arrays(item, path + "/"))
        else:
            a = np.ascontiguousarray(item[...])
            h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
            out[path] = h.hexdigest()
    return out


def _status(root):
    """{scan_id: (failure reason or None, sorted flag reasons)}."""
    out = {}
    if "scans" not in root:
        return out
    for sid, g in sorted(root["scans"].members()):
        a = dict(g.attrs)
        fail = (a.get("failure") or {}).get("reason")
        flags = sorted(str(f) for f in (a.get("flags") or []))
        out[sid] = (fail, flags)
    return out


def compare(a_url, b_url, echo=print):
    """Number of differences between the stores at ``a_url`` and ``b_url``."""
    a = zarr.open_group(a_url, mode="r")
    b = zarr.open_group(b_url, mode="r")
    ha, hb = _arrays(a), _arrays(b)
    diffs = 0
    for path in sorted(set(ha) | set(hb)):
        if path not in ha or path not in hb:
            echo(f"only in {'B' if path not in ha else 'A'}: {path}")
            diffs += 1
        elif ha[path] != hb[path]:
            echo(f"differs: {path}")
            diffs += 1
    sa, sb = _status(a), _status(b)
    for sid in sorted(set(sa) | set(sb)):
        if sa.get(sid) != sb.get(sid):
            echo(f"status differs: {sid}: A {sa.get(sid)} B {sb.get(sid)}")
            diffs += 1
    echo(f"{len(ha)} arrays in A, {len(hb)} in B, {len(sa)} scans; "
         f"{'identical' if diffs == 0 else f'{diffs} differences'}")
    return diffs


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    try:
        return 1 if compare(*argv) else 0
    except Exception as exc:     # unreadable store
        print(f"compare_stores: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
