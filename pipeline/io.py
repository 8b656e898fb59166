"""Mesh file I/O: read any scan format trimesh knows (PLY, OBJ, STL, OFF, GLB, ...),
write binary PLY. Reading checks what a stage cannot check for itself (empty or
truncated file, non-finite coordinates) and raises :class:`stages.errors.ScanError`
with stage ``read``."""
import os

import numpy as np

from stages.errors import ScanError

UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")


def units_scale(units):
    """Factor that converts ``units`` (mm, cm, m) to millimetres."""
    try:
        return UNITS_TO_MM[units]
    except KeyError:
        raise ValueError(f"unknown units {units!r} (use one of {', '.join(UNITS_TO_MM)})")


def _fail(reason, message):
    return ScanError("read", reason, message)


def read_mesh(path, units="mm"):
    """Read a mesh file and convert it to millimetres.

    Parameters
    ----------
    path : str or PathLike
        A mesh file; the format is taken from the suffix.
    units : str
        Units of the file's coordinates: ``mm``, ``cm`` or ``m``.

    Returns
    -------
    vertices : (n, 3) float64
        In mm.
    faces : (m, 3) int64
        Triangles; (0, 3) for a point cloud.

    Raises
    ------
    ScanError
        Stage ``read``: ``missing``, ``empty``, ``unreadable``, ``truncated``,
        ``nan``, ``no_vertices``, ``bad_faces``.
    """
    import trimesh

    scale = units_scale(units)
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise _fail("missing", f"no such file: {path}")
    size = os.path.getsize(path)
    if size == 0:
        raise _fail("empty", f"empty file ({os.path.basename(path)}, 0 bytes)")
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".ply":
            vertices, faces = _read_ply(path)
        else:
            loaded = trimesh.load(path, process=False, force=None)
            if isinstance(loaded, trimesh.Scene):
                if not loaded.geometry:
                    raise _fail("no_vertices", "file holds no geometry")
                loaded = loaded.to_geometry()
            vertices = np.asarray(loaded.vertices, dtype=np.float64)
            faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    except ScanError:
        raise
    except Exception as exc:  # trimesh raises many types for broken files
        raise _fail("unreadable", f"cannot parse {os.path.basename(path)}: "
                    f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise _fail("no_vertices", "file holds no vertices")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise _fail("nan", f"{bad} of {len(vertices)} vertices have NaN/Inf coordinates")
    faces = faces.reshape(-1, 3) if faces.size else np.zeros((0, 3), np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise _fail("bad_faces", "face indices out of range")
    return vertices * scale, faces


def _read_ply(path):
    """Strict PLY reader (trimesh's) with a size check that catches truncation."""
    import trimesh

    with open(path, "rb") as fh:
        head = fh.read(4096 * 4)
    if not head.startswith(b"ply"):
        raise _fail("unreadable", "not a PLY file (no 'ply' magic)")
    end = head.find(b"end_header")
    if end < 0:
        raise _fail("truncated", "PLY header has no end_header")
    header = head[:end].decode("ascii", "replace").splitlines()
    fmt = next((l.split()[1] for l in header if l.startswith("format")), "ascii")
    counts = {}
    for l in header:
        p = l.split()
        if p and p[0] == "element":
            counts[p[1]] = int(p[2])
    if fmt.startswith("binary"):
        # the body must at least hold 12 bytes per vertex (x, y, z float32)
        body = os.path.getsize(path) - (end + len(b"end_header\n"))
        need = 12 * counts.get("vertex", 0) + 13 * counts.get("face", 0)
        if body < need:
            raise _fail("truncated", f"PLY body has {body} bytes, its header announces "
                        f"{counts.get('vertex', 0)} vertices and {counts.get('face', 0)} "
                        f"faces (at least {need} bytes): truncated file")
    m = trimesh.load(path, process=False, file_type="ply")
    vertices = np.asarray(m.vertices, dtype=np.float64)
    faces = np.asarray(getattr(m, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(vertices) != counts.get("vertex", len(vertices)):
        raise _fail("truncated", f"PLY announces {counts['vertex']} vertices, "
                    f"{len(vertices)} read: truncated file")
    if len(faces) != counts.get("face", len(faces)):
        raise _fail("truncated", f"PLY announces {counts['face']} faces, "
                    f"{len(faces)} read: truncated file")
    return vertices, faces


def write_ply(path, vertices, faces=None, *, vertex_colors=None, comment=None):
    """Write a binary little-endian PLY (float32 vertices, int32 triangles).

    Deterministic: the same arrays give the same bytes.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int, optional
    vertex_colors : (n, 3) uint8, optional
    comment : str, optional
        One header comment line.
    """
    v = np.ascontiguousarray(vertices, dtype="<f4").reshape(-1, 3)
    f = np.zeros((0, 3), "<i4") if faces is None else np.asarray(faces, "<i4").reshape(-1, 3)
    head = ["ply", "format binary_little_endian 1.0"]
    if comment:
        head.append("comment " + comment.replace("\n", " "))
    head += [f"element vertex {len(v)}", "property float x", "property float y",
             "property float z"]
    vdt = [("xyz", "<f4", 3)]
    if vertex_colors is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
        vdt.append(("rgb", "u1", 3))
    head += [f"element face {len(f)}", "property list uchar int vertex_indices",
             "end_header"]
    vrec = np.empty(len(v), dtype=vdt)
    vrec["xyz"] = v
    if vertex_colors is not None:
        vrec["rgb"] = np.asarray(vertex_colors, np.uint8).reshape(-1, 3)
    frec = np.empty(len(f), dtype=[("n", "u1"), ("idx", "<i4", 3)])
    frec["n"] = 3
    frec["idx"] = f
    tmp = f"{os.fspath(path)}.tmp{os.getpid()}"
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        fh.write(vrec.tobytes())
        fh.write(frec.tobytes())
    os.replace(tmp, path)
