"""Annotation readers, landmark calibration and `mfm calibrate` (issue 14)."""
import json
import os

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.annotations import read_annotation, write_annotation_csv
from pipeline.cli import cli
from pipeline.reference import load_reference, read_reference, save_reference
from stages.template import calibrate as C
from stages.errors import InputError
from stages.template.reference import Reference, surface_points, with_surface_landmarks

REF = load_reference()
NAMES = [str(n) for n in REF.landmark_names]


def _points(seed=0):
    p = np.random.default_rng(seed).normal(size=(68, 3)) * 30
    p[[3, 40]] = np.nan
    return p


# ----------------------------------------------------------------------------- readers

def test_readers_agree_on_every_format(tmp_path):
    p = _points()
    have = np.isfinite(p).all(1)
    write_annotation_csv(tmp_path / "a.csv", p, NAMES)
    np.save(tmp_path / "a.npy", p)
    pts = [[float(v) for v in q] if h else None for q, h in zip(p, have)]
    (tmp_path / "a.ljson").write_text(json.dumps({"landmarks": {"points": pts}}))
    xml = "".join(f'<point x="{q[0]}" y="{q[1]}" z="{q[2]}" name="{NAMES[i]}" active="1"/>'
                  for i, q in enumerate(p) if have[i])
    xml += '<point x="1" y="2" z="3" name="jaw_03" active="0"/>'     # inactive: not annotated
    (tmp_path / "a.pp").write_text(f"<!DOCTYPE PickedPoints><PickedPoints>{xml}</PickedPoints>")
    for ext in (".csv", ".npy", ".ljson", ".pp"):
        got = read_annotation(str(tmp_path / f"a{ext}"), NAMES)
        assert np.array_equal(np.isfinite(got).all(1), have), ext
        assert np.allclose(got[have], p[have], atol=1e-5), ext
    cm = read_annotation(str(tmp_path / "a.csv"), NAMES, units="cm")
    assert np.allclose(cm[have], 10 * p[have], atol=1e-4)


@pytest.mark.parametrize("name, text, problem", [
    ("a.txt", "1,2,3", "unknown annotation format"),
    ("a.ljson", json.dumps({"landmarks": {"points": [[0, 0, 0]] * 67}}), "67 points, expected 68"),
    ("a.csv", "index,name,x,y,z\n5,jaw_05,1,nan,3\n", "NaN or infinite"),
    ("a.csv", "index,name,x,y,z\n5,nose_tip,1,2,3\n", "index 5 is jaw_05"),
    ("a.csv", "x,y,z\n1,2,3\n", "expected a header"),
    ("a.csv", "index,name,x,y,z\n", "no landmark is annotated"),
    ("a.pp", '<PickedPoints><point x="1" y="2" z="3" name="tip"/></PickedPoints>',
     "unknown landmark name 'tip'"),
    ("a.pp", "<PickedPoints><point", "not a MeshLab PickedPoints file"),
])
def test_bad_annotation_files_name_the_file_and_problem(tmp_path, name, text, problem):
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(InputError, match=problem) as e:
        read_annotation(str(f), NAMES)
    assert str(f) in str(e.value)


def test_bad_npy_shape(tmp_path):
    np.save(tmp_path / "a.npy", np.zeros((68, 2)))
    with pytest.raises(InputError, match=r"shape \(68, 2\)"):
        read_annotation(str(tmp_path / "a.npy"), NAMES)


# ----------------------------------------------------------------------------- calibration

def _convention(seed=3, shift=2.5):
    """Every landmark moved ``shift`` mm along the reference surface."""
    rng = np.random.default_rng(seed)
    n = REF.normals[REF.landmarks]
    u = rng.normal(size=(68, 3))
    u -= (u * n).sum(1, keepdims=True) * n
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return C.closest_surface_points(REF.vertices, REF.faces, REF.landmark_points + shift * u)[:2]


def _posed(seed):
    """The reference under a random similarity (a perfectly registered 'scan')."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    return rng.uniform(0.9, 1.1) * REF.vertices @ q.T + rng.normal(size=3) * 100


def test_calibration_recovers_a_convention_exactly_and_robustly():
    tri_c, bary_c = _convention()
    want = surface_points(REF.vertices, REF.faces, tri_c, bary_c)
    T, B = [], []
    for s in range(6):
        reg = _posed(s)
        ann = surface_points(reg, REF.faces, tri_c, bary_c)
        if s == 5:                          # one scan annotated badly: 15 mm off
            ann = ann + 15.0
        t, b, d = C.carry_to_reference(reg, np.ones(len(reg), bool), REF.faces, ann,
                                       max_distance=np.inf)
        T.append(t)
        B.append(b)
    tri, bary, count, spread = C.calibrate_landmarks(REF.vertices, REF.faces, np.stack(T),
                                                     np.stack(B))
    assert (count == 6).all()
    got = with_surface_landmarks(REF, tri, bary).landmark_points
    err = np.linalg.norm(got - want, axis=1)
    # the 5 exact scans outvote the bad one (its carried place is a different surface point)
    assert np.median(err) < 0.05 and err.max() < 1.0, (np.median(err), err.max())
    assert np.median(np.linalg.norm(REF.landmark_points - want, axis=1)) > 2.0


def test_reference_with_surface_landmarks_round_trips(tmp_path):
    tri, bary = _convention()
    cal = with_surface_landmarks(REF, tri, bary)
    assert np.allclose(cal.landmark_points, surface_points(REF.vertices, REF.faces, tri, bary))
    # the anchor vertex is a corner of the landmark's triangle
    assert all(v in REF.faces[t] for v, t in zip(cal.landmarks, tri))
    save_reference(tmp_path / "ref.npz", cal, note="test")
    back = read_reference(str(tmp_path / "ref.npz"))
    assert np.array_equal(back.landmark_points, cal.landmark_points)
    assert set(back.extras) == set(REF.extras)
    with pytest.raises(InputError, match="not an mfm reference"):
        np.savez(tmp_path / "bad.npz", vertices=REF.vertices)
        read_reference(str(tmp_path / "bad.npz"))


# ----------------------------------------------------------------------------- the command

@pytest.fixture(scope="module")
def annotated(tmp_path_factory):
    """3 clean synthetic scans with annotations in a shifted convention."""
    from data_synth import write_database

    root = tmp_path_factory.mktemp("cal")
    write_database(str(root / "db"), 3, seed=11, profile="clean", progress=False)
    tri_c, bary_c = _convention(seed=5)
    os.makedirs(root / "ann")
    for f in sorted(os.listdir(root / "db" / "truth")):
        d = np.load(root / "db" / "truth" / f)
        p = surface_points(d["reference_vertices"], REF.faces, tri_c, bary_c)
        write_annotation_csv(root / "ann" / f.replace(".npz", ".csv"), p, NAMES)
    return root, surface_points(REF.vertices, REF.faces, tri_c, bary_c)


@pytest.fixture(scope="module")
def calibrated(annotated):
    """`mfm calibrate` run once on the annotated scans: (root, REF.npz, its output)."""
    root, _ = annotated
    out = root / "ref.npz"
    r = CliRunner().invoke(cli, ["calibrate", "--scans", str(root / "db" / "scans" / "*.ply"),
                                 "--annotations", str(root / "ann"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    return root, out, r.output


def test_mfm_calibrate_moves_landmarks_towards_the_annotators(annotated, calibrated):
    _, want = annotated
    root, out, output = calibrated
    assert "inner51" in output and (root / "ref.png").is_file()
    cal = read_reference(str(out))
    before = np.linalg.norm(REF.landmark_points - want, axis=1)
    after = np.linalg.norm(cal.landmark_points - want, axis=1)
    assert np.median(after[17:]) < 0.5 * np.median(before[17:]), (np.median(after[17:]),
                                                                  np.median(before[17:]))


def test_mfm_calibrate_names_an_annotation_in_another_unit(annotated, tmp_path):
    from pipeline.cli import main

    root, _ = annotated
    ann = tmp_path / "ann"
    os.makedirs(ann)
    for f in os.listdir(root / "ann"):          # the same points written in cm
        p = read_annotation(str(root / "ann" / f), NAMES)
        write_annotation_csv(ann / f, p / 10.0, NAMES)
    with pytest.raises(SystemExit) as e:
        main(["calibrate", "--scans", str(root / "db" / "scans"), "--annotations", str(ann),
              "--out", str(tmp_path / "r.npz")])
    assert e.value.code == 2


def test_mfm_register_with_the_calibrated_reference(calibrated, tmp_path):
    """`mfm register --reference REF.npz` puts its landmarks where the annotators did."""
    root, ref, _ = calibrated
    scan = sorted((root / "db" / "scans").glob("*.ply"))[0]
    ann = read_annotation(str(root / "ann" / (scan.stem + ".csv")), NAMES)
    errs = {}
    for name, r in (("builtin", "builtin"), ("calibrated", str(ref))):
        out = tmp_path / name
        res = CliRunner().invoke(cli, ["register", str(scan), "--out", str(out),
                                               "--reference", r])
        assert res.exit_code == 0, res.output
        got = read_annotation(str(out / "landmarks.csv"), NAMES)
        errs[name] = np.median(np.linalg.norm(got - ann, axis=1)[17:])
    assert errs["calibrated"] < 0.7 * errs["builtin"], errs


def test_build_with_a_calibrated_reference_reruns_landmarks_onwards(calibrated, tmp_path):
    """`reference: REF.npz` in the catalog: recorded in the store, and a change of
    reference reruns landmarks, warp and resample, not cleanup."""
    from pipeline import store as st
    from pipeline.build import build
    from pipeline.catalog import load_catalog

    root, ref, _ = calibrated
    scan = sorted((root / "db" / "scans").glob("*.ply"))[0]
    store = tmp_path / "s.zarr"
    cat = tmp_path / "catalog.yaml"

    def run(reference):
        cat.write_text(f"database: {{scans: '{scan}'}}\nstore: '{store}'\nreference: {reference}\n"
                       "scheduler: {kind: synchronous}\n")
        return build(load_catalog(str(cat)), echo=lambda m: None, progress=False, model=False,
                     no_report=True)

    first = run("builtin")
    assert first.ok == [scan.stem]
    again = run(str(ref))
    assert dict(again.executed) == {"landmarks": 1, "warp": 1, "resample": 1, "colour": 1}, \
        again.executed
    attrs = st.open_store(str(store), mode="r").attrs
    assert attrs["reference"] == str(ref) and len(attrs["reference_hash"]) > 16
    assert sum(run(str(ref)).executed.values()) == 0          # nothing changed: nothing reruns


def test_catalog_takes_a_reference_of_another_topology(tmp_path):
    """An own template (another topology) is taken; a missing or malformed file is
    one clear error (the build with an own template: tests/test_reference.py)."""
    from pipeline.catalog import load_catalog

    small = with_surface_landmarks(REF, *_convention())
    other = Reference(vertices=small.vertices[:100], faces=small.faces[:10],
                      normals=small.normals[:100], landmarks=np.zeros(68, np.int64),
                      landmark_names=small.landmark_names)
    save_reference(tmp_path / "other.npz", other)
    cat = tmp_path / "catalog.yaml"
    cat.write_text("database: {scans: 'x/*.ply'}\nreference: other.npz\n")
    assert load_catalog(str(cat))["reference"] == str(tmp_path / "other.npz")
    cat.write_text("database: {scans: 'x/*.ply'}\nreference: missing.npz\n")
    with pytest.raises(InputError, match="no such file"):
        load_catalog(str(cat))
    np.savez(tmp_path / "bad.npz", vertices=REF.vertices)
    cat.write_text("database: {scans: 'x/*.ply'}\nreference: bad.npz\n")
    with pytest.raises(InputError, match="not an mfm reference"):
        load_catalog(str(cat))
