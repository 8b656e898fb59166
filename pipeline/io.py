"""Mesh file I/O: read any scan format trimesh knows (PLY, OBJ, STL, OFF, GLB, ...),
write binary PLY. Reading checks what a stage cannot check for itself and raises
:class:`stages.errors.ScanError` with stage ``read`` and a specific reason: an
empty file, a PLY or binary STL shorter than its header announces (binary and
ASCII), binary garbage in a text format, an unparsable file, NaN/Inf
coordinates, face indices out of range. Every check is a bounded read of the
file: no input makes it hang."""
import os

import numpy as np

from stages.errors import ScanError

UNITS_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf")


def units_scale(units):
    """Factor that converts ``units`` to millimetres.

    ``units`` is ``mm``, ``cm`` or ``m``, or a positive number: millimetres per
    file unit (e.g. 50.0 for a scan whose unit is 5 cm)."""
    if isinstance(units, str):
        try:
            return UNITS_TO_MM[units]
        except KeyError:
            raise ValueError(f"unknown units {units!r} (use one of {', '.join(UNITS_TO_MM)} "
                             f"or a number of mm per unit)")
    if isinstance(units, bool) or not isinstance(units, (int, float, np.integer, np.floating)):
        raise ValueError(f"units must be mm, cm, m or a number of mm per unit, got {units!r}")
    if not (np.isfinite(units) and units > 0):
        raise ValueError(f"units as mm per unit must be finite and > 0, got {units!r}")
    return float(units)


def _fail(reason, message):
    return ScanError("read", reason, message)


TEXT_FORMATS = (".obj", ".off")


def read_mesh(path, units="mm"):
    """Read a mesh file and convert it to millimetres.

    Parameters
    ----------
    path : str or PathLike
        A mesh file; the format is taken from the suffix (PLY, OBJ, STL, OFF,
        GLB/glTF, or anything else trimesh reads).
    units : str or float
        Units of the file's coordinates: ``mm``, ``cm``, ``m``, or mm per unit.

    Returns
    -------
    vertices : (n, 3) float64
        In mm.
    faces : (m, 3) int64
        Triangles (polygons are triangulated); (0, 3) for a point cloud.

    Raises
    ------
    ScanError
        Stage ``read``: ``missing`` (no such file), ``empty`` (0 bytes),
        ``unreadable`` (cannot be parsed), ``truncated`` (the file ends before
        the data its header announces), ``nan`` (NaN/Inf coordinates),
        ``no_vertices``, ``bad_faces`` (face indices out of range).
    ValueError
        Unknown ``units``.
    """
    import trimesh  # lazy: ~5 s to import; catalog.py (every command) imports this module

    scale = units_scale(units)
    path = os.fspath(path)
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise _fail("missing", f"no such file: {path}")
    size = os.path.getsize(path)
    if size == 0:
        raise _fail("empty", f"empty file ({name}, 0 bytes)")
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".ply":
            vertices, faces = _read_ply(path)
        else:
            if ext in TEXT_FORMATS:
                _check_text(path)
            elif ext == ".stl":
                _check_stl(path, size)
            loaded = trimesh.load(path, process=False, force=None)
            if isinstance(loaded, trimesh.Scene):
                if not loaded.geometry:
                    raise _fail("no_vertices", f"{name} holds no geometry (no vertices read: "
                                f"not a {ext[1:].upper()} mesh?)")
                loaded = loaded.to_geometry()       # node transforms applied
            vertices = np.asarray(loaded.vertices, dtype=np.float64)
            faces = getattr(loaded, "faces", None)          # None for a PointCloud
            faces = np.asarray(np.zeros((0, 3)) if faces is None else faces, dtype=np.int64)
    except ScanError:
        raise
    except Exception as exc:  # trimesh raises many types for broken files
        text = str(exc).splitlines()[0] if str(exc) else ""
        if isinstance(exc, IndexError) and "out of bounds" in text:
            raise _fail("bad_faces", f"face indices of {name} out of range: {text}"[:300])
        raise _fail("unreadable", f"cannot parse {name}: {type(exc).__name__}: {text}"[:300])
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) == 0:
        raise _fail("no_vertices", f"{name} holds no vertices")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise _fail("nan", f"{bad} of {len(vertices)} vertices of {name} have NaN/Inf coordinates")
    faces = faces.reshape(-1, 3) if faces.size else np.zeros((0, 3), np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise _fail("bad_faces", f"face indices of {name} out of range [0, {len(vertices)}): "
                    f"min {int(faces.min())}, max {int(faces.max())}")
    return vertices * scale, faces


def _check_text(path):
    """A text format (OBJ, OFF) must start with text: NUL bytes or invalid UTF-8
    mean a binary or corrupt file, which trimesh would otherwise read as empty."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    try:
        if b"\0" in head:
            raise UnicodeDecodeError("utf-8", head, 0, 1, "NUL byte")
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.reason == "unexpected end of data" and exc.start > len(head) - 4:
            return                                 # a multi-byte character cut by the 64 KB read
        raise _fail("unreadable", f"cannot parse {os.path.basename(path)}: binary data in a "
                    f"text {os.path.splitext(path)[1][1:].upper()} file")


def _check_stl(path, size):
    """Binary STL: 80-byte header, uint32 triangle count, 50 bytes per triangle.
    A file that is not ASCII (``solid``...) must have exactly that size."""
    with open(path, "rb") as fh:
        head = fh.read(84)
    if head[:5].lower() == b"solid" and b"\0" not in head[:80]:
        return                                     # ASCII STL: trimesh parses it
    name = os.path.basename(path)
    if len(head) < 84:
        raise _fail("truncated", f"{name}: binary STL shorter than its 84-byte header")
    count = int(np.frombuffer(head[80:84], "<u4")[0])
    expect = 84 + 50 * count
    if size < expect and expect > 100 * size:
        raise _fail("unreadable", f"cannot parse {name}: not an STL file (binary header "
                    f"announces {count} triangles, the file has {size} bytes)")
    if size < expect:
        raise _fail("truncated", f"{name}: binary STL announces {count} triangles "
                    f"({expect} bytes), the file has {size} bytes: truncated file")
    if size > expect + 4096:
        raise _fail("unreadable", f"cannot parse {name}: neither ASCII STL nor binary STL "
                    f"({size} bytes, header announces {count} triangles)")


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
              "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
              "float": 4, "float32": 4, "double": 8, "float64": 8}


def _ply_header(path):
    """Parse a PLY header: (format, [(element, count, [property, ...])], body offset).

    A property is ``(name, type)`` or ``(name, ('list', count_type, item_type))``."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 20)
    if not head.startswith(b"ply"):
        raise _fail("unreadable", "not a PLY file (no 'ply' magic)")
    end = head.find(b"end_header")
    if end < 0:
        if len(head) < (1 << 20):
            raise _fail("truncated", "PLY header has no end_header: truncated file")
        raise _fail("unreadable", "PLY header longer than 1 MB")
    body = head.find(b"\n", end) + 1
    if body == 0:
        body = len(head)
    fmt, elements = "ascii", []
    for line in head[:end].decode("ascii", "replace").splitlines():
        p = line.split()
        if not p:
            continue
        try:
            if p[0] == "format":
                fmt = p[1]
            elif p[0] == "element":
                elements.append((p[1], int(p[2]), []))
            elif p[0] == "property" and elements:
                if p[1] == "list":
                    elements[-1][2].append((p[4], ("list", p[2], p[3])))
                else:
                    elements[-1][2].append((p[2], p[1]))
        except (IndexError, ValueError):
            raise _fail("unreadable", f"bad PLY header line: {line.strip()[:80]!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _fail("unreadable", f"unknown PLY format {fmt!r}")
    for name, count, _ in elements:
        if count < 0:
            raise _fail("unreadable", f"PLY element {name} has a negative count")
    return fmt, elements, body


def _read_ply(path):
    """Strict PLY reader (trimesh's) with a size check that catches truncation."""
    import trimesh  # lazy: ~5 s to import; catalog.py (every command) imports this module

    fmt, elements, offset = _ply_header(path)
    counts = {name: count for name, count, _ in elements}
    size = os.path.getsize(path)
    if fmt.startswith("binary"):
        # lower bound on the body: fixed-size properties, list counts, and at
        # least 3 items per face list (triangles)
        need = 0
        for name, count, props in elements:
            per = 0
            for _, t in props:
                if isinstance(t, tuple):
                    items = 3 if name == "face" else 0
                    per += _PLY_SIZES.get(t[1], 1) + items * _PLY_SIZES.get(t[2], 4)
                else:
                    per += _PLY_SIZES.get(t, 4)
            need += per * count
        if size - offset < need:
            raise _fail("truncated", f"PLY body has {size - offset} bytes, its header announces "
                        f"{counts.get('vertex', 0)} vertices and {counts.get('face', 0)} faces "
                        f"(at least {need} bytes): truncated file")
    else:
        with open(path, "rb") as fh:
            fh.seek(offset)
            lines = sum(1 for line in fh if line.strip())
        need = sum(count for _, count, _ in elements)
        if lines < need:
            raise _fail("truncated", f"ASCII PLY has {lines} data lines, its header announces "
                        f"{counts.get('vertex', 0)} vertices and {counts.get('face', 0)} faces: "
                        f"truncated file")
    m = trimesh.load(path, process=False, file_type="ply")
    vertices = np.asarray(m.vertices, dtype=np.float64)
    faces = getattr(m, "faces", None)
    faces = np.zeros((0, 3), np.int64) if faces is None else np.asarray(faces, dtype=np.int64)
    if len(vertices) != counts.get("vertex", len(vertices)):
        raise _fail("truncated", f"PLY announces {counts['vertex']} vertices, "
                    f"{len(vertices)} read: truncated file")
    if len(faces) < counts.get("face", 0):
        # polygons are triangulated (more triangles than faces); fewer is a loss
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
    vertices = np.asarray(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {vertices.shape}")
    v = np.ascontiguousarray(vertices, dtype="<f4")
    if faces is None or np.size(faces) == 0:
        f = np.zeros((0, 3), "<i4")
    else:
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
            raise ValueError(f"faces must be an (m, 3) integer array, got {faces.shape} {faces.dtype}")
        f = np.asarray(faces, "<i4")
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
