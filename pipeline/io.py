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
            _remember(path, loaded)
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


_LOADED = {}          # path -> (stat key, trimesh object): the last few OBJ/GLB/OFF reads
_LOADED_KEEP = 4
_LOADED_MAX_VERTICES = 200_000


def _stat_key(path):
    """(size, mtime, inode) of ``path`` and of the texture files it names (texture_files):
    a cached parse is stale when the mesh or its texture changed."""
    st = os.stat(path)
    key = [(st.st_size, st.st_mtime_ns, st.st_ino)]
    for name, f in sorted(texture_files(path).items()):
        t = os.stat(f)
        key.append((name, f, t.st_size, t.st_mtime_ns, t.st_ino))
    return tuple(key)


def _remember(path, loaded):
    """Keep the trimesh object of a text/scene-format read (its UVs and colours) for
    :func:`read_colour` of the same unchanged file in this process: an OBJ costs ~0.4 s
    to parse, several times the colour stage. Not for meshes above
    :data:`_LOADED_MAX_VERTICES`."""
    try:
        if len(loaded.vertices) > _LOADED_MAX_VERTICES:
            return
        key = _stat_key(path)
    except (OSError, AttributeError):
        return
    _LOADED.pop(path, None)
    while len(_LOADED) >= _LOADED_KEEP:
        _LOADED.pop(next(iter(_LOADED)))
    _LOADED[path] = (key, loaded)


def _recall(path):
    hit = _LOADED.get(path)
    try:
        if hit is not None and hit[0] == _stat_key(path):
            return hit[1]
    except OSError:
        pass
    return None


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


# ----------------------------------------------------------------------------- colour

COLOUR_REASONS = ("no_colour", "texture_missing", "texture_unreadable", "bad_uv", "bad_colours",
                  "unreadable")


def _cfail(reason, message):
    return ScanError("colour", reason, message)


class ColourSource:
    """The colour a scan file carries, in :func:`read_mesh`'s vertex order.

    Attributes
    ----------
    kind : str
        ``vertex`` (per-vertex colours) or ``texture`` (per-vertex UVs + an image).
    colours : (n, 3) float32 or None
        Per-vertex sRGB in [0, 1] (``vertex``); grey replicated, alpha dropped.
    uv : (n, 2) float64 or None
        Per-vertex texture coordinates (``texture``; u right, v up; where a file has
        per-corner UVs, ``read_mesh`` already split the seam vertices, as trimesh
        does, so one UV per vertex suffices).
    image : (H, W, 3) float32 or None
        The texture, sRGB in [0, 1], row 0 at the top (v = 1).
    files : dict
        Extra input files: ``{"texture": path}`` (for the fingerprint).
    bits : int
        Bits per channel of the source (8 or 16; 32 for float colours).
    channels : int
        1 grey, 2 grey + alpha, 3 RGB, 4 RGBA.
    vertices, faces : (n, 3) float64, (m, 3) int64
        The mesh as read for the colour (file units; ``read_mesh``'s vertices before
        its unit scaling, the same faces): the colour stage's map-back needs the
        file's own triangles and positions, without a second read.
    """

    def __init__(self, kind, colours=None, uv=None, image=None, files=None, bits=8, channels=3,
                 vertices=None, faces=None):
        self.kind, self.colours, self.uv, self.image = kind, colours, uv, image
        self.files, self.bits, self.channels = dict(files or {}), int(bits), int(channels)
        self.vertices, self.faces = vertices, faces

    def __repr__(self):
        what = (f"{len(self.colours)} vertex colours" if self.kind == "vertex" else
                f"{len(self.uv)} UVs, texture {self.image.shape[1]}x{self.image.shape[0]}")
        return f"ColourSource({self.kind}: {what}, {self.bits}-bit, {self.channels} channels)"


def _to_rgb(a, top, name):
    """(n, c) colour codes (c = 1..4) -> (n, 3) float32 sRGB in [0, 1]."""
    a = np.asarray(a)
    if a.ndim == 1:
        a = a[:, None]
    c = a.shape[1]
    if c not in (1, 2, 3, 4):
        raise _cfail("bad_colours", f"{name}: {c} colour channels (1-4 expected)")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise _cfail("bad_colours", f"{name}: NaN/Inf colours")
    if top is None:                                    # floats: [0, 1], or [0, 255] if above 1
        top = 255.0 if a.max(initial=0) > 1.0 + 1e-6 else 1.0
    rgb = a[:, :1].repeat(3, 1) if c <= 2 else a[:, :3]
    rgb = rgb / top
    if rgb.min(initial=0) < -1e-6 or rgb.max(initial=0) > 1 + 1e-6:
        raise _cfail("bad_colours", f"{name}: colours outside [0, {top:g}]")
    return np.clip(rgb, 0, 1).astype(np.float32), c


_PLY_COLOUR_NAMES = (("red", "green", "blue", "alpha"), ("r", "g", "b", "a"),
                     ("diffuse_red", "diffuse_green", "diffuse_blue", "diffuse_alpha"))
_PLY_GREY_NAMES = ("gray", "grey", "intensity", "luminance")


def _ply_vertex_colours(data, name):
    """(colours (n, 3) float32, bits, channels) from a PLY vertex record, or None."""
    fields = data.dtype.names or ()
    cols = None
    for names in _PLY_COLOUR_NAMES:
        if all(n in fields for n in names[:3]):
            cols = [n for n in names if n in fields]
            break
    if cols is None:
        grey = [n for n in _PLY_GREY_NAMES if n in fields]
        if not grey:
            return None
        cols = grey[:1]
    dt = data.dtype[cols[0]]
    if dt.kind == "u" or dt.kind == "i":
        bits = 8 * dt.itemsize
        top = float(2 ** bits - 1) if dt.kind == "u" else float(2 ** (bits - 1) - 1)
    else:
        bits, top = 32, None
    arr = np.stack([np.asarray(data[n]) for n in cols], 1)
    rgb, c = _to_rgb(arr, top, name)
    return rgb, bits, c


def _pil_rgb(im, name):
    """A Pillow image -> ((H, W, 3) float32 sRGB in [0, 1], bits, channels)."""
    try:
        im.load()
        mode = im.mode
        if mode in ("I;16", "I;16B", "I;16L", "I"):
            a = np.asarray(im, dtype=np.float64)
            bits = 16 if a.max(initial=0) > 255 or mode.startswith("I;16") else 8
            rgb = np.repeat((a / (65535.0 if bits == 16 else 255.0))[..., None], 3, 2)
            channels = 1
        elif mode == "F":
            a = np.asarray(im, dtype=np.float64)
            rgb, bits, channels = np.repeat(a[..., None], 3, 2), 32, 1
        else:
            channels = {"L": 1, "LA": 2, "RGB": 3, "RGBA": 4}.get(mode, 3)
            rgb = np.asarray(im if mode == "RGB" else im.convert("RGB"), dtype=np.float32) / 255.0
            bits = 8
    except Exception as exc:
        text = str(exc).splitlines()[0] if str(exc) else ""
        raise _cfail("texture_unreadable", f"texture {name!r} unreadable: "
                     f"{type(exc).__name__}: {text}"[:300])
    if rgb.ndim != 3 or rgb.shape[0] < 1 or rgb.shape[1] < 1 or not np.isfinite(rgb).all():
        raise _cfail("texture_unreadable", f"texture {name!r} unreadable: no finite pixels")
    return np.clip(rgb, 0, 1).astype(np.float32), bits, channels


_PLY_NP = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2",
           "ushort": "u2", "int16": "i2", "uint16": "u2", "int": "i4", "uint": "u4",
           "int32": "i4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
           "float64": "f8"}


def _ply_vertex_colours_fast(path, head):
    """Per-vertex colours of a binary PLY whose first element is ``vertex`` with scalar
    properties only and no texture, read straight from the file (numpy; no mesh parse):
    a ColourSource without ``vertices``/``faces``, or None for any other layout."""
    try:
        fmt, elements, offset = _ply_header(path)
    except ScanError:
        return None
    if not fmt.startswith("binary") or not elements or elements[0][0] != "vertex" or \
            b"texturefile" in head[:head.find(b"end_header")].lower():
        return None
    _, n, props = elements[0]
    if any(isinstance(t, tuple) or t not in _PLY_NP for _, t in props):
        return None
    end = "<" if fmt == "binary_little_endian" else ">"
    dt = np.dtype([(nm, end + _PLY_NP[t]) for nm, t in props])
    if os.path.getsize(path) < offset + n * dt.itemsize:
        return None                                   # truncated: the full reader says so
    data = np.fromfile(path, dtype=dt, count=n, offset=offset)
    got = _ply_vertex_colours(data, os.path.basename(path))
    if got is None:
        return None
    return ColourSource("vertex", colours=got[0], bits=got[1], channels=got[2])


def read_image(path, name=None):
    """A texture image: (H, W, 3) float32 sRGB in [0, 1], bits, channels.

    8/16-bit, grey/RGB(A)/palette (Pillow). Raises ScanError stage ``colour``:
    ``texture_missing`` or ``texture_unreadable``."""
    from PIL import Image  # lazy: PIL, only texture images

    name = name or os.path.basename(path)
    if not os.path.isfile(path):
        raise _cfail("texture_missing", f"texture {name!r} not found")
    try:
        im = Image.open(path)
    except Exception as exc:
        text = str(exc).splitlines()[0] if str(exc) else ""
        raise _cfail("texture_unreadable", f"texture {name!r} unreadable: "
                     f"{type(exc).__name__}: {text}"[:300])
    with im:
        return _pil_rgb(im, name)


def _obj_material_lines(obj_path, head_only=False):
    """(mtllib names, usemtl names) of an OBJ file (``head_only``: its first 64 KB,
    where exporters put ``mtllib``)."""
    with open(obj_path, "rb") as fh:
        data = fh.read(65536) if head_only else fh.read()
    out = {b"mtllib": [], b"usemtl": []}
    for key in out:                          # bytes.find: ~100x a multi-line regex
        at = data.find(key)
        while at >= 0:
            if at == 0 or data[at - 1:at] in (b"\n", b"\r", b" ", b"\t"):
                end = data.find(b"\n", at)
                val = data[at + 6:end if end >= 0 else len(data)].strip()
                if val and data[at + 6:at + 7] in (b" ", b"\t"):
                    out[key].append(val.decode("utf-8", "replace"))
            at = data.find(key, at + 6)
    return out[b"mtllib"], out[b"usemtl"]


def _mtl_maps(folder, libs, missing_ok=False):
    """material name -> (map_Kd file name, library) of the MTL libraries ``libs``."""
    maps = {}
    for lib in libs:
        p = os.path.join(folder, lib)
        if not os.path.isfile(p):
            if missing_ok:
                continue
            raise _cfail("texture_missing", f"material library {lib!r} not found")
        current = None
        with open(p, "r", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                s = line.strip().split(None, 1)
                if not s:
                    continue
                if s[0] == "newmtl" and len(s) > 1:
                    current = s[1].strip()
                elif s[0] == "map_Kd" and len(s) > 1 and current is not None:
                    # the file name is the last token (options like -s/-o come first)
                    maps[current] = (s[1].split()[-1], lib)
    return maps


def _mtl_textures(obj_path):
    """The diffuse texture named by an OBJ's material library: (texture path, mtl name) or
    (None, reason text). Reads the ``mtllib``/``usemtl`` lines and the MTL's ``map_Kd``."""
    folder = os.path.dirname(os.path.abspath(obj_path))
    libs, used = _obj_material_lines(obj_path)
    if not libs:
        return None, "no mtllib"
    maps = _mtl_maps(folder, libs)
    names = [maps[u] for u in dict.fromkeys(used) if u in maps] or list(maps.values())
    if not names:
        return None, f"no map_Kd in {', '.join(libs)}"
    files = {os.path.join(folder, n) for n, _ in names}
    if len(files) > 1:
        raise _cfail("texture_unreadable", f"{len(files)} texture images "
                     f"({', '.join(sorted(n for n, _ in names))}): one texture per scan is read")
    return os.path.join(folder, names[0][0]), names[0][1]


def texture_files(path):
    """The existing files besides ``path`` that its colour is read from, cheaply (for
    fingerprints): ``{"texture": image path}`` (OBJ: the MTL named in the first 64 KB
    and its ``map_Kd``, plus ``{"mtl": path}``; PLY: the ``TextureFile`` comment), else
    ``{}``. Never raises: a missing texture is :func:`read_colour`'s to report."""
    out = {}
    try:
        path = os.fspath(path)
        folder = os.path.dirname(os.path.abspath(path))
        ext = os.path.splitext(path)[1].lower()
        tex = None
        if ext == ".obj":
            libs, used = _obj_material_lines(path, head_only=True)
            if libs and os.path.isfile(os.path.join(folder, libs[0])):
                out["mtl"] = os.path.join(folder, libs[0])
            maps = _mtl_maps(folder, libs, missing_ok=True)
            names = [maps[u] for u in dict.fromkeys(used) if u in maps] or list(maps.values())
            tex = os.path.join(folder, names[0][0]) if names else None
        elif ext == ".ply":
            with open(path, "rb") as fh:
                head = fh.read(65536)
            head = head[:head.find(b"end_header")].decode("utf-8", "replace")
            for line in head.splitlines():
                low = line.lower()
                if low.startswith("comment") and "texturefile" in low:
                    tex = os.path.join(folder, line[low.index("texturefile") + 11:].strip())
        if tex is not None and os.path.isfile(tex):
            out["texture"] = tex
    except (OSError, ValueError, ScanError):
        pass
    return out


def _off_colours(path, n):
    """Per-vertex colours of an OFF/COFF file (columns after x y z), or None."""
    with open(path, "r", encoding="utf-8", errors="replace") as fh:
        lines = (l.split("#", 1)[0].strip() for l in fh)
        lines = (l for l in lines if l)
        head = next(lines, "").split()
        if not head or not head[0].upper().endswith("OFF"):
            return None
        rest = head[1:]
        counts = rest if rest else next(lines, "").split()
        nv = int(counts[0])
        rows = [next(lines).split() for _ in range(nv)]
    if nv != n:
        raise _cfail("bad_colours", f"OFF colours: {nv} vertex lines for {n} vertices")
    widths = {len(r) for r in rows}
    if widths == {3}:
        return None
    if len(widths) != 1 or min(widths) < 4:
        raise _cfail("bad_colours", "OFF colours: vertex lines of different lengths")
    a = np.asarray(rows, dtype=np.float64)[:, 3:]
    top = 255.0 if (np.abs(a - np.round(a)).max() == 0 and a.max() > 1) else 1.0
    return _to_rgb(a, top, os.path.basename(path)) + (8 if top == 255 else 32,)


def _attach(loaded, src):
    src.vertices = np.asarray(loaded.vertices, np.float64)
    f = getattr(loaded, "faces", None)
    src.faces = np.zeros((0, 3), np.int64) if f is None else np.asarray(f, np.int64).reshape(-1, 3)
    return src


def read_colour(path, n_vertices=None):
    """Read the colour a scan file carries (beside :func:`read_mesh`, same vertex order).

    Formats: PLY (vertex ``red green blue [alpha]`` uchar/ushort/float, grey
    ``intensity``; a texture by a ``comment TextureFile x.png`` line with per-vertex
    ``s t``/``u v`` or per-face ``texcoord``), OBJ (``v x y z r g b``; ``vt`` + MTL
    ``map_Kd``), OFF/COFF (colours after x y z), GLB/glTF (``COLOR_0`` or the base
    colour texture, times the base colour factor). Images by Pillow: 8/16-bit,
    grey/RGB(A)/palette.

    Parameters
    ----------
    path : str or PathLike
    n_vertices : int, optional
        The vertex count ``read_mesh`` gave; colours of another length are refused.

    Returns
    -------
    ColourSource

    Raises
    ------
    ScanError
        Stage ``colour``: ``no_colour`` (the file carries none), ``texture_missing``
        (``texture 'x.jpg' not found``), ``texture_unreadable``, ``bad_uv`` (NaN or
        outside [0, 1]), ``bad_colours`` (wrong length, NaN, out of range),
        ``unreadable`` (the mesh itself cannot be read).
    """
    import trimesh  # lazy: ~5 s to import, only reading mesh files

    path = os.fspath(path)
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise _cfail("unreadable", f"no such file: {path}")
    ext = os.path.splitext(path)[1].lower()
    folder = os.path.dirname(os.path.abspath(path))
    if ext == ".ply":                # no colour property, no texture: say so before parsing
        try:
            _, elements, _ = _ply_header(path)
        except ScanError as exc:
            raise _cfail("unreadable", exc.message)
        with open(path, "rb") as fh:
            head = fh.read(1 << 20)
        props = {n for name, _, ps in elements if name in ("vertex", "face") for n, _ in ps}
        known = {n for names in _PLY_COLOUR_NAMES for n in names} | set(_PLY_GREY_NAMES)
        if not (props & known) and b"texturefile" not in head[:head.find(b"end_header")].lower():
            raise _cfail("no_colour", f"{name} carries no colour (no vertex colours, no texture)")
        fast = _ply_vertex_colours_fast(path, head)
        if fast is not None:
            return fast
    try:
        if ext == ".ply":
            loaded = trimesh.load(path, process=False, file_type="ply")
        else:
            loaded = _recall(path)               # read_mesh's parse of the same file
            if loaded is None:
                loaded = trimesh.load(path, process=False, force=None)
                if isinstance(loaded, trimesh.Scene):
                    if not loaded.geometry:
                        raise _cfail("unreadable", f"{name} holds no geometry")
                    loaded = loaded.to_geometry()
    except ScanError:
        raise
    except Exception as exc:
        text = str(exc).splitlines()[0] if str(exc) else ""
        raise _cfail("unreadable", f"cannot parse {name}: {type(exc).__name__}: {text}"[:300])
    n = len(loaded.vertices)
    if n_vertices is not None and n != n_vertices:
        raise _cfail("bad_colours", f"{name}: {n} vertices read for colour, {n_vertices} for shape")
    visual = getattr(loaded, "visual", None)
    uv = getattr(visual, "uv", None) if visual is not None and visual.kind == "texture" else None
    texture = image_pil = None
    factor = None
    if ext == ".ply":
        fmt, elements, _ = _ply_header(path)
        with open(path, "rb") as fh:
            head = fh.read(1 << 20)
        head = head[:head.find(b"end_header")].decode("utf-8", "replace")
        for line in head.splitlines():
            low = line.lower()
            if low.startswith("comment") and "texturefile" in low:
                texture = os.path.join(folder, line[low.index("texturefile") + 11:].strip())
        raw = (getattr(loaded, "metadata", {}) or {}).get("_ply_raw") or {}
        vdata = (raw.get("vertex") or {}).get("data")
        if texture is None or uv is None:
            if isinstance(vdata, np.ndarray) and vdata.dtype.names:
                got = _ply_vertex_colours(vdata, name)
                if got is not None:
                    if len(got[0]) != n:
                        raise _cfail("bad_colours", f"{name}: {len(got[0])} vertex colours for "
                                     f"{n} vertices")
                    return _attach(loaded, ColourSource("vertex", colours=got[0], bits=got[1], channels=got[2]))
            if texture is not None:
                raise _cfail("bad_uv", f"{name} names texture {os.path.basename(texture)!r} "
                             f"but has no texture coordinates")
            raise _cfail("no_colour", f"{name} carries no colour (no vertex colours, no texture)")
    elif ext == ".obj":
        if uv is not None:
            # the image trimesh read through the MTL (fast: no second pass over the OBJ);
            # without it, the MTL says why (missing texture, no map_Kd, ...)
            image_pil = getattr(getattr(visual, "material", None), "image", None)
            if image_pil is None:
                texture, why = _mtl_textures(path)
                if texture is None:
                    raise _cfail("no_colour", f"{name} has texture coordinates but {why}")
        elif visual is not None and visual.kind == "vertex":
            vc = np.asarray(visual.vertex_colors)
            if len(vc) != n:
                raise _cfail("bad_colours", f"{name}: {len(vc)} vertex colours for {n} vertices")
            rgb, c = _to_rgb(vc[:, :3], 255.0, name)
            return _attach(loaded, ColourSource("vertex", colours=rgb, bits=8, channels=3))
        else:
            raise _cfail("no_colour", f"{name} carries no colour (no v r g b, no vt + map_Kd)")
    elif ext == ".off":
        got = _off_colours(path, n)
        if got is None:
            raise _cfail("no_colour", f"{name} carries no colour (plain OFF)")
        return _attach(loaded, ColourSource("vertex", colours=got[0], bits=got[2], channels=got[1]))
    else:                                                  # GLB / glTF and others
        mat = getattr(visual, "material", None)
        if uv is not None and mat is not None:
            image_pil = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
            f = getattr(mat, "baseColorFactor", None)
            factor = None if f is None else np.asarray(f, np.float64).ravel()[:3] / (
                255.0 if np.asarray(f).dtype == np.uint8 else 1.0)
        if image_pil is None:
            if visual is not None and visual.kind == "vertex":
                vc = np.asarray(visual.vertex_colors)
                rgb, c = _to_rgb(vc[:, :3], 255.0, name)
                return _attach(loaded, ColourSource("vertex", colours=rgb, bits=8, channels=3))
            raise _cfail("no_colour", f"{name} carries no colour (no COLOR_0, no base colour "
                         f"texture)")
    uv = np.asarray(uv, np.float64)
    if uv.shape != (n, 2):
        raise _cfail("bad_uv", f"{name}: {uv.shape[0]} texture coordinates for {n} vertices")
    used = np.ones(n, bool)
    if len(loaded.faces):
        used[:] = False
        used[np.asarray(loaded.faces).ravel()] = True
    u = uv[used]
    if not np.isfinite(u).all():
        raise _cfail("bad_uv", f"{name}: NaN/Inf texture coordinates")
    lo, hi = u.min(), u.max()
    if lo < -1e-3 or hi > 1 + 1e-3:
        raise _cfail("bad_uv", f"{name}: texture coordinates outside [0, 1] "
                     f"(min {lo:.3g}, max {hi:.3g})")
    if image_pil is not None:                 # read with the mesh (OBJ's MTL, GLB embedded)
        tname = os.path.basename(getattr(image_pil, "filename", "") or "") or f"{name} texture"
        img, bits, channels = _pil_rgb(image_pil, tname)
        if factor is not None:
            img = np.clip(img * factor.astype(np.float32), 0, 1)
        files = ({k: f for k, f in texture_files(path).items() if k == "texture"}
                 if ext == ".obj" else {})
        return _attach(loaded, ColourSource("texture", uv=uv, image=img, files=files, bits=bits,
                                            channels=channels))
    img, bits, channels = read_image(texture, os.path.basename(texture))
    return _attach(loaded, ColourSource("texture", uv=uv, image=img, files={"texture": texture},
                                        bits=bits, channels=channels))


def vertex_colours_u8(path, n_vertices):
    """A mesh file's per-vertex colours as (n, 3) uint8 sRGB codes, or None (no per-vertex
    colours, another vertex count, unreadable): for commands that rewrite a face and keep
    its colour (``mfm animate``). Never raises."""
    try:
        src = read_colour(path, n_vertices=n_vertices)
    except (ScanError, OSError, ValueError):
        return None
    if src.kind != "vertex" or src.colours is None or len(src.colours) != n_vertices:
        return None
    return np.round(np.clip(src.colours, 0, 1) * 255).astype(np.uint8)
