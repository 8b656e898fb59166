"""An own template (issue 14, item 4): `mfm reference` prepares it, and a build on it
registers, models, reports, fits and repairs on its topology.

The own template is the built-in reference decimated to ~4,000 vertices in a random
vertex order, its landmarks given as positions (benchmarks/template.py makes it)."""
import importlib.util
import json
import os

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import cli, main
from pipeline.reference import builtin_reference, read_reference, store_reference
from stages.template.calibrate import closest_surface_points
from stages.template.reference import prepare_reference, surface_points
from stages.template.regions import regions_from_reference

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REF = builtin_reference()


def _bench():
    spec = importlib.util.spec_from_file_location(
        "bench_template", os.path.join(REPO, "benchmarks", "template.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def own(tmp_path_factory):
    """(folder, mesh path, landmarks path, REF.npz path, `mfm reference` output)."""
    d = tmp_path_factory.mktemp("own")
    mesh, lms, _ = _bench().own_template(str(d), 4000, seed=1)
    out = d / "own.npz"
    r = CliRunner().invoke(cli, ["reference", "--mesh", mesh, "--landmarks", lms,
                                 "--out", str(out)])
    assert r.exit_code == 0, r.output
    return d, mesh, lms, out, r.output


def _on_builtin(vertices):
    """Each point as (triangle, barycentric) of the built-in reference surface."""
    tri, bary, dist = closest_surface_points(REF.vertices, REF.faces, vertices)
    return tri, bary, dist


def test_prepared_template_matches_the_builtin_one(own):
    _, _, _, out, output = own
    ref = read_reference(str(out))
    assert 3500 < len(ref.vertices) < 4500 and "up to date" not in output
    # landmarks: on its surface, where they were given (the built-in positions)
    np.testing.assert_allclose(ref.landmark_points, REF.landmark_points, atol=0.3)
    assert ref.landmark_triangles is not None and ref.landmarks.shape == (68,)
    # normals out of the face: as the built-in's at the same places
    tri, bary, dist = _on_builtin(ref.vertices)
    assert np.median(dist) < 0.3
    n_builtin = surface_points(REF.normals, REF.faces, tri, bary)
    assert np.median(np.sum(ref.normals * n_builtin, axis=1)) > 0.95
    # the regions: the built-in's label at the same place for most vertices
    mine, builtin = regions_from_reference(ref), regions_from_reference(REF)
    np.testing.assert_allclose(mine.weights.sum(axis=1), 1.0, atol=1e-6)
    near = REF.faces[tri, np.argmax(bary, axis=1)]
    assert mine.names == builtin.names
    assert np.mean(mine.labels == builtin.labels[near]) > 0.9


def test_flipped_winding_gives_normals_out_of_the_face():
    a, info_a = prepare_reference(REF.vertices, REF.faces, REF.landmark_points,
                                  REF.landmark_names)
    b, info_b = prepare_reference(REF.vertices, REF.faces[:, ::-1], REF.landmark_points,
                                  REF.landmark_names)
    assert not info_a["flipped"] and info_b["flipped"]
    for r in (a, b):
        assert np.median(np.sum(r.normals * REF.normals, axis=1)) > 0.99
    np.testing.assert_array_equal(a.faces, REF.faces)


def test_mfm_reference_is_cached_by_content(own, tmp_path):
    d, mesh, lms, out, _ = own
    mtime = os.path.getmtime(out)
    r = CliRunner().invoke(cli, ["reference", "--mesh", mesh, "--landmarks", lms,
                                 "--out", str(out)])
    assert r.exit_code == 0 and "up to date" in r.output and os.path.getmtime(out) == mtime
    from pipeline.annotations import write_annotation_csv

    moved = tmp_path / "moved.csv"      # other landmarks: rebuilt
    p = REF.landmark_points.copy()
    p[30] += [0.0, 0.5, 0.0]
    write_annotation_csv(moved, p, REF.landmark_names)
    r = CliRunner().invoke(cli, ["reference", "--mesh", mesh, "--landmarks", str(moved),
                                 "--out", str(tmp_path / "o.npz")])
    assert r.exit_code == 0 and "up to date" not in r.output, r.output


def test_mfm_reference_bad_input_is_one_line_exit_2(own, tmp_path, capsys):
    from pipeline.annotations import write_annotation_csv
    from pipeline.io import write_ply

    d, mesh, lms, _, _ = own
    cloud = tmp_path / "cloud.ply"
    write_ply(cloud, REF.vertices)
    loose = tmp_path / "loose.ply"
    write_ply(loose, np.vstack([REF.vertices, [[0.0, 0.0, 500.0]]]), REF.faces)
    cm = tmp_path / "cm.csv"
    write_annotation_csv(cm, REF.landmark_points / 10.0, REF.landmark_names)
    part = tmp_path / "part.csv"
    p = REF.landmark_points.copy()
    p[40] = np.nan
    write_annotation_csv(part, p, REF.landmark_names)
    (tmp_path / "x.txt").write_text("1 2 3\n")
    few = tmp_path / "few.npy"
    np.save(few, REF.landmark_points[:60])
    cases = {"no such file": (str(tmp_path / "none.ply"), lms),
             "no triangles": (str(cloud), lms),
             "in no triangle": (str(loose), lms),
             "wrong file or units": (mesh, str(cm)),
             "needs all 68": (mesh, str(part)),
             "68": (mesh, str(few)),
             "unknown annotation format": (mesh, str(tmp_path / "x.txt"))}
    for what, (m, lm) in cases.items():
        with pytest.raises(SystemExit) as e:
            main(["reference", "--mesh", m, "--landmarks", lm, "--out", str(tmp_path / "r.npz")])
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and len(err.splitlines()) == 1 and what in err, (what, err)
    assert not (tmp_path / "r.npz").exists()


# ----------------------------------------------------------------------------- end to end

N_SCANS = 4


@pytest.fixture(scope="module")
def built(own, tmp_path_factory):
    """A build (registration, QC, model, report) of 4 clean scans on the own template."""
    from data_synth import make_scan
    from pipeline.build import build
    from pipeline.catalog import load_catalog
    from pipeline.io import write_ply

    _, _, _, ref_path, _ = own
    d = tmp_path_factory.mktemp("ownbuild")
    os.makedirs(d / "scans")
    truth = {}
    for i in range(N_SCANS):
        s = make_scan(i, "clean")
        write_ply(d / "scans" / f"face{i}.ply", s.vertices, s.faces)
        truth[f"face{i}"] = s.truth
    cat = d / "catalog.yaml"
    cat.write_text(f"database: {{scans: '{d / 'scans' / '*.ply'}'}}\nstore: '{d / 's.zarr'}'\n"
                   f"reference: '{ref_path}'\nscheduler: {{kind: threads, workers: 2}}\n"
                   "stages: {resample: {method: paper}}\n"
                   "model: {components: 2, rank: 6, chunk: 2, fill_rounds: 1, min_scans: 3}\n")
    res = build(load_catalog(str(cat)), echo=lambda m: None, progress=False)
    return dict(dir=d, store=str(d / "s.zarr"), res=res, truth=truth, ref=read_reference(str(ref_path)),
                ref_path=str(ref_path), catalog=str(cat))


def test_build_on_the_own_template(built):
    from pipeline import store as st
    from pipeline.modelbuild import load_model

    res, ref = built["res"], built["ref"]
    assert sorted(res.ok) == [f"face{i}" for i in range(N_SCANS)], res.failed
    assert not res.hook_errors and res.report is not None and os.path.isfile(res.report)
    root = st.open_store(built["store"], mode="r")
    assert root.attrs["reference"] == built["ref_path"]
    assert store_reference(root).n_vertices == ref.n_vertices
    model = load_model(built["store"])
    assert model.n_vertices == ref.n_vertices and np.array_equal(model.faces, ref.faces)
    # the registered faces are on the own template, at the true correspondences: each own
    # vertex is a point of the built-in surface, carried to the truth face by its barycentric
    tri, bary, _ = _on_builtin(ref.vertices)
    for sid, t in built["truth"].items():
        r, _ = st.read_stage(root, sid, "resample", names=["registered", "valid"])
        assert r["registered"].shape == (ref.n_vertices, 3)
        want = surface_points(t["reference_vertices"][:REF.n_vertices], REF.faces, tri, bary)
        e = np.linalg.norm(r["registered"] - want, axis=1)[r["valid"]]
        assert r["valid"].mean() > 0.5 and np.median(e) < 2.0, (sid, np.median(e))
        lm, _ = st.read_stage(root, sid, "landmarks", names=["landmarks"])
        el = np.linalg.norm(lm["landmarks"] - t["landmarks"], axis=1)
        assert np.median(el[17:]) < 2.5, (sid, np.median(el[17:]))


def test_fit_repair_sample_evaluate_report_on_the_own_template(built, tmp_path, capsys):
    from pipeline.io import read_mesh

    ref, store = built["ref"], built["store"]
    scan = str(built["dir"] / "scans" / "face0.ply")
    truth = built["truth"]["face0"]
    tri, bary, _ = _on_builtin(ref.vertices)
    want = surface_points(truth["reference_vertices"][:REF.n_vertices], REF.faces, tri, bary)

    def ok(*args):
        with pytest.raises(SystemExit) as e:
            main([str(a) for a in args])
        out = capsys.readouterr()
        assert e.value.code == 0, out.err
        return out.out

    ok("fit", scan, "--model", store, "--out", tmp_path / "fit")
    v, f = read_mesh(tmp_path / "fit" / "reconstruction.ply")
    assert v.shape == (ref.n_vertices, 3) and np.array_equal(f, ref.faces)
    doc = json.load(open(tmp_path / "fit" / "params.json"))
    assert doc["robust_residual_mm"] < 1.5
    assert np.median(np.linalg.norm(v - want, axis=1)) < 3.0
    ok("repair", scan, "--model", store, "--out", tmp_path / "rep.ply")
    v, f = read_mesh(tmp_path / "rep.ply")
    assert v.shape == (ref.n_vertices, 3) and np.median(np.linalg.norm(v - want, axis=1)) < 3.0
    ok("sample", "--model", store, "--n", 2, "--out", tmp_path / "samp")
    v, f = read_mesh(tmp_path / "samp" / "sample_000.ply")
    assert v.shape == (ref.n_vertices, 3)
    ok("report", built["catalog"], "--out", tmp_path / "rep.html")
    assert (tmp_path / "rep.html").stat().st_size > 10000
    ok("evaluate", "--store", store, "--max-components", 1, "--samples", 2, "--test-fraction",
       0.25, "--json")
    # animate: the blendshapes are on the ICT topology
    with pytest.raises(SystemExit) as e:
        main(["animate", str(tmp_path / "samp" / "sample_000.ply"), "-e", "jawOpen=0.5",
              "--out", str(tmp_path / "a.ply")])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "ICT topology" in err and len(err.splitlines()) == 1


def test_store_with_a_changed_reference_is_one_clear_error(built, tmp_path):
    import shutil

    from stages.errors import InputError

    from pipeline import store as st

    store = tmp_path / "s.zarr"
    shutil.copytree(built["store"], store)
    copy = tmp_path / "ref.npz"
    shutil.copy(built["ref_path"], copy)
    root = st.open_store(str(store), mode="a")
    root.attrs["reference"] = str(copy)
    assert store_reference(str(store)).n_vertices == built["ref"].n_vertices
    with open(copy, "ab") as fh:
        fh.write(b"\0")
    with pytest.raises(InputError, match="changed since the store was built"):
        store_reference(str(store))
    os.remove(copy)
    with pytest.raises(InputError, match="no longer exists"):
        store_reference(str(store))


def test_calibrate_an_own_template_from_its_store(built, tmp_path):
    """`mfm calibrate --store` calibrates the reference the store was built with."""
    from pipeline.annotations import write_annotation_csv

    ann = tmp_path / "ann"
    os.makedirs(ann)
    for sid, t in built["truth"].items():
        write_annotation_csv(ann / f"{sid}.csv", t["landmarks"], REF.landmark_names)
    out = tmp_path / "cal.npz"
    r = CliRunner().invoke(cli, ["calibrate", "--scans", str(built["dir"] / "scans"),
                                 "--annotations", str(ann), "--out", str(out),
                                 "--store", built["store"]])
    assert r.exit_code == 0, r.output
    cal = read_reference(str(out))
    assert cal.n_vertices == built["ref"].n_vertices
    np.testing.assert_array_equal(cal.faces, built["ref"].faces)
    # the truth's own convention is the template's: the landmarks hardly move
    shift = np.linalg.norm(cal.landmark_points - built["ref"].landmark_points, axis=1)
    assert np.median(shift[17:]) < 1.5, np.median(shift[17:])
