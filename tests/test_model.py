"""The regional model end to end: blending without seams, Procrustes + incremental
reduction = batch PCA, missing-vertex fills, χ² QC, the store's model/ group,
export and ``mfm evaluate``."""
import json

import numpy as np
import pytest

from pipeline import modelbuild as mb
from stages.model import pca
from stages.errors import InputError
from stages.geometry.procrustes import apply_similarity, generalized_procrustes
from stages.template.regions import edge_graph, regions_from_reference
from stages.geometry.mesh import boundary_vertices

from helpers import ict_faces, random_pose

V = 6706


@pytest.fixture(scope="module")
def regions(ref):
    return regions_from_reference(ref)


def test_reconstructions_blend_without_seams(ict, ref, regions):
    faces = ict_faces(ict, 48, seed=1)
    train, test = faces[:40], faces[40:]
    G = edge_graph(ref.vertices, ref.faces).tocoo()
    keep = G.row < G.col
    a, b, L = G.row[keep], G.col[keep], G.data[keep]
    bd = boundary_vertices(ref.faces, V)
    inner = ~bd[a] & ~bd[b]
    border = (regions.labels[a] != regions.labels[b]) & inner

    def jumps(weights, ids):
        m = pca.fit_model(train, regions.names, ids, weights, ref.faces, 5, 40)
        R = np.stack([pca.reconstruct(m, pca.project(m, f)) - f for f in test])
        J = np.linalg.norm(R[:, a] - R[:, b], axis=2) / L          # mm of error per mm
        return np.percentile(J[:, border], 99), np.percentile(J[:, ~border & inner], 99)

    blended_border, blended_inside = jumps(regions.weights, regions.vertex_ids)
    # the error changes across a region border no faster than inside the regions
    assert blended_border <= blended_inside
    # the same check fails for hard (non-overlapping) regions: it can fail
    hard = np.eye(5)[regions.labels]
    hard_border, _ = jumps(hard, [np.flatnonzero(hard[:, k]) for k in range(5)])
    assert hard_border > 2 * blended_inside


def test_reduction_equals_batch_pca_of_procrustes_aligned_faces(ict, ref, regions):
    rng = np.random.default_rng(2)
    truth = ict_faces(ict, 24, seed=2)
    posed = np.stack([apply_similarity(f, *random_pose(rng)) for f in truth])
    res = mb.build_from_arrays(posed, None, regions, ref,
                               dict(chunk=5, rank=64, qc=False, fill_rounds=1,
                                    procrustes_rounds=3))
    aligned, _ = generalized_procrustes(posed, np.ones((24, V), bool), n_iter=3,
                                        reference=ref.vertices, tol=0)
    batch = pca.fit_model(aligned, regions.names, regions.vertex_ids, regions.weights,
                          ref.faces, 5, 64)
    m = res["model"]
    for k in range(5):
        np.testing.assert_allclose(m.means[k], batch.means[k], atol=1e-6)
        assert np.max(np.abs(m.variances[k] / batch.variances[k] - 1)) <= 1e-6
        s = np.linalg.svd(m.components[k].T @ batch.components[k], compute_uv=False)
        assert np.arccos(np.clip(s.min(), -1, 1)) <= 1e-4
    # pose removed: the posed faces align exactly as the unposed ones do
    unposed, _ = generalized_procrustes(truth, np.ones((24, V), bool), n_iter=3,
                                        reference=ref.vertices, tol=0)
    assert np.abs(aligned - unposed).max() < 1e-6
    assert np.linalg.norm(posed - truth, axis=2).mean() > 50
    assert res["used"] == list(range(24)) and res["flagged"] == []


def test_missing_vertices_are_filled_from_the_model(ict, ref, regions):
    rng = np.random.default_rng(3)
    truth = ict_faces(ict, 30, seed=3)
    valid = np.ones((30, V), bool)
    centre = ref.vertices[rng.integers(0, V, 30)]
    for i in range(30):                 # one 25 mm hole per face
        valid[i] = np.linalg.norm(ref.vertices - centre[i], axis=1) > 25.0
    warp_fill = truth.copy()
    warp_fill[~valid] += rng.normal(0, 4.0, ((~valid).sum(), 3))   # rough warp fills
    res = mb.build_from_arrays(warp_fill, valid, regions, ref,
                               dict(chunk=8, qc=True, fill_rounds=2, procrustes_rounds=2))
    filled, _ = mb._prepared(mb.ArrayFaces(warp_fill, valid), list(range(30)), res["target"],
                             res["model"], 1.0)
    warp_err = np.linalg.norm(warp_fill - truth, axis=2)[~valid].mean()
    model_err = np.linalg.norm(filled - truth, axis=2)[~valid].mean()
    assert model_err < 0.6 * warp_err, (model_err, warp_err)
    counts = np.array([res["scores"][i][2] for i in range(30)])
    np.testing.assert_array_equal(counts, (~valid).sum(axis=1))


def odd_faces(ict, ref, rng):
    """A sphere-like blob registered anyway, and a face with scrambled vertices."""
    c = ref.vertices.mean(0)
    d = ref.vertices - c
    blob = c + 90.0 * d / np.linalg.norm(d, axis=1, keepdims=True)
    scrambled = ict_faces(ict, 1, seed=99)[0][rng.permutation(V)]
    return blob, scrambled


def test_qc_flags_faces_from_another_generator(ict, ref, regions):
    rng = np.random.default_rng(4)
    faces = ict_faces(ict, 46, seed=4)
    blob, scrambled = odd_faces(ict, ref, rng)
    faces[7], faces[30] = blob, scrambled
    res = mb.build_from_arrays(faces, None, regions, ref,
                               dict(chunk=16, fill_rounds=1, procrustes_rounds=2))
    assert sorted(res["flagged"]) == [7, 30]
    assert set(res["used"]) == set(range(46)) - {7, 30}
    p = {i: res["scores"][i][1] for i in range(46)}
    assert p[7] < 1e-10 and p[30] < 1e-10
    assert min(v for i, v in p.items() if i not in (7, 30)) > 1e-4
    # the rebuilt model does not carry them: its variance is that of normal faces
    clean = mb.build_from_arrays(np.delete(faces, [7, 30], axis=0), None, regions, ref,
                                 dict(chunk=16, fill_rounds=1, procrustes_rounds=2, qc=False))
    for k in range(5):
        np.testing.assert_allclose(res["model"].variances[k], clean["model"].variances[k],
                                   rtol=0.02)


# ---------------------------------------------------------------------------
# The store


def fake_store(tmp_path, ict, ref, n=16, name="mfm.zarr", edit=None):
    """A store of n posed ICT faces (scan003 a blob), 5 % invalid vertices each;
    ``edit(i, registered, valid)`` may change face i before it is written."""
    from pipeline.store import open_store, write_stage

    rng = np.random.default_rng(5)
    root = open_store(str(tmp_path / name), mode="w")
    faces = ict_faces(ict, n, seed=5)
    faces[3] = odd_faces(ict, ref, rng)[0]
    ids = [f"scan{i:03d}" for i in range(n)]
    for i, sid in enumerate(ids):
        valid = rng.random(V) > 0.05
        reg = apply_similarity(faces[i], *random_pose(rng))
        if edit is not None:
            reg = edit(i, reg, valid)
        write_stage(root, sid, "resample", {"registered": reg, "valid": valid},
                    {"version": "test"}, fingerprint=f"fp-{sid}")
    return root, ids


PARAMS = {"model": {"chunk": 6, "fill_rounds": 1, "procrustes_rounds": 2, "outlier_p": 1e-4,
                    "outlier_max_fraction": 0.15}}


def test_store_model_is_resumable_and_flags_scans(tmp_path, ict, ref):
    from pipeline.store import remove_scan, scan_attrs

    root, ids = fake_store(tmp_path, ict, ref)
    with pytest.raises(InputError, match="no complete model"):
        mb.load_model(root)
    out = mb.build_model(root, PARAMS, ids)
    assert not out["skipped"] and out["flagged"] == ["scan003"] and out["n_used"] == 15
    m = mb.load_model(str(tmp_path / "mfm.zarr"))
    assert m.n_regions == 5 and m.components[0].shape[1] == 5 and m.n_train == 15
    a = scan_attrs(root, "scan003")
    assert a["flags"] and a["flags"][0].startswith("model_outlier") and a["outlier_p"] < 1e-6
    assert scan_attrs(root, "scan004")["flags"] == [] and scan_attrs(root, "scan004")["model_filled"] > 0
    info = mb.model_info(root)
    assert info["c"] == 5 and info["r"] == 64 and "scan003" not in info["scans_used"]
    # unchanged inputs: skipped; one scan removed: rebuilt
    assert mb.build_model(root, PARAMS, ids)["skipped"]
    remove_scan(root, "scan010")
    again = mb.build_model(root, PARAMS, [i for i in ids if i != "scan010"])
    assert not again["skipped"] and again["n_used"] == 14
    # export
    paths = mb.export_model(root, str(tmp_path / "export"))
    assert len(paths) == 2 + 5 * 5 * 2
    z = np.load(paths[0])
    np.testing.assert_allclose(z["weights"].sum(axis=1), 1.0, atol=1e-6)
    assert z["components_nose"].shape[1] == 5 and z["faces"].shape == ref.faces.shape


def test_cli_evaluate_on_the_store(tmp_path, ict, ref):
    from click.testing import CliRunner

    from pipeline.cli import cli, main

    root, ids = fake_store(tmp_path, ict, ref, n=14)
    mb.build_model(root, {"model": dict(PARAMS["model"], qc=False)}, ids)
    png = tmp_path / "eval.png"
    r = CliRunner().invoke(cli, ["evaluate", "--store", str(tmp_path / "mfm.zarr"), "--json",
                                 "--png", str(png), "--max-components", "3", "--samples", "5"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert res["c"] == [1, 2, 3] and res["global"]["components"] == [5, 10, 15]
    assert all(np.diff(res["regional"]["C"]) > 0) and res["n_test"] == 2
    assert png.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--store", str(tmp_path / "nothing.zarr")])
    assert e.value.code == 2


def test_evaluate_does_not_leak_the_held_out_faces(tmp_path, ict, ref):
    """G/S/C of a split depend on the held-out faces only through their valid vertices'
    own errors: the Procrustes mean, the fills and the models come from the training
    split. The stored model (all scans) must not enter: changing what only it sees of
    the held-out faces (their warp fills) changes nothing, and changing the held-out
    faces entirely leaves C and S (training split only) as they were."""
    params = {"model": dict(PARAMS["model"], qc=False)}
    n, test_rows = 14, (4, 9)            # split_train_test holds out every 5th scan

    def evaluate(name, edit=None):
        root, ids = fake_store(tmp_path, ict, ref, n=n, name=name, edit=edit)
        mb.build_model(root, params, ids)
        assert mb.split_train_test(mb.model_info(root)["scans_used"])[1] == \
            [ids[i] for i in test_rows]
        return mb.evaluate_store(root, c_max=3, n_samples=5)

    rng = np.random.default_rng(11)

    def bad_fills(i, reg, valid):        # wild warp fills of the held-out faces
        if i in test_rows:
            reg = reg.copy()
            reg[~valid] += rng.normal(0, 30.0, ((~valid).sum(), 3))
        return reg

    def other_faces(i, reg, valid):      # held-out faces replaced by outliers
        if i in test_rows:
            c = reg.mean(axis=0)
            reg = c + (reg - c) * np.array([1.3, 0.8, 1.2])
        return reg

    base = evaluate("a.zarr")
    fills = evaluate("b.zarr", bad_fills)
    other = evaluate("c.zarr", other_faces)
    for key in ("C", "G", "S"):
        for kind in ("regional", "global"):
            np.testing.assert_allclose(fills[kind][key], base[kind][key], rtol=1e-9, atol=1e-12)
    for key in ("C", "S"):
        for kind in ("regional", "global"):
            np.testing.assert_allclose(other[kind][key], base[kind][key], rtol=1e-9, atol=1e-12)
    # the held-out outliers are not explained by the training split: large errors
    for kind in ("regional", "global"):
        assert min(other[kind]["G"]) > 3 * max(base[kind]["G"]), (kind, other[kind]["G"],
                                                                   base[kind]["G"])
