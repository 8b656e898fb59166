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


# ---------------------------------------------------------------------------
# the expression model (pure, and in the store)

from stages.geometry.procrustes import apply_similarity, similarity_procrustes  # noqa: E402


def _random_pose(rng):
    from stages.geometry.icp import rotation_from_vector

    return (float(rng.uniform(0.9, 1.1)), rotation_from_vector(rng.normal(0, 0.3, 3)),
            rng.uniform(-200, 200, 3))


def _subjects(n, labels, seed=0):
    """Per subject and label: (posed face (6706, 3), true offset in the ICT frame, label)."""
    ict = load_ict()
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        w = rng.standard_normal(100)
        base = neutral_face(w)[:N_REF]
        row = {}
        for lab in labels:
            e, _ = dx.expression_weights(lab, rng)
            d = (e @ ict["expression_modes"]).reshape(-1, 3)[:N_REF]
            row[lab] = (apply_similarity(base + d, *_random_pose(rng)), d, base)
        out.append(row)
    return out


@pytest.fixture(scope="module")
def builtin_ref():
    from pipeline.reference import builtin_reference

    return builtin_reference()


def _offsets(subjects, ref, labels):
    from stages.model import expression as EX
    from stages.template.regions import regions_from_reference

    stable = EX.stable_candidates(regions_from_reference(ref))
    V = len(ref.vertices)
    D, T, L = [], [], []
    for row in subjects:
        n = row["neutral"][0]
        for lab in labels:
            x, d, base = row[lab]
            off, valid = EX.expression_offset(n, np.ones(V, bool), x, np.ones(V, bool),
                                              ref.vertices, stable)
            assert valid.all()
            # the true offset in the model frame: the linear part of ICT frame -> aligned neutral
            n_al = apply_similarity(n, *similarity_procrustes(n, ref.vertices))
            s, R, _ = similarity_procrustes(base, n_al)
            D.append(off)
            T.append(s * d @ R.T)
            L.append(lab)
    return np.stack(D), np.stack(T), L, stable


def test_offsets_aligned_on_what_does_not_move(builtin_ref):
    labels = ("smile", "open", "brows", "closed")
    D, T, L, stable = _offsets(_subjects(3, ("neutral",) + labels, seed=1), builtin_ref, labels)
    from stages.template.regions import regions_from_reference

    regs = regions_from_reference(builtin_ref)
    assert stable.sum() > 0.5 * len(stable) and not stable[regs.labels == 2].any()
    for lab in labels:
        k = [i for i, x in enumerate(L) if x == lab]
        err = np.sqrt(np.mean(np.sum((D[k] - T[k]) ** 2, axis=2)))
        size = np.sqrt(np.mean(np.sum(T[k] ** 2, axis=2)))
        # the offset is recovered to a fraction of its size (aligning on every vertex: 0.4-1.2 x)
        assert err < 0.7 and err < 0.35 * size, (lab, err, size)


def test_expression_model_pca_about_zero_and_named_means(builtin_ref):
    from stages.model import expression as EX

    labels = ("smile", "open", "brows")
    D, T, L, stable = _offsets(_subjects(8, ("neutral",) + labels, seed=2), builtin_ref, labels)
    n = len(D)
    valid = np.ones(D.shape[:2], bool)
    m = EX.build_from_offsets(D, valid, L, labels, stable, n_components=n, rank=64, chunk=5)
    # uncentred PCA: the variances add up to the mean squared norm of the offsets
    assert np.isclose(m.variances.sum(), np.sum(D ** 2) / n, rtol=1e-6)
    assert np.allclose(m.components.T @ m.components, np.eye(m.n_components), atol=1e-8)
    for lab in labels:
        k = [i for i, x in enumerate(L) if x == lab]
        assert np.allclose(m.label_offset(lab), D[k].mean(0))
    # 8 components of 16 training offsets reconstruct 8 held-out subjects' offsets well
    m8 = EX.build_from_offsets(D, valid, L, labels, stable, n_components=8)
    H, TH, _, _ = _offsets(_subjects(4, ("neutral",) + labels, seed=3), builtin_ref, labels)
    E = m8.components
    for h in H:
        r = h.reshape(-1) - E @ (E.T @ h.reshape(-1))
        assert np.linalg.norm(r) < 0.25 * np.linalg.norm(h)
    # a missing part of an offset is filled from the model
    miss = np.zeros(len(stable), bool)
    miss[np.linalg.norm(H[0], axis=1) > np.percentile(np.linalg.norm(H[0], axis=1), 90)] = True
    F = EX.fill_offsets(m8, H[:1] * np.where(miss[:, None], 0.0, 1.0), ~miss[None])
    assert np.sqrt(np.mean(np.sum((F[0] - H[0])[miss] ** 2, 1))) < \
        0.35 * np.sqrt(np.mean(np.sum(H[0][miss] ** 2, 1)))


def _expression_store(tmp_path, subjects, labels, name="e.zarr"):
    from pipeline.metadata import Metadata
    from pipeline.store import open_store, write_stage

    rng = np.random.default_rng(4)
    root = open_store(str(tmp_path / name), mode="w")
    md = Metadata()
    ids = []
    for i, row in enumerate(subjects):
        for lab in ("neutral",) + labels:
            sid = f"p{i:02d}_{lab}"
            valid = rng.random(N_REF) > 0.03
            write_stage(root, sid, "resample", {"registered": row[lab][0], "valid": valid},
                        {"version": "test"}, fingerprint=f"fp-{sid}")
            md.rows[sid] = {"subject": f"p{i:02d}", "expression": lab}
            ids.append(sid)
    return root, ids, md


def test_store_expression_model_built_skipped_and_loaded(tmp_path, builtin_ref):
    from pipeline.metadata import Metadata
    from pipeline.modelbuild._expression import (build_expression_model, expression_pairs,
                                                 load_expression_model)

    labels = ("smile", "open")
    subs = _subjects(5, ("neutral",) + labels, seed=5)
    root, ids, md = _expression_store(tmp_path, subs, labels)
    md.rows["p04_neutral"]["expression"] = "sad"          # subject p04 has no neutral now
    pairs = expression_pairs(md, ids)
    assert len(pairs) == 4 * 2 + 0 and all(p[0].endswith("_neutral") for p in pairs)
    assert not any(p[3] == "p04" for p in pairs)
    out = build_expression_model(root, {}, md, ids, reference=builtin_ref)
    assert not out["skipped"] and out["n_pairs"] == 8 and out["labels"] == ["open", "smile"]
    again = build_expression_model(root, {}, md, ids, reference=builtin_ref)
    assert again["skipped"] and again["fingerprint"] == out["fingerprint"]
    m = load_expression_model(root)
    assert m.labels == ("open", "smile") and m.n_components == 8 and m.n_vertices == N_REF
    # the named mean offset is the mean true smile of the four subjects (model frame)
    _, T, L, _ = _offsets(subs[:4], builtin_ref, ("smile",))
    err = np.sqrt(np.mean(np.sum((m.label_offset("smile") - T.mean(0)) ** 2, 1)))
    assert err < 0.4 * np.sqrt(np.mean(np.sum(T.mean(0) ** 2, 1)))
    # the identity model is untouched by it: model/ holds no committed identity model
    from pipeline.modelbuild import model_info

    assert model_info(root) is None
    # no metadata -> no expression model (the old one is not used any more)
    gone = build_expression_model(root, {}, Metadata(), ids, reference=builtin_ref)
    assert gone["fingerprint"] is None and "0 expression scan" in gone["reason"]
    assert load_expression_model(root) is None


# ---------------------------------------------------------------------------
# fitting identity + expression, transfer (pure), and the CLI on a store with both models


@pytest.fixture(scope="module")
def models(builtin_ref):
    """(identity model of 30 neutral faces, expression model of 20 subjects' offsets,
    held-out subjects, their offsets in the model frame)."""
    from pipeline import modelbuild as mb
    from stages.model import expression as EX
    from stages.template.regions import regions_from_reference

    labels = ("smile", "open", "brows")
    train = _subjects(30, ("neutral",) + labels, seed=6)
    res = mb.build_from_arrays(np.stack([r["neutral"][0] for r in train]), None,
                               regions_from_reference(builtin_ref), builtin_ref,
                               {"chunk": 30, "fill_rounds": 1, "qc": False})
    res["train_neutral"] = np.stack([r["neutral"][0] for r in train])
    D, _, L, stable = _offsets(train[:20], builtin_ref, labels)
    expr = EX.build_from_offsets(D, np.ones(D.shape[:2], bool), L, labels, stable, 10)
    return res, expr, _subjects(3, ("neutral",) + labels, seed=7)


def _rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def test_joint_fit_gives_the_neutral_face(models):
    from stages import applications as A

    res, expr, held = models
    model = res["model"]
    for row in held:
        for lab in ("smile", "open", "brows"):
            x = row[lab][0]
            # the true neutral in x's frame: the expression removed, same pose
            s, R, t = similarity_procrustes(row[lab][2] + row[lab][1], x)
            truth_neutral = apply_similarity(row[lab][2], s, R, t)
            j = A.fit_expression(model, expr, x)
            ident = A.fit(model, x)
            e_joint = _rms(j.neutral, truth_neutral)
            e_ident = _rms(ident.reconstruction, truth_neutral)
            # the floor: the identity model's own error on the true neutral (1.2-1.9 mm)
            floor = _rms(A.fit(model, truth_neutral).reconstruction, truth_neutral)
            # the joint fit removes most of what the expression adds to the identity-only fit
            # (measured 0.0-0.36 of it; 1.1-5.8 mm added by the expression)
            assert e_joint - floor < 0.5 * (e_ident - floor), (lab, e_joint, e_ident, floor)
            assert e_joint < e_ident and _rms(j.face, x) < _rms(ident.reconstruction, x)
            if lab == "smile":
                assert e_joint < 0.6 * e_ident


def test_transfer_of_a_named_and_a_fitted_expression(models):
    from stages import applications as A

    res, expr, held = models
    model = res["model"]
    for i, row in enumerate(held):
        neutral = row["neutral"][0]
        s, R, t = similarity_procrustes(row["neutral"][2], neutral)
        for lab in ("smile", "open"):
            true_x = apply_similarity(row[lab][2] + row[lab][1], s, R, t)   # in neutral's pose
            got = A.apply_offset(neutral, expr.label_offset(lab), model.mean_face())
            # a label's mean at the mean intensity: near a subject's own expression drawn at
            # any intensity of the label's range (smile 0.5-1, mouth open 8-20 mm)
            assert _rms(got, true_x) < (0.5 if lab == "smile" else 0.8) * _rms(neutral, true_x), lab
        # the smile of another subject's scan, transferred by the joint fit
        other = held[(i + 1) % len(held)]["smile"][0]
        moved, f = A.transfer(model, expr, other, neutral)
        true_x = apply_similarity(row["smile"][2] + row["smile"][1], s, R, t)
        assert _rms(moved, true_x) < 0.6 * _rms(neutral, true_x)
    with pytest.raises(Exception, match="template"):
        A.apply_offset(neutral[:100], expr.label_offset("smile"), model.mean_face())


def _run(capsys, *args):
    from pipeline.cli import main

    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    cap = capsys.readouterr()
    return exc.value.code, cap.out, cap.err


@pytest.fixture(scope="module")
def both_store(models, tmp_path_factory):
    """A store with the identity model, the expression model and a registered smile scan
    of a held-out subject (``h1_smile``)."""
    from pipeline import modelbuild as mb
    from pipeline.modelbuild._expression import ExpressionModelParams, write_expression_model
    from pipeline.store import open_store, write_stage

    res, expr, held = models
    path = str(tmp_path_factory.mktemp("expr") / "mfm.zarr")
    root = open_store(path, mode="w")
    mb.write_model(root, res, "test")
    write_expression_model(root, expr, [("n", "x", "smile", "p")], ExpressionModelParams(), "t")
    write_stage(root, "h1_smile", "resample", {"registered": held[1]["smile"][0],
                                               "valid": np.ones(N_REF, bool)},
                {"version": "test"}, fingerprint="fp-h1")
    return path


def test_cli_animate_learned_and_from(both_store, models, tmp_path, capsys):
    from pipeline.io import read_mesh, write_ply

    res, expr, held = models
    row = held[0]
    neutral = row["neutral"][0]
    face = tmp_path / "face.ply"
    write_ply(str(face), neutral, res["model"].faces)
    s, R, t = similarity_procrustes(row["neutral"][2], neutral)
    true_smile = apply_similarity(row["smile"][2] + row["smile"][1], s, R, t)
    code, out, err = _run(capsys, "animate", face, "--model", both_store, "--expression",
                          "smile=1", "--out", tmp_path / "a.ply")
    assert code in (0, None), err
    got, _ = read_mesh(str(tmp_path / "a.ply"))
    assert _rms(got, true_smile) < 0.5 * _rms(neutral, true_smile)
    # the smile of another subject's registered scan in the store
    code, out, err = _run(capsys, "animate", face, "--model", both_store, "--from", "h1_smile",
                          "--out", tmp_path / "b.ply", "--strip", tmp_path / "b.png")
    assert code in (0, None), err
    got, _ = read_mesh(str(tmp_path / "b.ply"))
    assert _rms(got, true_smile) < 0.6 * _rms(neutral, true_smile)
    assert (tmp_path / "b.png").stat().st_size > 1000
    code, out, _ = _run(capsys, "animate", "--model", both_store, "--list")
    assert code in (0, None) and "brows (" in out and "smile (" in out
    for bad, msg in ((["--expression", "grin=1"], "unknown expression"),
                     (["--expression", "smile=9"], "outside"),
                     (["--from", "nosuchscan"], "neither a file")):
        code, out, err = _run(capsys, "animate", face, "--model", both_store, *bad, "--out",
                              tmp_path / "c.ply")
        assert code == 2 and msg in err and len(err.strip().splitlines()) == 1, err


def test_cli_fit_writes_the_neutral_face(both_store, tmp_path, capsys):
    import json

    from pipeline.io import read_mesh, write_ply

    sc = dx.make_expression_scan(4, 1, "open", "clean")
    path = tmp_path / "open.ply"
    write_ply(str(path), sc.vertices, sc.faces)
    code, out, err = _run(capsys, "fit", path, "--model", both_store, "--out", tmp_path / "f")
    assert code in (0, None), err
    neutral, _ = read_mesh(str(tmp_path / "f" / "neutral.ply"))
    recon, _ = read_mesh(str(tmp_path / "f" / "reconstruction.ply"))
    tn, tx = sc.truth["neutral_vertices"], sc.truth["reference_vertices"]
    # the reconstruction has the open mouth, the neutral face does not
    assert _rms(recon, tx) < _rms(recon, tn) and _rms(neutral, tn) < _rms(neutral, tx)
    doc = json.load(open(tmp_path / "f" / "params.json"))
    assert doc["expression"]["offset_rms_mm"] > 1.0 and len(doc["parameter_matrix"]) == 5
    code, out, err = _run(capsys, "fit", path, "--model", both_store, "--out", tmp_path / "g",
                          "--no-expression")
    assert code in (0, None) and not (tmp_path / "g" / "neutral.ply").exists()


@pytest.fixture(scope="module")
def app_store(models, builtin_ref, tmp_path_factory):
    """A store with the identity, expression and application models: the application
    model (global, 29 components) built by ``mfm build``'s code from the 30 training
    neutral faces written as their registrations."""
    from pipeline import modelbuild as mb
    from pipeline.modelbuild._application import build_application_model
    from pipeline.modelbuild._expression import ExpressionModelParams, write_expression_model
    from pipeline.store import open_store, write_stage
    from stages.template.regions import regions_from_reference

    res, expr, _ = models
    path = str(tmp_path_factory.mktemp("expr_app") / "mfm.zarr")
    root = open_store(path, mode="w")
    ids = [f"t{i:02d}" for i in range(len(res["train_neutral"]))]
    for sid, face in zip(ids, res["train_neutral"]):
        write_stage(root, sid, "resample", {"registered": face, "valid": np.ones(N_REF, bool)},
                    {"version": "test"}, fingerprint=f"fp-{sid}")
    mb.write_model(root, dict(res, used=ids), "test")
    write_expression_model(root, expr, [("n", "x", "smile", "p")], ExpressionModelParams(), "t")
    out = build_application_model(root, {}, ids, res["model"], regions_from_reference(builtin_ref),
                                  builtin_ref)
    assert out["kind"] == "global" and out["components"] == 29
    return path


def test_cli_fit_joint_with_the_application_model(app_store, tmp_path, capsys):
    """The joint fit takes the store's application model as its identity part: its
    parameters in params.json, the descriptor the projection of the neutral face; the
    neutral face is the identity part (no open mouth)."""
    import json

    from pipeline.io import read_mesh, write_ply

    sc = dx.make_expression_scan(4, 1, "open", "clean")
    path = tmp_path / "open.ply"
    write_ply(str(path), sc.vertices, sc.faces)
    tn, tx = sc.truth["neutral_vertices"], sc.truth["reference_vertices"]
    err = {}
    for name, extra in (("app", []), ("descriptor", ["--descriptor-only"])):
        code, out, e = _run(capsys, "fit", path, "--model", app_store, "--out", tmp_path / name,
                            *extra)
        assert code in (0, None), e
        doc = json.load(open(tmp_path / name / "params.json"))
        neutral, _ = read_mesh(str(tmp_path / name / "neutral.ply"))
        recon, _ = read_mesh(str(tmp_path / name / "reconstruction.ply"))
        assert _rms(recon, tx) < _rms(recon, tn) and _rms(neutral, tn) < _rms(neutral, tx)
        assert doc["expression"]["offset_rms_mm"] > 1.0 and len(doc["parameter_matrix"]) == 5
        err[name] = (_rms(neutral, tn), _rms(recon, tx), doc)
    app = err["app"][2]["application_model"]
    assert err["descriptor"][2]["application_model"] is None
    assert app["kind"] == "global" and np.shape(app["parameter_matrix"]) == (29, 1)
    # the descriptor is the projection of the identity part (the neutral face, model frame)
    from pipeline.appcli import load_model
    from pipeline.appmodel import load_application
    from stages.model import pca

    model = load_model(app_store)
    am = load_application(app_store, model).model
    W = pca.project(model, pca.reconstruct(am, np.asarray(app["parameter_matrix"])))
    assert np.allclose(W, err["app"][2]["parameter_matrix"], atol=1e-6)
    assert not np.allclose(W, err["descriptor"][2]["parameter_matrix"], atol=1e-2)


def test_cli_export_writes_the_expression_model(both_store, models, tmp_path, capsys):
    """`mfm export --what model` on a store with an expression model: its arrays round
    trip, and expression_smile.ply is the mean face moved by the smile's mean offset."""
    from pipeline.io import read_mesh
    from pipeline.modelbuild._expression import load_expression_model

    code, out, err = _run(capsys, "export", "--store", both_store, "--what", "model",
                          "--out", tmp_path / "m")
    assert code in (0, None), err
    em = load_expression_model(both_store)
    d = np.load(tmp_path / "m" / "expression_model.npz")
    np.testing.assert_array_equal(d["components"], em.components)
    assert tuple(d["labels"]) == em.labels
    mean, _ = read_mesh(str(tmp_path / "m" / "mean.ply"))
    smile, _ = read_mesh(str(tmp_path / "m" / "expression_smile.ply"))
    np.testing.assert_allclose(smile - mean, em.label_offset("smile"), atol=1e-3)
    assert np.abs(em.label_offset("smile")).max() > 1.0
    assert (tmp_path / "m" / "expression_pc1_plus3sd.ply").exists()
