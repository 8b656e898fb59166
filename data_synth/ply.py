"""Binary PLY output of synthetic scans (data_synth writes its own files).

The layout is the one ``mfm`` reads (``pipeline.io.read_mesh``, trimesh): binary
little-endian, float32 x y z, ``uchar``-counted int32 triangles, one optional
comment line. Deterministic: the same arrays give the same bytes, so a database
re-synthesised from the same seed hashes the same.
"""
import os

import numpy as np


def write_ply(path, vertices, faces, comment=None, colours=None):
    """Write a triangle mesh as binary little-endian PLY (atomic replace).

    Parameters
    ----------
    path : str or PathLike
    vertices : (n, 3) float
        Written as float32 (mm).
    faces : (m, 3) int
        Written as int32.
    comment : str, optional
        One header comment line.
    colours : (n, 3) uint8 or uint16, optional
        Per-vertex sRGB colour codes (``uchar`` or ``ushort`` red, green, blue).
    """
    v = np.ascontiguousarray(np.asarray(vertices), dtype="<f4")
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {v.shape}")
    f = np.asarray(faces).reshape(-1, 3).astype("<i4")
    head = ["ply", "format binary_little_endian 1.0"]
    if comment:
        head.append("comment " + comment.replace("\n", " "))
    head += [f"element vertex {len(v)}", "property float x", "property float y",
             "property float z"]
    vdata = v.tobytes()
    if colours is not None:
        c = np.asarray(colours)
        if c.shape != (len(v), 3) or c.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"colours must be (n, 3) uint8 or uint16, got {c.shape} {c.dtype}")
        t = "uchar" if c.dtype == np.uint8 else "ushort"
        head += [f"property {t} red", f"property {t} green", f"property {t} blue"]
        rec = np.empty(len(v), dtype=[("xyz", "<f4", 3), ("rgb", c.dtype.newbyteorder("<"), 3)])
        rec["xyz"], rec["rgb"] = v, c
        vdata = rec.tobytes()
    head += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    frec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", 3)])
    frec["n"] = 3
    frec["idx"] = f
    tmp = f"{os.fspath(path)}.tmp{os.getpid()}"
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        fh.write(vdata)
        fh.write(frec.tobytes())
    os.replace(tmp, path)
