"""Mesh I/O: formats round-trip, every bad file gets its own reason, never a hang."""
import os

import numpy as np
import pytest
import trimesh

from pipeline.io import read_mesh, units_scale, write_ply
from stages.errors import ScanError

GLB = os.path.join(os.path.dirname(__file__), "data", "lee-perry-smith", "LeePerrySmith.glb")


@pytest.fixture(scope="module")
def mesh():
    rng = np.random.default_rng(4)
    n = 30
    g = np.arange(n, dtype=np.float64) * 4.0
    x, y = np.meshgrid(g, g)
    v = np.c_[x.ravel(), y.ravel(), rng.normal(0, 1, n * n)].astype(np.float32).astype(np.float64)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.r_[np.c_[a, b, d], np.c_[a, d, c]].astype(np.int64)


def _reason(path, **kw):
    with pytest.raises(ScanError) as e:
        read_mesh(path, **kw)
    assert e.value.stage == "read"
    assert "\n" not in str(e.value)
    return e.value.reason


def test_ply_roundtrip_and_units(tmp_path, mesh):
    v, f = mesh
    p = tmp_path / "a.ply"
    write_ply(p, v, f, comment="test")
    v2, f2 = read_mesh(p)
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(f2, f)
    assert v2.dtype == np.float64 and f2.dtype == np.int64
    np.testing.assert_allclose(read_mesh(p, units="cm")[0], v * 10)
    np.testing.assert_allclose(read_mesh(p, units="m")[0], v * 1000)
    np.testing.assert_allclose(read_mesh(p, units=50.0)[0], v * 50)
    write_ply(tmp_path / "b.ply", v, f, comment="test")
    assert (tmp_path / "a.ply").read_bytes() == (tmp_path / "b.ply").read_bytes()
    for bad in ("inch", -1.0, 0, float("nan"), True):
        with pytest.raises(ValueError):
            units_scale(bad)


@pytest.mark.parametrize("ext", ["obj", "stl", "off", "glb", "ascii.ply"])
def test_other_formats(tmp_path, mesh, ext):
    v, f = mesh
    p = tmp_path / f"a.{ext}"
    m = trimesh.Trimesh(v, f, process=False)
    if ext == "ascii.ply":
        m.export(p, encoding="ascii")
    else:
        m.export(p)
    v2, f2 = read_mesh(p)
    # STL stores triangle soup: compare the triangles' corner positions
    np.testing.assert_allclose(v2[f2], v[f], atol=1e-4)


def test_real_glb_scan():
    v, f = read_mesh(GLB)
    assert v.shape == (9279, 3) and f.shape == (17684, 3)
    assert 5 < np.ptp(v, axis=0).max() < 12          # no units: 1 unit is about 5 cm


def test_empty_missing_unreadable(tmp_path):
    (tmp_path / "e.ply").write_bytes(b"")
    assert _reason(tmp_path / "e.ply") == "empty"
    (tmp_path / "e.obj").write_bytes(b"")
    assert _reason(tmp_path / "e.obj") == "empty"
    assert _reason(tmp_path / "nope.ply") == "missing"
    assert _reason(tmp_path) == "missing"
    junk = np.random.default_rng(0).integers(1, 256, 5000, dtype=np.uint8).tobytes()
    for ext in ("ply", "stl", "obj", "off", "glb"):
        (tmp_path / f"junk.{ext}").write_bytes(junk)
        assert _reason(tmp_path / f"junk.{ext}") == "unreadable", ext
    (tmp_path / "h.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex nine\nend_header\n")
    assert _reason(tmp_path / "h.ply") == "unreadable"
    (tmp_path / "text.obj").write_text("# only a comment\n")
    assert _reason(tmp_path / "text.obj") == "no_vertices"


def test_truncated_binary_ply(tmp_path, mesh):
    v, f = mesh
    write_ply(tmp_path / "a.ply", v, f)
    data = (tmp_path / "a.ply").read_bytes()
    for cut in (len(data) - 1, len(data) - 200, len(data) // 2, 60):
        (tmp_path / "t.ply").write_bytes(data[:cut])
        assert _reason(tmp_path / "t.ply") == "truncated", cut
    # with extra vertex properties (normals, colours) the bound is still exact
    m = trimesh.Trimesh(v, f, process=False)
    m.visual.vertex_colors = np.full((len(v), 4), 200, np.uint8)
    m.export(tmp_path / "c.ply", encoding="binary", vertex_normal=True)
    data = (tmp_path / "c.ply").read_bytes()
    assert read_mesh(tmp_path / "c.ply")[0].shape == v.shape
    (tmp_path / "tc.ply").write_bytes(data[:-13])
    assert _reason(tmp_path / "tc.ply") == "truncated"


def test_truncated_ascii_ply(tmp_path, mesh):
    v, f = mesh
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "a.ply", encoding="ascii")
    data = (tmp_path / "a.ply").read_bytes()
    for cut in (len(data) - 5, len(data) - 400, len(data) // 2):
        (tmp_path / "t.ply").write_bytes(data[:cut])
        assert _reason(tmp_path / "t.ply") == "truncated", cut
    (tmp_path / "h.ply").write_bytes(data[: data.find(b"end_header")])
    assert _reason(tmp_path / "h.ply") == "truncated"


def test_truncated_stl(tmp_path, mesh):
    v, f = mesh
    trimesh.Trimesh(v, f, process=False).export(tmp_path / "a.stl")
    data = (tmp_path / "a.stl").read_bytes()
    (tmp_path / "t.stl").write_bytes(data[:-30])
    assert _reason(tmp_path / "t.stl") == "truncated"


def test_nan_inf_and_bad_faces(tmp_path, mesh):
    v, f = mesh
    for bad in (np.nan, np.inf, -np.inf):
        w = v.copy()
        w[7, 2] = bad
        write_ply(tmp_path / "n.ply", w, f)
        assert _reason(tmp_path / "n.ply") == "nan"
        trimesh.Trimesh(w, f, process=False).export(tmp_path / "n.obj")
        assert _reason(tmp_path / "n.obj") == "nan"
    g = f.copy()
    g[3, 1] = len(v) + 10
    write_ply(tmp_path / "o.ply", v, g)
    assert _reason(tmp_path / "o.ply") == "bad_faces"
    lines = [f"v {x} {y} {z}" for x, y, z in v] + ["f 1 2 99999"]
    (tmp_path / "o.obj").write_text("\n".join(lines) + "\n")
    assert _reason(tmp_path / "o.obj") == "bad_faces"


def test_point_cloud_reads_without_faces(tmp_path, mesh):
    v, _ = mesh
    write_ply(tmp_path / "p.ply", v)
    v2, f2 = read_mesh(tmp_path / "p.ply")
    assert v2.shape == v.shape and f2.shape == (0, 3)


def test_write_ply_checks(tmp_path, mesh):
    v, f = mesh
    with pytest.raises(ValueError):
        write_ply(tmp_path / "x.ply", v[:, :2], f)
    with pytest.raises(ValueError):
        write_ply(tmp_path / "x.ply", v, f.astype(float))
    assert not (tmp_path / "x.ply").exists()
    write_ply(tmp_path / "e.ply", v, np.zeros((0, 3), int))
    assert read_mesh(tmp_path / "e.ply")[1].shape == (0, 3)
