"""data_synth and `mfm synth`: counts and defects per profile, truth against the
scan surface, pose consistency, determinism, PLY round trip, CLI bad input."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

import data_synth as ds
from data_synth.defects import FRAGMENT, SPIKE, SURFACE, surface_distance
from data_synth.face import apply_pose, load_ict, neutral_face
from pipeline.io import read_mesh

LM = load_ict()["landmarks"]
MFM = str(Path(sys.executable).with_name("mfm"))
# landmarks away from scan borders (eye holes, lip crease, grazing jaw sides)
INTERIOR = np.r_[6:11, 17:36, 48:60]


@pytest.fixture(scope="module")
def scans():
    return {p: [ds.make_scan(s, p) for s in range(n)]
            for p, n in (("clean", 2), ("realistic", 4), ("hard", 2))}


def records(scan, kind):
    return [r for r in json.loads(str(scan.truth["defects"])) if r["kind"] == kind]


def components(scan):
    n, f = len(scan.vertices), scan.faces
    a = coo_matrix((np.ones(f.size), (f.ravel(), np.roll(f, 1, 1).ravel())), shape=(n, n))
    return connected_components(a, directed=False)[1]


def real_faces(scan):
    k = scan.truth["vertex_kind"]
    return scan.faces[(k[scan.faces] == SURFACE).all(1)]


def boundary_points(vertices, faces):
    """Vertices on the mesh border (edges used by one triangle): (b, 3)."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), 1)
    u, c = np.unique(e, axis=0, return_counts=True)
    return vertices[np.unique(u[c == 1])]


def umeyama(src, dst):
    """Similarity (4, 4) best mapping src (n, 3) onto dst (n, 3), and the RMS residual."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, s, vt = np.linalg.svd(b.T @ a / len(src))
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    r = u @ d @ vt
    c = np.trace(np.diag(s) @ d) / (a ** 2).sum(1).mean()
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = c * r, md - c * r @ ms
    return m, np.sqrt(((apply_pose(m, src) - dst) ** 2).sum(1).mean())


def test_shapes_and_types(scans):
    s = scans["realistic"][0]
    t = s.truth
    assert s.vertices.dtype == np.float64 and s.vertices.shape[1] == 3
    assert s.faces.dtype == np.int64 and s.faces.min() >= 0 and s.faces.max() < len(s.vertices)
    assert t["reference_vertices"].shape == (6706, 3) and t["landmarks"].shape == (68, 3)
    assert t["covered"].shape == (6706,) and t["covered"].dtype == bool
    assert t["identity"].shape == (100,) and t["expression"].shape == (53,)
    assert t["pose"].shape == (4, 4) and t["units"] == "mm"
    assert t["vertex_kind"].shape == (len(s.vertices),)
    np.testing.assert_array_equal(t["landmarks"], t["reference_vertices"][LM])
    assert s.meta["n_vertices"] == len(s.vertices) and s.meta["profile"] == "realistic"
    # every vertex is used by a triangle; no degenerate index triples
    assert len(np.unique(s.faces)) == len(s.vertices)
    assert (np.diff(np.sort(s.faces, 1), axis=1) > 0).all()


@pytest.mark.parametrize("profile", ["clean", "realistic", "hard"])
def test_vertex_counts(scans, profile):
    n = np.array([s.meta["n_vertices"] for s in scans[profile]])
    lo = 25000 if profile == "hard" else 30000
    assert (n >= lo).all() and (n <= 40000).all(), n
    if profile == "realistic":
        assert abs(n.mean() - 35000) < 2000, n


def test_clean_profile(scans):
    for s in scans["clean"]:
        k = s.truth["vertex_kind"]
        assert (k == SURFACE).all()
        assert not records(s, "hole") and not records(s, "dropout") and not records(s, "fragment")
        np.testing.assert_allclose(s.truth["pose"], np.eye(4), atol=1e-12)
        assert not s.truth["expression"].any()
        # frontal: all nose and brow landmarks, most of the face covered
        assert s.truth["covered"][LM[18:26]].all() and s.truth["covered"][LM[27:36]].all()
        assert s.truth["covered"].mean() > 0.7


def test_realistic_defects(scans):
    for s in scans["realistic"]:
        k = s.truth["vertex_kind"]
        assert 2 <= len(records(s, "hole")) <= 5
        assert 0.004 <= (k == SPIKE).mean() <= 0.006
        frags = records(s, "fragment")
        assert 1 <= len(frags) <= 3
        lab = components(s)
        flab = np.unique(lab[k == FRAGMENT])
        assert len(flab) == len(frags)                      # each fragment its own component
        assert not np.isin(lab[k != FRAGMENT], flab).any()  # and disconnected from the face
        surf = cKDTree(s.vertices[k == SURFACE])
        assert surf.query(s.vertices[k == FRAGMENT])[0].min() >= 20.0   # some cm away
        m = s.meta["pose"]
        assert abs(m["yaw"]) <= 30 and abs(m["pitch"]) <= 15 and abs(m["roll"]) <= 10
        # spikes stick out: several mm from the real surface
        d = surface_distance(s.vertices[k == SPIKE], s.vertices, real_faces(s))
        assert np.median(d) > 2.0
        # holes: no real surface left near the centre of a hole blob
        for h in records(s, "hole"):
            assert surf.query(h["centre"])[0] >= 0.8 * h["radius_mm"]
    assert any(records(s, "dropout") for s in scans["realistic"])
    assert any(s.truth["expression"].any() for s in scans["realistic"])
    assert not all(s.truth["expression"].any() for s in scans["realistic"])
    t = np.array([s.truth["pose"][:3, 3] for s in scans["realistic"]])
    assert np.abs(t).max() > 100                                  # moved in the scanner frame


def test_dark_area_dropouts_uncover_landmarks(scans):
    lids = {"eye_right": [37, 38, 40, 41], "eye_left": [43, 44, 46, 47],
            "brow_right": [18, 19, 20], "brow_left": [23, 24, 25]}
    seen = 0
    for s in scans["realistic"] + scans["hard"]:
        for r in records(s, "dropout"):
            if r["area"] in lids and r["removed"] > 0:
                assert not s.truth["covered"][LM[lids[r["area"]]]].any(), r
                seen += 1
    assert seen >= 3


def test_hard_profile(scans):
    for s in scans["hard"]:
        k = s.truth["vertex_kind"]
        assert 0.015 <= (k == SPIKE).mean() <= 0.025
        missing = float(s.meta["defects"].split("face_missing=")[1].split(";")[0])
        assert 0.1 <= missing <= 0.3
        sc = np.cbrt(np.linalg.det(s.truth["pose"][:3, :3]))
        assert 0.85 <= sc <= 1.15
        assert abs(s.meta["pose"]["yaw"]) <= 45 and abs(s.meta["pose"]["roll"]) <= 20
        assert s.truth["covered"].mean() < scans["clean"][0].truth["covered"].mean()


@pytest.mark.parametrize("profile,sigma", [("clean", 0.1), ("realistic", 0.2)])
def test_truth_lies_on_scan_surface(scans, profile, sigma):
    for s in scans[profile][:2]:
        cov = s.truth["covered"]
        faces = real_faces(s)
        d = surface_distance(s.truth["reference_vertices"][cov], s.vertices, faces)
        assert np.median(d) < sigma and np.percentile(d, 80) < 3 * sigma
        # covered landmarks away from holes and borders: on the surface within the noise
        border = cKDTree(boundary_points(s.vertices, faces)).query(s.truth["landmarks"])[0]
        ids = INTERIOR[cov[LM[INTERIOR]] & (border[INTERIOR] > 3.0)]
        assert len(ids) >= 10
        dl = surface_distance(s.truth["landmarks"][ids], s.vertices, faces)
        assert np.median(dl) < sigma and dl.max() < 4 * sigma + 0.15, dl
        # not covered = really no surface within 1.5 mm
        far = surface_distance(s.truth["reference_vertices"][~cov], s.vertices, faces)
        assert (far > 1.5).all()


@pytest.mark.parametrize("profile", ["realistic", "hard"])
def test_pose_maps_reference_onto_truth(scans, profile):
    for s in scans[profile]:
        t = s.truth
        x = neutral_face(t["identity"], t["expression"])[:6706]
        np.testing.assert_allclose(apply_pose(t["pose"], x), t["reference_vertices"], atol=1e-9)
        if not t["expression"].any():
            m, rms = umeyama(x, t["reference_vertices"])
            assert rms < 1e-6
            np.testing.assert_allclose(m, t["pose"], atol=1e-6)


def test_same_seed_same_bytes_any_n(tmp_path):
    a = ds.write_database(tmp_path / "a", 2, seed=3, progress=False)
    b = ds.write_database(tmp_path / "b", 3, seed=3, progress=False, workers=2)
    assert list(a.scan_id) == ["realistic-3-0000", "realistic-3-0001"]
    assert list(b.scan_id)[:2] == list(a.scan_id)
    for sid in a.scan_id:
        for sub, ext in (("scans", "ply"), ("truth", "npz")):
            fa = (tmp_path / "a" / sub / f"{sid}.{ext}").read_bytes()
            fb = (tmp_path / "b" / sub / f"{sid}.{ext}").read_bytes()
            assert fa == fb
    assert a.equals(b.iloc[:2])
    assert (tmp_path / "a" / "manifest.csv").is_file()
    # another seed gives other scans
    c = ds.make_scan(int(b.seed[2]), "realistic")
    assert not np.array_equal(c.truth["identity"],
                              np.load(tmp_path / "b" / "truth" / f"{a.scan_id[0]}.npz")["identity"])
    # the manifest's per-scan seed reproduces the scan; the PLY round-trips exactly
    s = ds.make_scan(int(a.seed[1]), "realistic")
    v, f = read_mesh(tmp_path / "a" / a.file[1])
    np.testing.assert_array_equal(v, s.vertices)
    np.testing.assert_array_equal(f, s.faces)
    assert a.n_vertices[1] == len(v)
    tr = np.load(tmp_path / "a" / a.truth[1])
    for key in ("reference_vertices", "covered", "pose", "vertex_kind"):
        np.testing.assert_array_equal(tr[key], s.truth[key])
    assert str(tr["units"]) == "mm" and json.loads(str(tr["defects"]))
    lt = ds.load_truth(tmp_path / "a" / a.truth[1])
    assert lt["units"] == "mm" and lt["defects"] == json.loads(s.truth["defects"])


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="profile"):
        ds.make_scan(0, "noisy")
    with pytest.raises(ValueError, match="seed"):
        ds.make_scan(-1)
    with pytest.raises(ValueError, match="n must"):
        ds.write_database("/nonexistent-never", 0)


def run_mfm(*args):
    return subprocess.run([MFM, "synth", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("case", ["n0", "profile", "unwritable", "file", "seed", "points"])
def test_cli_bad_input_one_line_exit_2(tmp_path, capsys, case):
    from pipeline.cli import main

    (tmp_path / "afile").write_text("x")
    args = {"n0": [tmp_path / "db", "--n", "0"],
            "profile": [tmp_path / "db", "--profile", "noisy"],
            "unwritable": [tmp_path / "afile" / "db", "--n", "1"],
            "file": [tmp_path / "afile", "--n", "1"],
            "seed": [tmp_path / "db", "--seed", "-4"],
            "points": [tmp_path / "db", "--points", "10"]}[case]
    with pytest.raises(SystemExit) as exc:
        main(["synth", *map(str, args)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mfm: error:"), err
    assert not (tmp_path / "db" / "manifest.csv").exists()


def test_cli_console_script_exit_2(tmp_path):
    r = run_mfm(tmp_path / "db", "--n", "0")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == "mfm: error: --n must be at least 1, got 0"


def test_cli_writes_database_and_preview(tmp_path):
    r = run_mfm(tmp_path / "db", "--n", "1", "--seed", "5", "--profile", "clean",
                "--preview", tmp_path / "p.png", "--no-progress")
    assert r.returncode == 0, r.stderr
    ids = ["clean-5-0000"]
    for sid in ids:
        v, f = read_mesh(tmp_path / "db" / "scans" / f"{sid}.ply")
        assert len(v) > 30000 and len(f) > 55000
        assert (tmp_path / "db" / "truth" / f"{sid}.npz").is_file()
    import pandas as pd
    m = pd.read_csv(tmp_path / "db" / "manifest.csv")
    assert list(m.scan_id) == ids
    assert {"scan_id", "file", "profile", "seed", "defects", "n_vertices"} <= set(m.columns)
    png = (tmp_path / "p.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 50000
    assert "--profile" in run_mfm("--help").stdout


# ---- defect profiles (issue 13): the truth says which reference vertices are measured ----

DEFECT_SEEDS = {"partial": 4, "half": 1, "lower": 2, "upper": 3, "corrupt": 5}


@pytest.fixture(scope="module")
def defect_scans():
    return {p: ds.make_scan(s, p) for p, s in DEFECT_SEEDS.items()}


def _neutral_ref(scan):
    """The true reference vertices mapped back to the neutral frame (6706, 3)."""
    return apply_pose(np.linalg.inv(scan.truth["pose"]), scan.truth["reference_vertices"])


@pytest.mark.parametrize("profile", list(DEFECT_SEEDS))
def test_defect_truth_surface_and_measured(defect_scans, profile):
    s = defect_scans[profile]
    t = s.truth
    sv, sf = t["surface_vertices"], t["surface_faces"]
    assert sv.shape == (11248, 3) and sf.shape == (22288, 3) and sf.max() < len(sv)
    np.testing.assert_array_equal(sv[:6706], t["reference_vertices"])
    m = t["measured"]
    assert m.dtype == bool and m.shape == (6706,) and not (m & ~t["covered"]).any()
    # measured vertices lie on the scan's undisturbed surface, the others do not
    d = surface_distance(t["reference_vertices"][m], s.vertices, real_faces(s))
    assert np.percentile(d, 99) < 1.5


def test_partial_keeps_a_disc_of_20_to_30_percent(defect_scans):
    s = defect_scans["partial"]
    (cut,) = records(s, "cut")
    m = s.truth["measured"]
    assert 0.12 < m.mean() < 0.32 and 0.2 <= cut["keep"] <= 0.3
    r = np.linalg.norm(_neutral_ref(s)[m] - cut["centre"], axis=1)
    assert r.max() < cut["radius_mm"] + 4.0
    assert s.truth["vertex_kind"].size == len(s.vertices) < 12000


@pytest.mark.parametrize("profile", ["half", "lower", "upper"])
def test_cut_profiles_remove_their_part(defect_scans, profile):
    s = defect_scans[profile]
    (cut,) = records(s, "cut")
    x = _neutral_ref(s)
    m = s.truth["measured"]
    assert m.mean() > 0.15
    if profile == "half":
        side = 1.0 if cut["side"] == "left" else -1.0
        assert (side * (x[m, 0] - cut["midline_x_mm"]) < 4.0).all()   # border triangles
        assert (side * (x[~m, 0] - cut["midline_x_mm"]) > 0).mean() > 0.6
    elif profile == "lower":
        assert (x[m, 1] > cut["below_y_mm"] - 4.0).all()
        assert not m[LM[48:68]].any() and not m[LM[6:11]].any()     # mouth, chin
    else:
        assert (x[m, 1] < cut["above_y_mm"] + 4.0).all()
        assert not m[LM[17:27]].any() and not m[LM[36:48]].any()    # brows, eyes
        assert m[LM[48:55]].mean() > 0.5                             # the mouth stays


def test_corrupt_profile_measures_80_percent_wrongly(defect_scans):
    from data_synth.defects import CORRUPT

    s = defect_scans["corrupt"]
    (rec,) = records(s, "corrupt")
    assert 0.7 <= rec["fraction_of_face"] <= 0.8
    k = s.truth["vertex_kind"]
    wrong = k == CORRUPT
    assert wrong.sum() > 10000
    d = surface_distance(s.vertices[wrong], s.truth["surface_vertices"], s.truth["surface_faces"])
    assert np.percentile(d, 90) > 3.0 and d.max() < 8.0 + 6 * 1.5
    ok = surface_distance(s.vertices[k == SURFACE][::20], s.truth["surface_vertices"],
                          s.truth["surface_faces"])
    assert np.median(ok) < 0.3
    m = s.truth["measured"]
    assert m.mean() < 0.3 and m.sum() > 300


def test_defect_truth_file_round_trip_and_cli_profiles(tmp_path):
    r = subprocess.run([MFM, "synth", str(tmp_path / "db"), "--n", "1", "--profile", "lower",
                        "--no-progress"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lt = ds.load_truth(tmp_path / "db" / "truth" / "lower-0-0000.npz")
    s = ds.make_scan(ds.scan_seed(0, 0), "lower")
    for key in ("measured", "surface_vertices"):
        np.testing.assert_array_equal(lt[key], s.truth[key])
    np.testing.assert_array_equal(lt["surface_faces"], load_ict()["faces"])
    with np.load(tmp_path / "db" / "truth" / "lower-0-0000.npz") as d:
        assert "surface_faces" not in d.files          # the triangles are stored once


def test_data_synth_does_not_import_pipeline():
    code = ("import sys, data_synth; data_synth.make_scan(0, 'clean'); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'pipeline'))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr


def test_points_makes_denser_scans_of_the_same_face(tmp_path):
    """``points`` (``mfm synth --points``): ~that many ray hits, the same face and pose
    as the default density; out-of-range values are refused."""
    dense = ds.write_database(tmp_path / "d", 1, seed=4, progress=False, points=90_000)
    base = ds.make_scan(int(dense.seed[0]), "realistic")
    n = int(dense.n_vertices[0])
    assert 60_000 < n < 95_000 and n > 2 * len(base.vertices)
    tr = np.load(tmp_path / "d" / dense.truth[0])
    for key in ("identity", "pose", "reference_vertices"):
        np.testing.assert_array_equal(tr[key], base.truth[key])
    assert b"target_points=90000" in (tmp_path / "d" / dense.file[0]).read_bytes()[:400]
    with pytest.raises(ValueError, match="points"):
        ds.write_database(tmp_path / "e", 1, points=50)


def test_turned_and_beyond_profiles():
    """``turned``: the realistic scan with the face turned up to 60 degrees of yaw (25
    pitch, roll); ``beyond``: a face outside the ICT model's span. Projected on the 100
    ICT identity modes (least squares, in the neutral frame), a realistic face without
    expression is explained to ~0 mm, a beyond face leaves millimetres; its truth
    still follows its surface (landmarks = its reference vertices' ICT ids)."""
    from data_synth import make_scan
    from data_synth.database import PROFILES

    assert (PROFILES["turned"].yaw, PROFILES["turned"].pitch, PROFILES["turned"].roll) == \
        (60, 25, 25)
    ict = load_ict()
    modes = ict["identity_modes"].reshape(100, -1, 3)[:, :6706].reshape(100, -1)
    gram = modes @ modes.T

    def unexplained(scan):
        pose = scan.truth["pose"]
        s = np.cbrt(np.linalg.det(pose[:3, :3]))
        x = (scan.truth["reference_vertices"] - pose[:3, 3]) @ pose[:3, :3] / s ** 2
        d = (x - ict["neutral"][:6706]).ravel()
        w = np.linalg.solve(gram, modes @ d)
        return float(np.sqrt(np.mean((d - modes.T @ w).reshape(-1, 3) ** 2) * 3))

    neutral = np.zeros(53)
    real, beyond = make_scan(3, "realistic", expression=neutral), \
        make_scan(3, "beyond", expression=neutral)
    assert unexplained(real) < 0.05
    assert unexplained(beyond) > 1.0
    assert np.array_equal(beyond.truth["landmarks"],
                          beyond.truth["reference_vertices"][ict["landmarks"]])
    assert "population" in beyond.truth["defects"]
    # one deformation at a time: the others' draws unchanged, each one outside the span
    bumps = make_scan(3, "beyond-bumps", expression=neutral)
    assert 0.05 < unexplained(bumps) < unexplained(beyond)
    from data_synth.population import beyond_face, population_rng
    with pytest.raises(ValueError, match="unknown population kind"):
        beyond_face(np.zeros(100), None, population_rng(0), kinds=("huge",))
