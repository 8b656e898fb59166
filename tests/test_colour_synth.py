"""Synthetic colour truth (issue 27 item 6): the albedo across a population, scans with
per-vertex colours and textured scans against the truth, the geometry unchanged by
colour, `mfm synth --colour`."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import data_synth as ds
from data_synth import albedo as A
from data_synth.face import N_REF
from pipeline.io import read_colour, read_mesh
from stages.model.colour import delta_e, linear_to_srgb, srgb_to_lab
from stages.registration.colour import bilinear

MFM = str(Path(sys.executable).with_name("mfm"))


@pytest.fixture(scope="module")
def pair():
    """The same scan without and with colour (realistic, texture + shading + exposure)."""
    plain = ds.make_scan(11, "realistic")
    col = ds.make_scan(11, "realistic", colour=ds.ColourSpec(
        "texture", exposure=0.5, white_balance=0.05, shading=True))
    return plain, col


def test_geometry_does_not_depend_on_colour(pair):
    plain, col = pair
    assert np.array_equal(plain.vertices, col.vertices)
    assert np.array_equal(plain.faces, col.faces)
    for k, v in plain.truth.items():
        if isinstance(v, np.ndarray):
            assert np.array_equal(v, col.truth[k]), k
    assert "reference_colour" not in plain.truth and plain.colour is None
    assert col.truth["reference_colour"].shape == (N_REF, 3)
    assert col.colour["linear"].shape == (len(col.vertices), 3)
    assert not np.allclose(col.truth["colour_gain"], 1.0)        # exposure drawn
    assert np.isclose(np.linalg.norm(col.truth["colour_light"]), 1.0)


def test_albedo_population_and_features():
    f = A.features()
    lip, brow = f["lip"][:N_REF] > 0.9, f["brow"][:N_REF] > 0.9
    skin = (f["lip"][:N_REF] < 0.01) & (f["brow"][:N_REF] < 0.01) & (f["cheek"][:N_REF] < 0.1)
    assert 100 < lip.sum() < 1500 and 100 < brow.sum() < 1500
    Ls = []
    for s in range(30):
        lab = A.albedo_lab(A.draw_traits(A.colour_rng(s)))[:N_REF]
        Ls.append(np.median(lab[skin, 0]))
        assert np.median(lab[lip, 1]) > np.median(lab[skin, 1]) + 5       # lips redder
        assert np.median(lab[brow, 0]) < np.median(lab[skin, 0]) - 5      # brows darker
        # fine variation: skin is not flat, but smooth (a few ΔE across the face)
        assert 0.5 < lab[skin, 0].std() < 6
    assert np.ptp(Ls) > 20                                               # light to dark skin
    # the truth is the albedo in sRGB on the reference
    tr = A.draw_traits(A.colour_rng(3))
    assert np.allclose(np.clip(linear_to_srgb(A.albedo_linear(tr)), 0, 1)[:N_REF],
                       ds.make_scan(3, "clean", colour="vertex").truth["reference_colour"])


def test_vertex_colours_in_the_file_and_against_the_truth(tmp_path):
    m = ds.write_database(tmp_path, 1, seed=5, profile="clean", progress=False,
                          colour=ds.ColourSpec("vertex", bits=16))
    path = tmp_path / m.file[0]
    v, f = read_mesh(path)
    src = read_colour(path, n_vertices=len(v))
    assert src.kind == "vertex" and src.bits == 16
    s = ds.make_scan(int(m.seed[0]), "clean", colour="vertex")
    assert np.array_equal(v, s.vertices)
    want = np.clip(linear_to_srgb(np.clip(s.colour["linear"], 0, 1)), 0, 1)
    assert np.abs(src.colours - want).max() < 1.0 / 65535 + 1e-6
    # a scan vertex lies on the true surface: its colour is the albedo there; the
    # scan vertices nearest the reference vertices (< 0.3 mm) carry nearly their colour
    from scipy.spatial import cKDTree

    truth = ds.load_truth(tmp_path / m.truth[0])
    d, i = cKDTree(v).query(truth["reference_vertices"])
    near = d < 0.3
    assert near.sum() > 300
    de = delta_e(src.colours[i[near]], truth["reference_colour"][near])
    assert np.median(de) < 0.5 and np.percentile(de, 95) < 2.0


def test_textured_scan_atlas_reproduces_the_vertex_colours(tmp_path):
    m = ds.write_database(tmp_path, 1, seed=6, profile="realistic", progress=False,
                          colour="texture")
    path = tmp_path / m.file[0]
    assert path.suffix == ".obj"
    assert (path.with_suffix(".mtl")).is_file() and (path.with_suffix(".png")).is_file()
    v, f = read_mesh(path)
    s = ds.make_scan(int(m.seed[0]), "realistic", colour="texture")
    assert len(v) > len(s.vertices)                  # the UV seams split vertices
    src = read_colour(path, n_vertices=len(v))
    assert src.kind == "texture" and src.files["texture"].endswith(".png")
    # every read vertex sits on a file vertex; the texture at its UV is that vertex's colour
    from scipy.spatial import cKDTree

    d, i = cKDTree(s.vertices).query(v)
    assert d.max() < 1e-6
    got = bilinear(src.image, src.uv)
    want = np.clip(linear_to_srgb(np.clip(s.colour["linear"][i], 0, 1)), 0, 1)
    de = delta_e(got, want)
    assert np.median(de) < 0.3 and np.percentile(de, 99) < 1.5


def test_cli_colour(tmp_path):
    out = tmp_path / "db"
    r = subprocess.run([MFM, "synth", str(out), "--n", "1", "--profile", "clean",
                        "--colour", "vertex", "--exposure", "0.3", "--no-progress"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ply = next((out / "scans").glob("*.ply"))
    assert b"property uchar red" in ply.read_bytes()[:400]
    with np.load(next((out / "truth").glob("*.npz"))) as t:
        assert t["reference_colour"].shape == (N_REF, 3)
    r = subprocess.run([MFM, "synth", str(tmp_path / "x"), "--n", "1", "--shading"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "need --colour" in r.stderr
    r = subprocess.run([MFM, "synth", str(tmp_path / "y"), "--n", "1", "--colour", "texture",
                        "--colour-bits", "16"], capture_output=True, text=True)
    assert r.returncode == 2 and "8 bits" in r.stderr
