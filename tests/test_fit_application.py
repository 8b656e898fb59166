"""The application model (issue 30 item 1): catalog ``model: application:`` makes ``mfm
build`` store a larger model of the same faces in ``model/application`` beside the c × K
descriptor, and ``mfm fit`` / ``mfm repair`` fit it; bad values are one line, exit 2.

The stage table is stubbed: each scan's registration is an ICT face (identity modes,
data generation only) so the build is seconds."""
import dataclasses
import json

import numpy as np
import pytest

from helpers import fake_adapters, ict_faces
from pipeline import build as B
from pipeline import stagetable as ST
from pipeline import store as st
from pipeline.catalog import load_catalog
from pipeline.cli import main
from pipeline.io import read_mesh, write_ply
from stages.model import pca

N_SCANS = 16


@pytest.fixture
def ict_table(monkeypatch, ict, ref):
    fakes = fake_adapters([])
    faces = ict_faces(ict, N_SCANS, seed=4)

    def cleanup(ctx, sid, path, inputs):
        return {"vertices": faces[int(sid[1:])], "faces": ref.faces}, {"n_vertices_read": 1}

    fakes["cleanup"] = cleanup
    rows = tuple(dataclasses.replace(s, run=fakes[s.name]) for s in ST.STAGES if s.name in fakes)
    monkeypatch.setattr(ST, "STAGES", rows)


def _catalog(tmp_path, application):
    scans = tmp_path / "scans"
    scans.mkdir(exist_ok=True)
    for i in range(N_SCANS):
        write_ply(scans / f"s{i:02d}.ply", np.eye(3) * (i + 1), np.array([[0, 1, 2]]))
    cat = tmp_path / "catalog.yaml"
    cat.write_text(
        f"database:\n  scans: '{scans}/*.ply'\nstore: '{tmp_path / 's.zarr'}'\n"
        f"scheduler: {{kind: synchronous}}\n"
        "model: {components: 2, rank: 16, qc: false, fill_rounds: 1, procrustes_rounds: 1"
        + (f", application: {application}" if application else "") + "}\n")
    return str(cat)


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    cap = capsys.readouterr()
    return exc.value.code, cap.out, cap.err


def _fit(capsys, scan, store, out, *extra):
    code, _, err = run(capsys, "fit", scan, "--model", store, "--out", out, *extra)
    assert code == 0, err
    return json.loads((out / "params.json").read_text()), read_mesh(out / "reconstruction.ply")[0]


def test_application_option_changes_the_stored_model_and_the_fit(tmp_path, ict_table, capsys):
    from data_synth import make_scan
    from pipeline.appmodel import load_application
    from pipeline.modelbuild import load_model

    store = str(tmp_path / "s.zarr")
    scan = make_scan(123, "clean")
    path = tmp_path / "scan.ply"
    write_ply(path, scan.vertices, scan.faces)
    truth = scan.truth["reference_vertices"]
    figures = {}
    for name, app in (("global", "{kind: global, components: 12}"),
                      ("regional", "{kind: regional, components: 3}"), ("none", "{kind: none}")):
        res = B.build(load_catalog(_catalog(tmp_path, app)), echo=lambda m: None, progress=False,
                      no_report=True)
        assert len(res.ok) == N_SCANS
        assert res.model["skipped"] == (name != "global")    # the descriptor is unchanged
        root = st.open_store(store, mode="r")
        model = load_model(store)
        assert model.n_components == 2 and model.n_regions == 5          # the descriptor
        got = load_application(store, model)
        if name == "none":
            assert got is None and "application" not in root["model"]
        else:
            a = root["model/application"].attrs
            assert a["kind"] == name and a["committed"] and a["n_used"] == N_SCANS
            assert got.model.n_regions == (1 if name == "global" else 5)
            assert got.components == (12 if name == "global" else 3)
            assert got.prior_cov.shape == (got.components * got.model.n_regions,) * 2
        doc, face = _fit(capsys, path, store, tmp_path / f"fit_{name}")
        assert np.array(doc["parameter_matrix"]).shape == (2, 5)         # the descriptor
        figures[name] = face
        if name == "none":
            assert doc["application_model"] is None
            continue
        am = doc["application_model"]
        W = np.array(am["parameter_matrix"])
        assert am["kind"] == name and W.shape == (got.components, got.model.n_regions)
        # the descriptor is the projection of the fitted face onto the descriptor model
        np.testing.assert_allclose(doc["parameter_matrix"],
                                   pca.project(model, pca.reconstruct(got.model, W)), atol=1e-6)
        assert np.median(np.linalg.norm(face - truth, axis=1)) < 5.0          # placed right
        d_only, f_only = _fit(capsys, path, store, tmp_path / f"d_{name}", "--descriptor-only")
        assert d_only["application_model"] is None
        assert np.sqrt(np.mean(np.sum((face - f_only) ** 2, 1))) > 0.05      # another fit
    assert np.sqrt(np.mean(np.sum((figures["global"] - figures["regional"]) ** 2, 1))) > 0.05
    # the descriptor-only fit of the stores is the same fit as kind: none
    np.testing.assert_allclose(f_only, figures["none"], atol=1e-3)
    code, _, err = run(capsys, "repair", path, "--model", store, "--out", tmp_path / "r.ply")
    assert code == 0, err


@pytest.mark.parametrize("app, words", [
    ("{kind: huge}", "model.application.kind must be one of global, regional, none"),
    ("{components: 0}", "model.application.components must be an integer >= 1"),
    ("{components: 40}", "must be <= model.rank (16)"),
    ("{role: fill}", "model.application.role must be one of application, pose"),
    ("{size: 3}", "model.application: unknown key(s) size"),
    ("global", "model.application must be a mapping"),
])
def test_bad_application_option_one_line_exit_2(tmp_path, capsys, app, words):
    code, _, err = run(capsys, "build", _catalog(tmp_path, app), "--no-report", "-q")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert words in err, err
