"""Reading colour (issue 27 item 1): pipeline.io.read_colour beside read_mesh, every
format and bit depth, in read_mesh's vertex order, and bad input as one clear
``colour`` ScanError (never a failed shape)."""
import numpy as np
import pytest
from PIL import Image

from pipeline.io import read_colour, read_mesh
from stages.errors import ScanError
from stages.registration.colour import bilinear

RNG = np.random.default_rng(4)
# a 4x4 vertex grid, 18 triangles, in the xy plane
_g = np.stack(np.meshgrid(np.arange(4.0), np.arange(4.0)), -1).reshape(-1, 2)
VERTS = np.c_[_g * 10.0, np.zeros(16)]
FACES = np.array([[r * 4 + c, r * 4 + c + 1, (r + 1) * 4 + c + 1] for r in range(3)
                  for c in range(3)] + [[r * 4 + c, (r + 1) * 4 + c + 1, (r + 1) * 4 + c]
                                        for r in range(3) for c in range(3)])
COLS8 = RNG.integers(0, 256, (16, 3)).astype(np.uint8)


def _ply(path, props, rec, faces=FACES, comments=(), face_extra=None):
    head = ["ply", "format binary_little_endian 1.0", *[f"comment {c}" for c in comments],
            f"element vertex {len(rec)}", *props, f"element face {len(faces)}",
            "property list uchar int vertex_indices"]
    if face_extra is not None:
        head.append("property list uchar float texcoord")
    head.append("end_header")
    fdt = [("n", "u1"), ("i", "<i4", 3)] + ([("m", "u1"), ("t", "<f4", 6)]
                                           if face_extra is not None else [])
    fr = np.empty(len(faces), fdt)
    fr["n"], fr["i"] = 3, faces
    if face_extra is not None:
        fr["m"], fr["t"] = 6, face_extra
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode())
        fh.write(rec.tobytes())
        fh.write(fr.tobytes())
    return path


def _vrec(cols, names, dtype):
    rec = np.empty(len(VERTS), [("xyz", "<f4", 3)] + [(n, dtype) for n in names])
    rec["xyz"] = VERTS
    for k, n in enumerate(names):
        rec[n] = cols[:, k] if cols.ndim == 2 else cols
    return rec


def _xyz_props(names, t):
    return ["property float x", "property float y", "property float z"] + [
        f"property {t} {n}" for n in names]


@pytest.mark.parametrize("t,dtype,top", [("uchar", "u1", 255), ("ushort", "<u2", 65535),
                                         ("float", "<f4", 1.0)])
def test_ply_vertex_colours_8_16_bit_float(tmp_path, t, dtype, top):
    codes = (RNG.random((16, 4)) * top)
    codes = codes.astype(dtype) if t != "float" else codes.astype(np.float32)
    names = ("red", "green", "blue", "alpha")
    p = _ply(tmp_path / "a.ply", _xyz_props(names, t), _vrec(codes, names, dtype))
    v, _ = read_mesh(p)
    src = read_colour(p, n_vertices=len(v))
    assert src.kind == "vertex" and src.channels == 4
    assert src.bits == {"uchar": 8, "ushort": 16, "float": 32}[t]
    assert np.allclose(src.colours, codes[:, :3].astype(np.float64) / top, atol=1e-6)


def test_ply_grey(tmp_path):
    g = RNG.integers(0, 256, 16).astype(np.uint8)
    p = _ply(tmp_path / "g.ply", _xyz_props(("intensity",), "uchar"),
             _vrec(g, ("intensity",), "u1"))
    src = read_colour(p)
    assert src.channels == 1 and np.allclose(src.colours, np.repeat(g[:, None] / 255, 3, 1))


def test_ply_texture_file_with_face_texcoords(tmp_path):
    img = RNG.integers(0, 256, (8, 8, 3)).astype(np.uint8)
    Image.fromarray(img).save(tmp_path / "tex.png")
    uv = VERTS[:, :2] / 30.0
    tc = uv[FACES].reshape(len(FACES), 6)
    rec = _vrec(np.zeros((16, 0)), (), "u1")
    p = _ply(tmp_path / "t.ply", _xyz_props((), "uchar"), rec,
             comments=("TextureFile tex.png",), face_extra=tc)
    v, f = read_mesh(p)
    src = read_colour(p, n_vertices=len(v))
    assert src.kind == "texture" and src.image.shape == (8, 8, 3)
    # each read vertex's UV is its position / 30 (read_mesh's vertex order)
    assert np.allclose(src.uv, v[:, :2] / 30.0, atol=1e-6)
    assert np.allclose(src.image, img / 255.0, atol=1e-6)
    (tmp_path / "tex.png").unlink()
    with pytest.raises(ScanError) as e:
        read_colour(p)
    assert e.value.stage == "colour" and e.value.reason == "texture_missing"
    assert "texture 'tex.png' not found" in str(e.value)
    read_mesh(p)                                  # the shape still reads


def _obj(tmp_path, uv=None, texture="skin.png", mtl=True, vcol=None, name="m.obj"):
    lines = ["mtllib m.mtl"] if mtl else []
    for i, x in enumerate(VERTS):
        extra = "" if vcol is None else " " + " ".join(f"{c:.6f}" for c in vcol[i])
        lines.append(f"v {x[0]} {x[1]} {x[2]}{extra}")
    if uv is not None:
        lines += [f"vt {a} {b}" for a, b in uv]
        lines.append("usemtl skin")
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in FACES]
    else:
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in FACES]
    (tmp_path / name).write_text("\n".join(lines) + "\n")
    if mtl:
        (tmp_path / "m.mtl").write_text(f"newmtl skin\nKd 1 1 1\nmap_Kd {texture}\n")
    return tmp_path / name


def test_obj_texture_16bit_grey_and_errors(tmp_path):
    uv = VERTS[:, :2] / 30.0
    p = _obj(tmp_path, uv)
    g16 = (np.linspace(0, 65535, 64).reshape(8, 8)).astype(np.uint16)
    Image.fromarray(g16).save(tmp_path / "skin.png")
    v, f = read_mesh(p)
    src = read_colour(p, n_vertices=len(v))
    assert src.kind == "texture" and src.bits == 16 and src.channels == 1
    assert np.allclose(src.image[..., 0], g16 / 65535.0, atol=1e-6)
    assert np.allclose(src.uv, v[:, :2] / 30.0)
    # the image is read where the UV says: its corners
    got = bilinear(src.image, np.array([[0.0, 1.0], [1.0, 0.0]]))
    assert np.allclose(got[:, 0], [g16[0, 0] / 65535, g16[-1, -1] / 65535], atol=1e-6)
    # unreadable image, missing image, UVs out of range: one reason each
    (tmp_path / "skin.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(ScanError) as e:
        read_colour(p)
    assert e.value.reason == "texture_unreadable"
    (tmp_path / "skin.png").unlink()
    with pytest.raises(ScanError) as e:
        read_colour(p)
    assert e.value.reason == "texture_missing" and "'skin.png' not found" in str(e.value)
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(tmp_path / "skin.png")
    p2 = _obj(tmp_path, uv * 3.0, name="far.obj")
    with pytest.raises(ScanError) as e:
        read_colour(p2)
    assert e.value.reason == "bad_uv"
    assert read_mesh(p2)[0].shape == (16, 3)       # the shape is not touched


def test_obj_vertex_colours_off_and_no_colour(tmp_path):
    vcol = RNG.random((16, 3))
    p = _obj(tmp_path, vcol=vcol, mtl=False)
    src = read_colour(p)
    assert src.kind == "vertex" and np.allclose(src.colours, vcol, atol=1 / 255 + 1e-6)
    off = tmp_path / "c.off"
    off.write_text("COFF\n16 18 0\n" + "".join(
        f"{x[0]} {x[1]} {x[2]} {c[0]} {c[1]} {c[2]} 255\n" for x, c in zip(VERTS, COLS8))
        + "".join(f"3 {a} {b} {c}\n" for a, b, c in FACES))
    v, _ = read_mesh(off)
    src = read_colour(off, n_vertices=len(v))
    assert np.allclose(src.colours, COLS8 / 255.0)
    with pytest.raises(ScanError) as e:
        read_colour(off, n_vertices=15)
    assert e.value.reason == "bad_colours"
    plain = _obj(tmp_path, mtl=False, name="plain.obj")
    with pytest.raises(ScanError) as e:
        read_colour(plain)
    assert e.value.reason == "no_colour" and e.value.stage == "colour"


def test_glb_colour_0_and_base_colour_texture(tmp_path):
    import trimesh

    m = trimesh.Trimesh(VERTS, FACES, vertex_colors=np.c_[COLS8, np.full(16, 255)],
                        process=False)
    p = tmp_path / "c.glb"
    m.export(p)
    v, _ = read_mesh(p)
    src = read_colour(p, n_vertices=len(v))
    assert src.kind == "vertex"
    # the same vertex order as read_mesh: match by position
    i = [int(np.argmin(np.linalg.norm(VERTS - x, axis=1))) for x in v]
    assert np.allclose(src.colours, COLS8[i] / 255.0, atol=1e-6)
    img = Image.fromarray(RNG.integers(0, 256, (8, 8, 3)).astype(np.uint8))
    uv = VERTS[:, :2] / 30.0
    tm = trimesh.Trimesh(VERTS, FACES, visual=trimesh.visual.TextureVisuals(uv=uv, image=img),
                         process=False)
    p = tmp_path / "t.glb"
    tm.export(p)
    v, _ = read_mesh(p)
    src = read_colour(p, n_vertices=len(v))
    assert src.kind == "texture" and src.image.shape == (8, 8, 3)
    assert np.allclose(src.uv, v[:, :2] / 30.0, atol=1e-6)


def test_animate_keeps_the_face_colour(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from pipeline.io import write_ply
    from pipeline.reference import load_reference

    ref = load_reference()
    cols = RNG.integers(0, 256, (ref.n_vertices, 3)).astype(np.uint8)
    face = tmp_path / "face.ply"
    write_ply(face, ref.vertices, ref.faces, vertex_colors=cols)
    out = tmp_path / "moved.ply"
    mfm = str(Path(sys.executable).with_name("mfm"))
    r = subprocess.run([mfm, "animate", str(face), "--expression", "jawOpen=0.5", "--out",
                        str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert np.array_equal(np.round(read_colour(out).colours * 255).astype(np.uint8), cols)
    assert np.abs(read_mesh(out)[0] - read_mesh(face)[0]).max() > 5      # the jaw moved
