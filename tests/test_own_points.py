"""The user's own landmark set (issue 29 item 2): annotations of any named points,
calibrated onto the reference surface, stored in REF.npz with their names, and
reported by every registration beside the 68."""
import json
import os

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.annotations import read_annotation, read_names, read_points
from pipeline.cli import cli
from pipeline.reference import load_reference, read_reference, save_reference
from stages.errors import InputError
from stages.template import calibrate as C
from stages.template.reference import (surface_points, user_landmark_points, user_landmarks,
                                       with_user_landmarks)

REF = load_reference()
NAMES = [str(n) for n in REF.landmark_names]
OWN = ["glabella", "alare_r", "alare_l", "subnasale", "pogonion"]


def _own(seed=0):
    return {n: np.random.default_rng(seed + k).normal(size=3) * 30 for k, n in enumerate(OWN)}


# ----------------------------------------------------------------------------- readers

def test_own_points_in_every_format(tmp_path):
    own = _own()
    p68 = np.full((68, 3), np.nan)
    p68[30] = [1.0, 2.0, 3.0]
    rows = list(own.items())
    # CSV name,x,y,z: a Multi-PIE name is one of the 68, any other name an own point
    (tmp_path / "a.csv").write_text("name,x,y,z\n" + f"{NAMES[30]},1,2,3\n" + "".join(
        f"{n},{p[0]},{p[1]},{p[2]}\n" for n, p in rows))
    xml = "".join(f'<point x="{p[0]}" y="{p[1]}" z="{p[2]}" name="{n}"/>' for n, p in rows)
    xml += f'<point x="1" y="2" z="3" name="{NAMES[30]}"/><point x="9" y="9" z="9" name="x" active="0"/>'
    (tmp_path / "a.pp").write_text(f"<PickedPoints>{xml}</PickedPoints>")
    pts = [[float(v) for v in p] for _, p in rows]
    (tmp_path / "a.ljson").write_text(json.dumps(
        {"landmarks": {"points": pts}, "labels": [{"label": n, "mask": [i]}
                                                   for i, (n, _) in enumerate(rows)]}))
    (tmp_path / "b.ljson").write_text(json.dumps({"landmarks": {"points": pts}}))
    np.save(tmp_path / "a.npy", np.array(pts))
    (tmp_path / "names.txt").write_text("# lab scheme\n" + "\n".join(OWN) + "\n")
    names = read_names(str(tmp_path / "names.txt"))
    assert names == OWN
    for f, kw in (("a.csv", {}), ("a.pp", {}), ("a.ljson", {}), ("b.ljson", {"point_names": names}),
                  ("a.npy", {"point_names": names})):
        got68, got = read_points(str(tmp_path / f), NAMES, **kw)
        assert list(got) == OWN, f
        assert all(np.allclose(got[n], own[n]) for n in OWN), f
        assert np.isfinite(got68).all(1).sum() == (1 if f in ("a.csv", "a.pp") else 0), f
    # in cm; and --own-points: a lab's points named 1..5 are not Multi-PIE indices
    got68, got = read_points(str(tmp_path / "a.csv"), NAMES, units="cm")
    assert np.allclose(got["pogonion"], 10 * own["pogonion"]) and np.allclose(got68[30], [10, 20, 30])
    (tmp_path / "n.csv").write_text("name,x,y,z\n1,1,2,3\n2,4,5,6\n")
    assert np.isfinite(read_points(str(tmp_path / "n.csv"), NAMES)[0]).all(1).sum() == 2
    got68, got = read_points(str(tmp_path / "n.csv"), NAMES, own=True)
    assert list(got) == ["1", "2"] and not np.isfinite(got68).any()


@pytest.mark.parametrize("name, text, problem", [
    ("a.csv", "name,x,y,z\nglabella,1,2,3\nglabella,1,2,3\n", "'glabella' is given twice"),
    ("a.csv", "name,x,y,z\n,1,2,3\n", "without a name"),
    ("a.ljson", json.dumps({"landmarks": {"points": [[0, 0, 0]] * 5}}), "no names for them"),
])
def test_bad_own_point_files_name_the_file_and_problem(tmp_path, name, text, problem):
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(InputError, match=problem) as e:
        read_points(str(f), NAMES)
    assert str(f) in str(e.value)
    np.save(tmp_path / "x.npy", np.zeros((5, 3)))
    with pytest.raises(InputError, match="names file names 4"):
        read_points(str(tmp_path / "x.npy"), NAMES, point_names=OWN[:4])


def test_read_annotation_still_only_the_68_and_skips_register_own_rows(tmp_path):
    """``read_annotation`` (the 68) keeps refusing unknown names, and reads ``mfm
    register``'s landmarks.csv (own points: rows without an index) as the 68 alone."""
    f = tmp_path / "l.csv"
    f.write_text(f"index,name,x,y,z,residual\n30,{NAMES[30]},1,2,3,0.1\n,glabella,4,5,6,\n")
    p = read_annotation(str(f), NAMES)
    assert np.isfinite(p).all(1).sum() == 1 and np.allclose(p[30], [1, 2, 3])
    p68, own = read_points(str(f), NAMES)
    assert list(own) == ["glabella"] and np.allclose(own["glabella"], [4, 5, 6])


# ----------------------------------------------------------------------------- reference

def test_user_points_round_trip_and_follow_a_registered_face(tmp_path):
    rng = np.random.default_rng(1)
    tri = rng.integers(0, len(REF.faces), 4)
    bary = rng.dirichlet(np.ones(3), 4)
    ref = with_user_landmarks(REF, ["a", "b", "c", "d"], tri, bary)
    assert np.array_equal(ref.landmark_points, REF.landmark_points)
    save_reference(tmp_path / "r.npz", ref)
    back = read_reference(str(tmp_path / "r.npz"))
    n, t, b = user_landmarks(back)
    assert list(n) == ["a", "b", "c", "d"] and np.array_equal(t, tri) and np.allclose(b, bary)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = 1.05 * REF.vertices @ q.T + 7.0          # a 'registered face': same topology
    _, pts = user_landmark_points(back, moved)
    want = 1.05 * surface_points(REF.vertices, REF.faces, tri, bary) @ q.T + 7.0
    assert np.allclose(pts, want)
    assert len(user_landmarks(REF)[0]) == 0
    with pytest.raises(ValueError, match="unique"):
        with_user_landmarks(REF, ["a", "a"], tri[:2], bary[:2])


# ----------------------------------------------------------------------------- the commands

def _scheme():
    """8 own points between and beside the Multi-PIE points, on the reference surface."""
    p = REF.landmark_points
    q = np.stack([(p[19] + p[24]) / 2 + [0, 8, 0], p[31] + [-4, 1, 0], p[35] + [4, 1, 0],
                  p[33] + [0, -3, 0], (p[8] + p[57]) / 2, (p[37] + p[38]) / 2 + [0, 2, 0],
                  p[48] + [-2, 0, 0], p[54] + [2, 0, 0]]) + [0, 0, 10]
    tri, bary, _ = C.closest_surface_points(REF.vertices, REF.faces, q)
    return ["glabella", "alare_r", "alare_l", "subnasale", "chin", "lid_r", "mouth_r",
            "mouth_l"], tri, bary


@pytest.fixture(scope="module")
def own_calibrated(tmp_path_factory):
    """3 clean synthetic scans annotated with own points only (CSV name,x,y,z), and
    `mfm calibrate` on them."""
    from data_synth import write_database

    root = tmp_path_factory.mktemp("own")
    write_database(str(root / "db"), 3, seed=11, profile="clean", progress=False)
    names, tri, bary = _scheme()
    os.makedirs(root / "ann")
    truth = {}
    for f in sorted(os.listdir(root / "db" / "truth")):
        d = np.load(root / "db" / "truth" / f)
        p = surface_points(d["reference_vertices"], REF.faces, tri, bary)
        truth[f[:-4]] = p
        (root / "ann" / f.replace(".npz", ".csv")).write_text("name,x,y,z\n" + "".join(
            f"{n},{x[0]},{x[1]},{x[2]}\n" for n, x in zip(names, p)))
    out = root / "ref.npz"
    r = CliRunner().invoke(cli, ["calibrate", "--scans", str(root / "db" / "scans" / "*.ply"),
                                 "--annotations", str(root / "ann"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    return root, out, r.output, names, surface_points(REF.vertices, REF.faces, tri, bary), truth


def test_mfm_calibrate_stores_own_points_with_names_and_loo_per_point(own_calibrated):
    root, out, output, names, want, _ = own_calibrated
    cal = read_reference(str(out))
    got_names, tri, bary = user_landmarks(cal)
    assert list(got_names) == names
    assert np.array_equal(cal.landmark_points, REF.landmark_points)   # no 68 annotated
    err = np.linalg.norm(surface_points(REF.vertices, REF.faces, tri, bary) - want, axis=1)
    assert np.median(err) < 1.5 and err.max() < 4.0, err
    lines = {ln.split()[0]: ln.split() for ln in output.splitlines() if ln.split()}
    assert all(n in lines and lines[n][1] == "3" for n in names), output
    loo = np.array([float(lines[n][2]) for n in names])
    assert np.isfinite(loo).all() and np.median(loo) < 3.0, output
    assert (root / "ref.points.png").is_file()


def test_register_and_export_report_own_points_beside_the_68(own_calibrated, tmp_path):
    root, ref, _, names, _, truth = own_calibrated
    scan = sorted((root / "db" / "scans").glob("*.ply"))[0]
    res = CliRunner().invoke(cli, ["register", str(scan), "--out", str(tmp_path / "r"),
                                   "--reference", str(ref)])
    assert res.exit_code == 0, res.output
    p68, own = read_points(str(tmp_path / "r" / "landmarks.csv"), NAMES)
    assert np.isfinite(p68).all(1).sum() == 68 and list(own) == names
    e = np.linalg.norm(np.stack([own[n] for n in names]) - truth[scan.stem], axis=1)
    assert np.median(e) < 2.0, e
    d = np.load(tmp_path / "r" / "registration.npz")
    assert list(d["user_landmark_names"]) == names and d["user_landmarks"].shape == (len(names), 3)

    # mfm export: the same points, from a build's store with that reference
    store = tmp_path / "s.zarr"
    res = CliRunner().invoke(cli, ["build", "--scans", str(scan), "--store", str(store),
                                   "--reference", str(ref), "--scheduler", "synchronous",
                                   "--no-report", "-q"])
    assert res.exit_code == 0, res.output
    res = CliRunner().invoke(cli, ["export", "--store", str(store), "--what", "registered",
                                   "--out", str(tmp_path / "ex")])
    assert res.exit_code == 0, res.output
    x = np.load(tmp_path / "ex" / f"{scan.stem}.npz")
    assert list(x["user_landmark_names"]) == names
    assert np.allclose(x["user_landmarks"], d["user_landmarks"], atol=1e-6)
    p68x, ownx = read_points(str(tmp_path / "ex" / f"{scan.stem}.landmarks.csv"), NAMES)
    assert list(ownx) == names and np.isfinite(p68x).all(1).sum() == 68
