"""Applications of the model (issue 6): fit, repair, animate, sample; their CLIs.

Test models are built from faces drawn from the ICT identity modes (data
generation only; the method never sees them)."""
import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.reference import load_blendshapes
from stages import applications as A
from stages.model import pca
from stages.errors import InputError, ScanError
from stages.geometry.procrustes import apply_similarity, invert_similarity, similarity_procrustes
from stages.template.regions import regions_from_reference

from helpers import ict_faces, random_pose

V = 6706


@pytest.fixture(scope="module")
def built(ict, ref):
    """(build result, model) from 60 ICT faces through the model builder."""
    from pipeline import modelbuild as mb

    faces = ict_faces(ict, 60, seed=1)
    rng = np.random.default_rng(2)
    posed = np.stack([apply_similarity(f, *random_pose(rng)) for f in faces])
    res = mb.build_from_arrays(posed, None, regions_from_reference(ref), ref,
                               {"chunk": 30, "fill_rounds": 1, "qc": False})
    return res, res["model"]


@pytest.fixture(scope="module")
def model(built):
    return built[1]


@pytest.fixture(scope="module")
def store(built, tmp_path_factory):
    from pipeline import modelbuild as mb
    from pipeline.store import open_store

    path = str(tmp_path_factory.mktemp("apps") / "mfm.zarr")
    mb.write_model(open_store(path, mode="w"), built[0], "test")
    return path


def blobs_mask(ref, rng, frac=0.2):
    keep = np.zeros(V, bool)
    while keep.mean() < frac:
        c = ref.vertices[rng.integers(V)]
        keep |= np.linalg.norm(ref.vertices - c, axis=1) < rng.uniform(5, 12)
    return keep


def patch_mask(ref, rng, frac=0.2):
    d = np.linalg.norm(ref.vertices - ref.vertices[rng.integers(V)], axis=1)
    keep = np.zeros(V, bool)
    keep[np.argsort(d)[:int(frac * V)]] = True
    return keep


def rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


# ---------------------------------------------------------------------------
# fit


def test_basis_is_the_blended_reconstruction(model):
    mb = A.model_basis(model)
    W = np.random.default_rng(0).standard_normal(mb.shape) * 3
    np.testing.assert_allclose(mb.mean + (mb.basis @ W.ravel()).reshape(-1, 3),
                               pca.reconstruct(model, W), atol=1e-9)


def test_fit_equals_projecting_the_aligned_face(model, ict):
    face = ict_faces(ict, 1, seed=99)[0]                     # held out
    T = random_pose(np.random.default_rng(3))
    scan = apply_similarity(face, *T)
    res = A.fit(model, scan)
    mean = model.mean_face()
    direct = pca.project(model, apply_similarity(scan, *similarity_procrustes(scan, mean)))
    assert np.max(np.abs(res.params - direct)) < 1e-6
    # reconstruction back in the scan frame: the pose is undone exactly
    back = apply_similarity(pca.reconstruct(model, direct), *invert_similarity(*res.transform))
    assert np.max(np.abs(res.reconstruction - back)) < 1e-6
    # a real fit: far closer to the face than the mean face is
    mean_scan = apply_similarity(mean, *invert_similarity(*res.transform))
    assert res.rms < 0.6 * rms(mean_scan, scan)
    assert res.rms == pytest.approx(rms(res.reconstruction, scan), rel=1e-9)
    assert not res.filled.any() and res.variances.shape == res.params.shape


def test_fit_fills_missing_vertices_first(model, ict, ref):
    face = ict_faces(ict, 1, seed=98)[0]
    valid = ~blobs_mask(ref, np.random.default_rng(4), 0.1)    # 10% missing
    scan = np.where(valid[:, None], face, np.nan)
    res = A.fit(model, scan, valid)
    assert res.filled.sum() == (~valid).sum()
    full = A.fit(model, face)
    # nearly the fit of the complete face (the fill is the model's own guess)
    assert rms(res.reconstruction, full.reconstruction) < 0.6            # mm
    assert rms(res.reconstruction, full.reconstruction) < 0.2 * rms(model.mean_face(), face)
    assert res.rms < 1.2 * full.rms
    assert np.isnan(res.residual[~valid]).all() and np.isfinite(res.rms)


# ---------------------------------------------------------------------------
# repair


def test_repair_recovers_a_face_of_the_model_span(model, ref):
    rng = np.random.default_rng(7)
    W = pca.sample_parameters(model, 1, rng)[0]
    truth = apply_similarity(pca.reconstruct(model, W), *random_pose(rng))
    keep = blobs_mask(ref, rng)
    res = A.repair(model, np.where(keep[:, None], truth, np.nan), keep)
    assert rms(res.vertices, truth) < 0.05                    # mm
    assert rms(res.vertices[~keep], truth[~keep]) < 0.06
    assert res.beta <= 1e-1 and len(res.cv_errors) == len(A.BETA_POSE_GRID)


def test_repair_from_one_patch_keeps_it_and_guesses_the_rest(model, ref):
    rng = np.random.default_rng(8)
    W = pca.sample_parameters(model, 1, rng)[0]
    truth = apply_similarity(pca.reconstruct(model, W), *random_pose(rng))
    keep = patch_mask(ref, rng)
    res = A.repair(model, np.where(keep[:, None], truth, np.nan), keep)
    mean = model.mean_face()
    naive = apply_similarity(mean, *similarity_procrustes(mean[keep], truth[keep]))
    assert rms(res.vertices[keep], truth[keep]) < 0.05
    assert rms(res.vertices, truth) < 0.6 * rms(naive, truth)


def test_repair_beats_the_aligned_mean_on_new_faces(model, ict, ref):
    rng = np.random.default_rng(11)
    ours, naive = [], []
    for face in ict_faces(ict, 3, seed=50):
        truth = apply_similarity(face, *random_pose(rng))
        keep = blobs_mask(ref, rng)
        meas = truth + rng.normal(0, 0.2, truth.shape)
        res = A.repair(model, np.where(keep[:, None], meas, np.nan), keep)
        mean = model.mean_face()
        fill = apply_similarity(mean, *similarity_procrustes(mean[keep], meas[keep]))
        ours.append(rms(res.vertices[~keep], truth[~keep]))
        naive.append(rms(fill[~keep], truth[~keep]))
        assert res.beta > 1e-2                                 # real faces need the prior
    assert np.mean(ours) < 0.85 * np.mean(naive)


def test_repair_with_no_data_is_a_scan_error(model):
    with pytest.raises(ScanError, match="too_little_data"):
        A.repair(model, np.zeros((V, 3)), np.zeros(V, bool))
    with pytest.raises(InputError):
        A.repair(model, np.zeros((100, 3)), np.ones(100, bool))


# ---------------------------------------------------------------------------
# animate


def test_animate_weight_zero_and_one(ref):
    names, modes = load_blendshapes()
    face = ref.vertices + 1.0
    assert np.array_equal(A.animate(face, ref.vertices, modes, np.zeros(len(names))), face)
    for j in (0, int(np.flatnonzero(names == "jawOpen")[0])):
        w = np.zeros(len(names))
        w[j] = 1.0
        out = A.animate(ref.vertices, ref.vertices, modes, w)
        assert np.max(np.abs(out - (ref.vertices + modes[j]))) < 1e-6


def test_animate_follows_the_face_pose_and_size(ref):
    names, modes = load_blendshapes()
    w = A.expression_weights(names, {"jawOpen": 0.7, "eyeBlink_L": 1.0})
    T = random_pose(np.random.default_rng(5))
    out = A.animate(apply_similarity(ref.vertices, *T), ref.vertices, modes, w)
    expected = apply_similarity(ref.vertices + np.tensordot(w, modes, 1), *T)
    assert np.max(np.abs(out - expected)) < 1e-6


def test_expression_weights_reject_bad_input():
    names, _ = load_blendshapes()
    with pytest.raises(InputError, match="jawOpen"):
        A.expression_weights(names, {"jawOpn": 0.5})
    for bad in (1.5, -0.1, float("nan")):
        with pytest.raises(InputError, match="outside"):
            A.expression_weights(names, {"jawOpen": bad})


# ---------------------------------------------------------------------------
# sample


def test_sample_sigma_zero_is_the_mean(model):
    faces, W = A.sample(model, 3, seed=1, sigma=0.0)
    assert np.all(W == 0)
    np.testing.assert_allclose(faces, np.broadcast_to(model.mean_face(), faces.shape), atol=1e-9)


def test_sample_statistics_match_the_model_variances(model):
    n, batch = 4000, 500
    W = []
    for seed in range(n // batch):          # batches keep the faces' memory small
        faces, w = A.sample(model, batch, seed=seed, sigma=1.0)
        W.append(w)
    W = np.concatenate(W)
    var = np.stack([v[:W.shape[1]] for v in model.variances], axis=1)
    ok = var > 1e-6
    ratio = W.var(axis=0, ddof=1)[ok] / var[ok]
    assert np.all(np.abs(ratio - 1) < 5 * np.sqrt(2 / n))       # ~11%, 5 sigma of the estimate
    assert np.max(np.abs(W.mean(axis=0)) / np.sqrt(np.maximum(var, 1e-12))) < 5 / np.sqrt(n) * 1.5
    for i in (0, batch - 1):
        np.testing.assert_allclose(faces[i], pca.reconstruct(model, w[i]), atol=1e-9)
    half, _ = A.sample(model, 500, seed=3, sigma=0.5)
    full, _ = A.sample(model, 500, seed=3, sigma=1.0)
    mean = model.mean_face()
    np.testing.assert_allclose(half - mean, 0.5 * (full - mean), atol=1e-9)


# ---------------------------------------------------------------------------
# CLIs


def run(capsys, *args):
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in args])
    cap = capsys.readouterr()
    return exc.value.code, cap.out, cap.err


def test_cli_sample_and_animate(store, ref, tmp_path, capsys):
    from pipeline.appcli import load_model
    from pipeline.io import read_mesh

    code, out, _ = run(capsys, "sample", "--model", store, "--n", 4, "--out",
                       tmp_path / "s", "--seed", 3)
    assert code == 0
    v, f = read_mesh(tmp_path / "s" / "sample_001.ply")
    # the default --prior joint: the covariance the model build stored with the model
    from pipeline.store import open_store
    cov = np.asarray(open_store(store, mode="r")["model/prior_cov"][...])
    faces, _ = A.sample(load_model(store), 4, seed=3, prior_cov=cov)
    assert np.max(np.abs(v - faces[1])) < 1e-3 and f.shape == ref.faces.shape
    code, _, _ = run(capsys, "sample", "--model", store, "--n", 4, "--out", tmp_path / "d",
                     "--seed", 3, "--prior", "diagonal")
    faces, _ = A.sample(load_model(store), 4, seed=3)
    assert code == 0 and np.max(np.abs(read_mesh(tmp_path / "d" / "sample_001.ply")[0]
                                        - faces[1])) < 1e-3
    assert (tmp_path / "s" / "contact_sheet.png").stat().st_size > 5000
    code, out, _ = run(capsys, "animate", "--list")
    assert code == 0 and len(out.split()) == 53 and "jawOpen" in out.split()
    code, _, err = run(capsys, "animate", tmp_path / "s" / "sample_001.ply", "-e",
                       "jawOpen=1", "--out", tmp_path / "a.ply", "--strip", tmp_path / "a.png",
                       "--frames", 3)
    assert code == 0, err
    names, modes = load_blendshapes()
    a, _ = read_mesh(tmp_path / "a.ply")
    w = A.expression_weights(names, {"jawOpen": 1})
    assert np.max(np.abs(a - A.animate(v, ref.vertices, modes, w))) < 1e-3
    assert (tmp_path / "a.png").stat().st_size > 5000


def test_cli_fit_and_repair_on_a_synthetic_scan(store, tmp_path, capsys):
    from data_synth import make_scan
    from pipeline.appcli import load_model
    from pipeline.io import read_mesh, write_ply

    scan = make_scan(123, "clean")
    path = tmp_path / "scan.ply"
    write_ply(path, scan.vertices, scan.faces)
    code, out, err = run(capsys, "fit", path, "--model", store, "--out", tmp_path / "fit",
                         "--png")
    assert code == 0, err
    doc = json.loads((tmp_path / "fit" / "params.json").read_text())
    model = load_model(store)
    assert set(doc["parameters"]) == {str(n) for n in model.region_names}
    assert doc["start"] == "landmarks" and doc["hypotheses_tried"] >= 1
    assert 0.3 < doc["measured_share"] <= 1 and 0 <= doc["chi2_p"] <= 1
    rec, _ = read_mesh(tmp_path / "fit" / "reconstruction.ply")
    saved = np.load(tmp_path / "fit" / "fit.npz")
    assert np.max(np.abs(rec - saved["face"])) < 1e-3
    assert len(doc["filled_vertices"]) == int((~saved["measured"]).sum())
    truth = scan.truth["reference_vertices"]
    assert np.median(np.linalg.norm(rec - truth, axis=1)) < 5.0            # placed right
    assert (tmp_path / "fit" / "fit.png").stat().st_size > 5000
    code, out, err = run(capsys, "repair", path, "--model", store, "--out", tmp_path / "r.ply")
    assert code == 0, err
    rep, _ = read_mesh(tmp_path / "r.ply")
    assert rep.shape == (V, 3) and np.isfinite(rep).all()
    assert np.median(np.linalg.norm(rep - truth, axis=1)) < 5.0
    assert json.loads((tmp_path / "r.json").read_text())["chosen"]["name"] == "landmarks"


def test_cli_bad_input_one_line_exit_2(store, ref, tmp_path, capsys):
    from pipeline.io import write_ply
    from pipeline.store import open_store

    empty = str(tmp_path / "empty.zarr")
    open_store(empty, mode="w")
    face = tmp_path / "face.ply"
    write_ply(face, ref.vertices, ref.faces)
    small = tmp_path / "small.ply"
    write_ply(small, ref.vertices[:100], np.zeros((0, 3), int))
    g = np.stack(np.meshgrid(np.linspace(-80, 80, 60), np.linspace(-80, 80, 60)), -1).reshape(-1, 2)
    plane = tmp_path / "plane.ply"      # a flat sheet: no face at all
    tri = np.array([[i * 60 + j, i * 60 + j + 1, (i + 1) * 60 + j] for i in range(59)
                    for j in range(59)])
    write_ply(plane, np.c_[g, np.zeros(len(g))], tri)
    tip = tmp_path / "tip.ply"          # 3% of a face: too little to fit
    d = np.linalg.norm(ref.vertices - ref.vertices[ref.landmarks[30]], axis=1)
    keep = d < np.sort(d)[int(0.03 * V)]
    f = ref.faces[keep[ref.faces].all(1)]
    write_ply(tip, ref.vertices[keep], (np.cumsum(keep) - 1)[f])
    cases = [
        ("sample", "--model", tmp_path / "nowhere.zarr", "--n", 2, "--out", tmp_path / "x"),
        ("sample", "--model", empty, "--n", 2, "--out", tmp_path / "x"),
        ("sample", "--model", store, "--n", 0, "--out", tmp_path / "x"),
        ("sample", "--model", store, "--sigma", -1, "--out", tmp_path / "x"),
        ("fit", face, "--model", tmp_path / "nowhere.zarr"),
        ("repair", face, "--model", empty, "--out", tmp_path / "r.ply"),
        ("repair", plane, "--model", store, "--out", tmp_path / "r.ply"),
        ("animate", face, "-e", "smileBig=0.5", "--out", tmp_path / "a.ply"),
        ("animate", face, "-e", "jawOpen=1.5", "--out", tmp_path / "a.ply"),
        ("animate", face, "-e", "jawOpen", "--out", tmp_path / "a.ply"),
        ("animate", small, "-e", "jawOpen=0.5", "--out", tmp_path / "a.ply"),
        ("repair", tip, "--model", store, "--out", tmp_path / "r.ply"),
        ("fit", plane, "--model", store, "--out", tmp_path / "f"),
    ]
    for case in cases:
        code, _, err = run(capsys, *case)
        assert code == 2, (case, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (case, err)


def test_joint_prior_sampling_and_repair(model, ict, ref):
    faces = ict_faces(ict, 80, seed=21)
    W = np.stack([pca.project(model, apply_similarity(f, *similarity_procrustes(f, model.mean_face())))
                  for f in faces])
    C = A.parameter_covariance(W)
    assert C.shape == (W[0].size,) * 2 and np.allclose(C, C.T)
    # regions correlate: some off-diagonal correlations are strong
    sd = np.sqrt(np.diag(C))
    corr = C / np.outer(sd, sd)
    assert np.max(np.abs(corr - np.eye(len(C)))) > 0.5
    _, S = A.sample(model, 3000, seed=4, prior_cov=C)
    E = np.cov(S.reshape(len(S), -1).T)
    assert np.max(np.abs(E - C)) < 0.15 * np.max(np.diag(C))
    # a face of the joint prior's span is still recovered from its blobs
    rng = np.random.default_rng(9)
    truth = apply_similarity(pca.reconstruct(model, S[0]), *random_pose(rng))
    keep = blobs_mask(ref, rng)
    res = A.repair(model, np.where(keep[:, None], truth, np.nan), keep, prior_cov=C)
    assert rms(res.vertices, truth) < 0.05


def test_cli_joint_prior_from_a_built_store(ict, tmp_path, capsys):
    from pipeline import modelbuild as mb_
    from pipeline.appcli import joint_prior, load_model
    from pipeline.store import open_store, write_stage

    rng = np.random.default_rng(31)
    root = open_store(str(tmp_path / "b.zarr"), mode="w")
    faces = ict_faces(ict, 30, seed=31)
    ids = [f"s{i:02d}" for i in range(len(faces))]
    for sid, f in zip(ids, faces):
        write_stage(root, sid, "resample", {"registered": apply_similarity(f, *random_pose(rng)),
                                            "valid": rng.random(V) > 0.03},
                    {"version": "test"}, fingerprint=f"fp-{sid}")
    mb_.build_model(root, {"model": {"chunk": 15, "fill_rounds": 1, "qc": False}}, ids)
    store = str(tmp_path / "b.zarr")
    model = load_model(store)
    C = joint_prior(store, model)
    assert C.shape == (25, 25) and np.all(np.linalg.eigvalsh(C) > -1e-9)
    # its diagonal is the model's own variance of the training parameters
    var = np.stack(model.variances, axis=1).reshape(-1)
    assert np.allclose(np.diag(C), var, rtol=0.35)
    code, out, err = run(capsys, "sample", "--model", store, "--n", 2, "--out", tmp_path / "s")
    assert code == 0 and "joint prior" in out, err


def test_cli_repair_of_a_scan_cut_to_a_fifth_of_the_face(store, ref, tmp_path, capsys):
    """A realistic scan cut to ~20% of the face (blobs) registers with the partial-scan
    parameters and is repaired to a whole face near the truth; the full-scan checks
    of `mfm register` reject the same scan (exit 2, one line)."""
    from scipy.spatial import cKDTree

    from data_synth import make_scan
    from pipeline.io import read_mesh, write_ply

    scan = make_scan(300004, "realistic")
    truth = scan.truth["reference_vertices"]
    keep = blobs_mask(ref, np.random.default_rng(300004))
    d, i = cKDTree(truth).query(scan.vertices)          # the truth only makes the input
    kv = keep[i] & (d < 3.0)
    f = scan.faces[kv[scan.faces].all(1)]
    used = np.zeros(len(scan.vertices), bool)
    used[f.ravel()] = True
    path = tmp_path / "cut.ply"
    write_ply(path, scan.vertices[used], (np.cumsum(used) - 1)[f])
    code, _, err = run(capsys, "repair", path, "--model", store, "--out", tmp_path / "r.ply",
                       "--full-scan-checks")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "registration failed" in err
    code, out, err = run(capsys, "repair", path, "--model", store, "--out", tmp_path / "r.ply")
    assert code == 0, err
    rep, _ = read_mesh(tmp_path / "r.ply")
    doc = json.loads((tmp_path / "r.json").read_text())
    assert rep.shape == (V, 3) and np.isfinite(rep).all()
    assert 0.05 < doc["measured_share"] < 0.35
    assert np.median(np.linalg.norm(rep - truth, axis=1)) < 6.0               # placed right


def test_cli_model_of_another_topology_exit_2(store, ref, tmp_path, capsys, monkeypatch):
    import dataclasses

    import pipeline.reference
    from pipeline.io import write_ply

    face = tmp_path / "face.ply"
    write_ply(face, ref.vertices, ref.faces)
    other = dataclasses.replace(ref, faces=ref.faces[:-10])
    monkeypatch.setattr(pipeline.reference, "load_reference", lambda *a, **k: other)
    for cmd in (("fit", face, "--model", store, "--out", tmp_path / "f"),
                ("repair", face, "--model", store, "--out", tmp_path / "r.ply")):
        code, _, err = run(capsys, *cmd)
        assert code == 2 and "topology" in err and len(err.strip().splitlines()) == 1, err


# ---------------------------------------------------------------------------
# surface fit (DESIGN.md §2.7): pose + parameters on a scan's surface


def _posed_model_face(model, seed):
    """(surface, truth (V, 3), pose, z): a face of the model in a known similarity."""
    from stages.geometry.icp import rotation_from_vector

    mb = A.model_basis(model)
    ms = A.ModelSurface(mb, A.prior_root(mb, None), model.faces)
    rng = np.random.default_rng(seed)
    z = rng.standard_normal(mb.basis.shape[1])
    pose = (1.05, rotation_from_vector(rng.normal(0, 0.4, 3)), rng.uniform(-300, 300, 3))
    truth = apply_similarity(ms.face(z), *pose)
    return ms, truth, pose, z


def _piece(vertices, faces, keep):
    f = faces[keep[faces].all(1)]
    used = np.zeros(len(vertices), bool)
    used[f.ravel()] = True
    return vertices[used], (np.cumsum(used) - 1)[f]


def test_surface_fit_recovers_a_known_similarity_and_parameters(model):
    from stages.geometry.icp import rotation_from_vector

    ms, truth, (s, R, t), z = _posed_model_face(model, 3)
    scan = A.ScanSurface(truth, model.faces)
    start = (s * 1.03, rotation_from_vector([0.05, -0.04, 0.03]) @ R, t + [5.0, -4.0, 3.0])
    fit = A.surface_fit(ms, scan, start)
    assert abs(fit.pose[0] - s) < 1e-3
    assert np.linalg.norm(fit.pose[1] - R) < 1e-3 and np.linalg.norm(fit.pose[2] - t) < 0.05
    assert np.max(np.abs(fit.z - z)) < 0.05 and rms(fit.face, truth) < 0.02        # mm
    assert fit.measured.mean() > 0.9 and 0 < fit.p <= 1


def test_robust_scale_finds_the_inliers_among_80_percent_outliers():
    rng = np.random.default_rng(0)
    r = np.r_[rng.normal(0, 0.5, 2000), rng.uniform(-20, 20, 8000)]
    sigma, rho, pi = A.robust_scale(r, 20.0)
    assert 0.4 < sigma < 0.65 and 0.15 < pi < 0.3
    assert rho[:2000].mean() > 0.8 and rho[2000:].mean() < 0.15


def test_robust_scale_rows_is_robust_scale_of_each_row():
    from stages.applications._surface import robust_scale_rows

    rng = np.random.default_rng(1)
    r = np.r_["1", rng.normal(0, 0.5, (5, 300)), rng.uniform(-15, 15, (5, 700))]
    r[2] *= 3.0
    ok = rng.random(r.shape) < 0.9
    sigma, rho, _ = robust_scale_rows(r, ok, 15.0, 0.15, 30)
    for h in range(len(r)):
        s1, rho1, _ = A.robust_scale(r[h, ok[h]], 15.0)
        assert abs(sigma[h] - s1) < 1e-9 and np.abs(rho[h, ok[h]] - rho1).max() < 1e-9
        assert not rho[h, ~ok[h]].any()


def test_batched_polish_recovers_each_hypothesis_rigid_offset(model):
    """Rigid ICP of many poses at once: each offset scan piece goes back onto the mean."""
    from stages.applications._pose import _polish
    from stages.geometry.icp import rotation_from_vector
    from stages.geometry.mesh import boundary_vertices, vertex_normals
    from stages.geometry.nearest import KDTree

    mb = A.model_basis(model)
    mean = mb.mean
    mn = vertex_normals(mean, model.faces)
    border = boundary_vertices(model.faces, len(mean))
    rng = np.random.default_rng(2)
    ids = rng.choice(np.flatnonzero(~border), 400, replace=False)
    pts = mean[ids]
    Rt = [rotation_from_vector(rng.normal(0, 0.06, 3)) for _ in range(6)]   # ~5 degrees
    tt = rng.normal(0, 3.0, (6, 3))
    # scan points = the truth moved away: x = Rᵀ(p − t), so R x + t = p on the mean
    scan = [(pts - t) @ R for R, t in zip(Rt, tt)]
    out = [_polish(KDTree(mean), mn, border, x, np.eye(3)[None], np.zeros((1, 3)), 30, 15.0)
           for x in scan]
    batch_R, batch_t = _polish(KDTree(mean), mn, border, scan[0],
                               np.stack([np.eye(3), Rt[0] @ rotation_from_vector([0.05, 0, 0])]),
                               np.stack([np.zeros(3), tt[0] + 1.0]), 30, 15.0)
    for (R1, t1), x, R, t in zip(out, scan, Rt, tt):
        assert np.sqrt(np.mean(np.sum((x @ R1[0].T + t1[0] - pts) ** 2, 1))) < 0.05   # mm
    for h in range(2):                # two starts of one piece, polished together
        moved = scan[0] @ batch_R[h].T + batch_t[h]
        assert np.sqrt(np.mean(np.sum((moved - pts) ** 2, 1))) < 0.05


def test_surface_fit_ignores_80_percent_gross_outliers(model):
    from stages.geometry.mesh import vertex_normals

    ms, truth, pose, z = _posed_model_face(model, 4)
    rng = np.random.default_rng(5)
    bad = rng.random(len(truth)) < 0.8
    n = vertex_normals(truth, model.faces)
    noisy = truth + (bad * rng.choice([-1, 1], len(truth)) * rng.uniform(6, 30, len(truth)))[:, None] * n
    scan = A.ScanSurface(noisy, model.faces)
    start = (pose[0], pose[1], pose[2] + [3.0, -2.0, 2.0])
    fit = A.surface_fit(ms, scan, start)
    mean_posed = apply_similarity(ms.mean, *pose)
    # the shape is partly recovered (2.2 mm against 3.8 for the mean face at the true pose)
    assert rms(fit.face, truth) < 0.7 * rms(mean_posed, truth)
    assert fit.measured[~bad].mean() > 1.5 * fit.measured[bad].mean()          # 0.55 vs 0.29


@pytest.mark.parametrize("kind", ["disc", "half"])
def test_a_piece_of_a_face_is_placed_right_without_landmarks(model, kind):
    ms, truth, pose, z = _posed_model_face(model, 6)
    local = ms.face(z)
    if kind == "disc":      # a 55 mm disc round the left cheek, ~25% of the face
        c = local[np.argmin(np.abs(local[:, 0] - 40) + np.abs(local[:, 1] + 10))]
        keep = np.linalg.norm(local - c, axis=1) < 27.5 * 1.6
    else:                   # the right half missing
        keep = local[:, 0] > 5.0
    v, f = _piece(truth, model.faces, keep)
    if kind == "half":      # a scan wound the other way: its outward side is found all the same
        f = f[:, ::-1]
    res = A.fit_scan(model, v, f, None)
    err = np.linalg.norm(res.face - truth, axis=1)
    assert np.median(err) < 3.0, res.hypotheses[:2]                      # placed right (≤ 10)
    assert res.chosen.startswith("search") and len(res.hypotheses) >= 2


def test_outward_orientation_of_a_face_its_flipped_winding_and_a_plane(model, ref):
    from stages.applications._surface import _smoothed_normals, outward_orientation

    v = np.asarray(ref.vertices, float)
    n = _smoothed_normals(v, ref.faces, 2)
    assert outward_orientation(v, n) == 1 and outward_orientation(v, -n) == -1
    assert A.ScanSurface(v, ref.faces[:, ::-1]).oriented
    flipped = A.ScanSurface(v, ref.faces[:, ::-1]).normals
    assert np.mean(np.einsum("ij,ij->i", flipped, n) > 0) > 0.99      # turned outward again
    g = np.stack(np.meshgrid(np.arange(0, 150, 3.0), np.arange(0, 150, 3.0)), -1).reshape(-1, 2)
    plane = np.c_[g, np.zeros(len(g))]
    assert outward_orientation(plane, np.tile([0.0, 0.0, 1.0], (len(g), 1))) == 0


def test_a_start_is_plausible_only_at_a_face_size_that_fits_its_scan_closely(model):
    ms, truth, pose, z = _posed_model_face(model, 3)
    fit = A.surface_fit(ms, A.ScanSurface(truth, model.faces), pose)
    assert A.plausible(fit) and fit.sigma < 0.3
    rng = np.random.default_rng(1)
    loose = A.surface_fit(ms, A.ScanSurface(truth + rng.normal(0, 2.0, truth.shape), model.faces),
                          pose)
    assert loose.sigma > 1.0 and not A.plausible(loose)      # lies on the scan only loosely
    big = A.ScanSurface(apply_similarity(truth, 1.6, np.eye(3), np.zeros(3)), model.faces)
    s, R, t = pose
    assert not A.plausible(A.surface_fit(ms, big, (1.6 * s, R, 1.6 * t)))   # scale 1.68
    # close where it matches, but a quarter of the matches are outliers: a doubtful start
    from dataclasses import replace

    assert fit.inlier_share > 0.95
    assert not A.plausible(replace(fit, inlier_share=0.7))
    assert A.plausible(replace(fit, inlier_share=0.85))


def test_surface_fit_with_the_pose_held_fits_the_parameters_only(model):
    ms, truth, pose, z = _posed_model_face(model, 4)
    from dataclasses import replace

    fit = A.surface_fit(ms, A.ScanSurface(truth, model.faces), pose, None,
                        replace(A.SurfaceFitParams(), fix_pose=True))
    assert fit.pose[0] == pose[0] and np.array_equal(fit.pose[1], pose[1])
    assert np.array_equal(fit.pose[2], pose[2])
    assert np.max(np.abs(fit.z - z)) < 0.05 and rms(fit.face, truth) < 0.02        # mm


def test_a_larger_pose_model_keeps_a_small_model_on_its_piece(model):
    """A 2-component model slides on a piece of a 5-component face; with the 5-component
    model as its pose model its own parameters are fitted at (near) the true pose."""
    small = pca.truncate(model, 2)
    ms, truth, pose, z = _posed_model_face(model, 6)
    local = ms.face(z)
    c = local[np.argmin(np.abs(local[:, 0] - 40) + np.abs(local[:, 1] + 10))]
    v, f = _piece(truth, model.faces, np.linalg.norm(local - c, axis=1) < 45.0)
    mean = A.model_basis(model).mean

    def pose_error(p):          # RMS distance of the mean face posed by p and by the truth
        return rms(apply_similarity(mean, *p), apply_similarity(mean, *pose))

    alone = A.fit_scan(small, v, f, (pose, None), search="never")
    posed = A.fit_scan(small, v, f, (pose, None), search="never", pose_model=(model, None))
    assert posed.params.shape == (2, model.n_regions) and posed.chosen.endswith("pose model)")
    assert pose_error(alone.pose) > 1.0                          # mm: slid (2.8)
    assert pose_error(posed.pose) < 0.2, pose_error(posed.pose)    # (0.02)
    mb = A.model_basis(model)
    other = A.ModelBasis(mb.mean[:3000], mb.basis[:9000], mb.prior_sd, mb.shape)
    with pytest.raises(InputError):                  # a pose model of another topology
        A.fit_scan(small, v, f, (pose, None), pose_model=(other, None))


def test_residual_variance_is_what_the_model_leaves_of_its_training_faces(model, ict):
    model = pca.global_model(ict_faces(ict, 12, seed=3), model.faces, 5, 11)   # one region
    mb = A.model_basis(model)
    rng = np.random.default_rng(5)
    faces = np.stack([mb.mean + (mb.basis @ (mb.prior_sd * rng.standard_normal(len(mb.prior_sd))))
                      .reshape(-1, 3) for _ in range(4)])
    assert np.max(A.residual_variance(model, faces)) < 1e-12        # in the model's span
    noisy = faces + rng.normal(0.0, 0.3, faces.shape)
    valid = np.ones(faces.shape[:2], bool)
    valid[:, :100] = False                          # measured in no face: the median
    ev = A.residual_variance(model, noisy, valid)
    assert abs(np.median(ev[100:]) - 0.09) < 0.01                                   # mm²
    assert np.allclose(ev[:100], np.median(ev[100:]))


def test_effective_measurements_counts_independent_directions():
    assert A.effective_measurements([np.ones(7), np.ones(3)]) == pytest.approx(10.0)
    assert A.effective_measurements([np.r_[100.0, 1e-3, 1e-3]]) == pytest.approx(1.0, abs=1e-3)


def test_uniform_model_error_leaves_the_surface_fit_unchanged(model):
    ms, truth, pose, z = _posed_model_face(model, 3)
    scan = A.ScanSurface(truth + np.random.default_rng(1).normal(0, 0.3, truth.shape),
                         model.faces)
    plain = A.surface_fit(ms, scan, pose)
    even = A.surface_fit(A.ModelSurface(A.model_basis(model), ms.L, model.faces,
                                        np.full(len(truth), 0.4)), scan, pose)
    assert np.allclose(plain.z, even.z, atol=1e-6) and np.allclose(plain.face, even.face,
                                                                    atol=1e-6)
