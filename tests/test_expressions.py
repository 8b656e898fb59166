"""Expressions (issue 28): the synthetic subjects x expressions truth (data_synth.expressions),
the expression model (stages.model.expression, pipeline.modelbuild._expression), the joint
identity + expression fit and transfer (stages.applications._expression), the CLI."""
import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import data_synth as ds
from data_synth import expressions as dx
from data_synth.face import N_REF, apply_pose, load_ict, neutral_face
from stages.geometry.procrustes import invert_similarity

MFM = str(Path(sys.executable).with_name("mfm"))
LM = load_ict()["landmarks"]


def _to_neutral_frame(scan, points):
    s, R, t = _pose_similarity(scan.truth["pose"])
    from stages.geometry.procrustes import apply_similarity

    return apply_similarity(points, *invert_similarity(s, R, t))


def _pose_similarity(pose):
    s = float(np.cbrt(np.linalg.det(pose[:3, :3])))
    return s, pose[:3, :3] / s, pose[:3, 3]


@pytest.fixture(scope="module")
def subject_scans():
    return {e: dx.make_expression_scan(3, 5, e) for e in ("neutral", "smile", "open")}


def test_subject_shares_identity_and_truth_neutral(subject_scans):
    n, sm, op = (subject_scans[k] for k in ("neutral", "smile", "open"))
    for s in (n, sm, op):
        assert np.array_equal(s.truth["identity"], dx.subject_identity(3, 5))
    assert not np.any(n.truth["expression"])
    # the neutral scan's truth neutral is its own reference vertices
    assert np.allclose(n.truth["neutral_vertices"], n.truth["reference_vertices"], atol=1e-9)
    # different poses, but in the neutral frame the smile minus the neutral is the blendshapes
    assert not np.allclose(sm.truth["pose"], n.truth["pose"])
    ict = load_ict()
    d = (_to_neutral_frame(sm, sm.truth["reference_vertices"])
         - _to_neutral_frame(sm, sm.truth["neutral_vertices"]))
    want = (sm.truth["expression"] @ ict["expression_modes"]).reshape(-1, 3)[:N_REF]
    assert np.abs(d - want).max() < 1e-6
    assert np.linalg.norm(d, axis=1).max() > 5.0          # a visible smile
    names = [str(x) for x in ict["expression_names"]]
    on = {names[i] for i in np.flatnonzero(sm.truth["expression"])}
    assert on == {"mouthSmile_L", "mouthSmile_R", "cheekSquint_L", "cheekSquint_R"}
    assert 0.5 <= float(sm.truth["intensity"]) <= 1.0
    # mouth open: inner lips 62-66 apart by 8-20 mm more than at rest
    f = neutral_face(dx.subject_identity(3, 5), op.truth["expression"])
    f0 = neutral_face(dx.subject_identity(3, 5))
    gap = np.linalg.norm(f[LM[66]] - f[LM[62]]) - np.linalg.norm(f0[LM[66]] - f0[LM[62]])
    assert 7.0 < gap <= 20.5
    # the truth's neutral surface is the posed neutral face
    assert np.allclose(op.truth["neutral_surface_vertices"],
                       apply_pose(op.truth["pose"], f0), atol=1e-9)


def test_make_scan_override_keeps_the_stream():
    a = ds.make_scan(11, "clean")
    b = ds.make_scan(11, "clean", identity=a.truth["identity"], expression=a.truth["expression"])
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_labels_checked():
    assert dx.check_labels("neutral, smile") == ("neutral", "smile")
    for bad in ("smile", "neutral,grin", "neutral,smile,smile"):
        with pytest.raises(ValueError):
            dx.check_labels(bad)


def test_cli_synth_subjects(tmp_path):
    out = tmp_path / "db"
    r = subprocess.run([MFM, "synth", str(out), "--subjects", "2", "--expressions",
                        "neutral,brows", "--no-progress", "--profile", "clean"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out / "metadata.csv")))
    assert [(x["scan_id"], x["subject"], x["expression"]) for x in rows] == [
        ("s0000_neutral", "s0000", "neutral"), ("s0000_brows", "s0000", "brows"),
        ("s0001_neutral", "s0001", "neutral"), ("s0001_brows", "s0001", "brows")]
    assert sorted(p.name for p in (out / "scans").iterdir()) == sorted(
        f"{x['scan_id']}.ply" for x in rows)
    t = ds.load_truth(out / "truth" / "s0001_brows.npz")
    assert t["neutral_vertices"].shape == (N_REF, 3) and str(t["label"]) == "brows"
    r = subprocess.run([MFM, "synth", str(tmp_path / "x"), "--subjects", "2", "--expressions",
                        "smile"], capture_output=True, text=True)
    assert r.returncode == 2 and "neutral" in r.stderr and len(r.stderr.strip().splitlines()) == 1
