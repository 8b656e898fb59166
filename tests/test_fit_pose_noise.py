"""Fit of a scan's surface (issue 30): a piece of a face is also tried moved sideways from
its landmark start (a piece can fit closely in more than one place), a start unusual
under the prior is searched beside, and a scan measured wrongly over most of the face
(rough there) leans on its clean part."""
from dataclasses import replace

import numpy as np
import pytest

import stages.applications as A
from helpers import ict_faces, random_pose
from stages.geometry.icp import rotation_from_vector
from stages.geometry.mesh import vertex_normals
from stages.geometry.procrustes import apply_similarity
from stages.template.regions import regions_from_reference


@pytest.fixture(autouse=True)
def one_blas_thread():
    """One BLAS thread, as the commands run in a build's workers: small solves on a shared
    machine are several times slower with many."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        yield


@pytest.fixture(scope="module")
def model(ict, ref):
    """The 5 x 5 model of 60 ICT faces through the model builder."""
    from pipeline import modelbuild as mb

    faces = ict_faces(ict, 60, seed=1)
    rng = np.random.default_rng(2)
    posed = np.stack([apply_similarity(f, *random_pose(rng)) for f in faces])
    return mb.build_from_arrays(posed, None, regions_from_reference(ref), ref,
                                {"chunk": 30, "fill_rounds": 1, "qc": False})["model"]


def _face(model, seed, scale=1.0):
    """(ModelSurface, face (V, 3) model frame, posed truth (V, 3), pose) of a model face
    with parameters z ~ N(0, I) · scale."""
    mb = A.model_basis(model)
    ms = A.ModelSurface(mb, A.prior_root(mb, None), model.faces)
    rng = np.random.default_rng(seed)
    z = rng.standard_normal(mb.basis.shape[1]) * scale
    pose = (1.05, rotation_from_vector(rng.normal(0, 0.4, 3)), rng.uniform(-300, 300, 3))
    local = ms.face(z)
    return ms, local, apply_similarity(local, *pose), pose


def _piece(vertices, faces, keep):
    f = faces[keep[faces].all(1)]
    used = np.zeros(len(vertices), bool)
    used[f.ravel()] = True
    return vertices[used], (np.cumsum(used) - 1)[f]


def _vertex_median(face, truth):
    return float(np.median(np.linalg.norm(face - truth, axis=1)))


def test_start_shifts_move_the_model_sideways_in_its_own_frame(model):
    from stages.applications._fit import start_shifts

    ms, local, truth, (s, R, t) = _face(model, 5)
    shifted = start_shifts((s, R, t), 30.0)
    assert [n for n, _, _ in shifted] == ["landmarks shifted +30 mm sideways",
                                          "landmarks shifted -30 mm sideways"]
    for (_, pose, z), sign in zip(shifted, (1.0, -1.0)):
        moved = apply_similarity(ms.mean, *pose) - apply_similarity(ms.mean, s, R, t)
        assert z is None and np.allclose(moved, sign * 30.0 * s * R[:, 0], atol=1e-9)
    assert start_shifts((s, R, t), 0.0) == []


@pytest.mark.parametrize("seed", [6, 8])
def test_a_half_face_is_also_tried_beside_its_landmark_start(model, seed):
    ms, local, truth, pose = _face(model, seed)
    noisy = truth + np.random.default_rng(0).normal(0, 0.2, len(truth))[:, None] * \
        vertex_normals(truth, model.faces)
    v, f = _piece(noisy, model.faces, local[:, 0] > 5.0)          # the right half missing
    s, R, t = pose
    start = ((s * 0.97, rotation_from_vector([0.03, -0.02, 0.02]) @ R, t + [3.0, -2.0, 2.0]),
             None)
    res = A.fit_scan(model, v, f, start)
    names = [h["name"] for h in res.hypotheses]
    assert res.plausible_start and "landmarks" in names
    assert {"landmarks shifted +30 mm sideways", "landmarks shifted -30 mm sideways"} & set(names)
    assert not any(n.startswith("search") for n in names)         # no full search: cheap
    assert _vertex_median(res.face, truth) < 1.0
    whole = A.fit_scan(model, noisy, model.faces, start)           # a whole face: not tried
    assert [h["name"] for h in whole.hypotheses] == ["landmarks"]


def test_a_start_unusual_under_the_prior_is_searched_beside_and_kept(model):
    # a face far out in the prior (fitted chi2 56 with 25 dof: p 4e-4, plausible but doubtful)
    ms, local, truth, pose = _face(model, 11, scale=1.8)
    fit = A.surface_fit(ms, A.ScanSurface(truth, model.faces), pose)
    assert A.plausible(fit) and fit.p < A._fit.DOUBT_P
    res = A.fit_scan(model, truth, model.faces, (pose, None))
    assert res.plausible_start and any(h["name"].startswith("search") for h in res.hypotheses)
    assert _vertex_median(res.face, truth) < 0.5


def _rough_scan(model, seed):
    """(ModelSurface, truth, pose, ScanSurface, clean (V,) bool): a model face of which 20%
    is measured right (blobs, 0.1 mm noise) and the rest wrongly: 25 smooth bumps (4-8 mm,
    12-25 mm wide) plus 1.5 mm noise along the normal."""
    ms, local, truth, pose = _face(model, seed)
    rng = np.random.default_rng(seed)
    n = vertex_normals(truth, model.faces)
    clean = np.zeros(len(local), bool)
    while clean.mean() < 0.2:
        clean |= np.linalg.norm(local - local[rng.integers(len(local))], axis=1) < \
            rng.uniform(8, 15)
    cen = local[rng.choice(np.flatnonzero(~clean), 25)]
    amp = rng.uniform(4, 8, 25) * rng.choice([-1, 1], 25)
    wid = rng.uniform(12, 25, 25)
    bump = 8 * np.tanh((amp * np.exp(-0.5 * ((local[:, None] - cen[None]) ** 2).sum(-1)
                                     / wid ** 2)).sum(1) / 8)
    off = np.where(clean, rng.normal(0, 0.1, len(local)), bump + rng.normal(0, 1.5, len(local)))
    return ms, truth, pose, A.ScanSurface(truth + off[:, None] * n, model.faces), clean


def test_a_rough_part_of_the_scan_weighs_little(model):
    out = []
    for seed in range(1, 9):      # ~0.4 s each
        ms, truth, pose, scan, clean = _rough_scan(model, seed)
        assert scan.noisy_share > 0.5
        assert np.median(scan.noise[~clean]) > 3 * np.median(scan.noise[clean])
        start = (pose[0], pose[1], pose[2] + [3.0, -2.0, 2.0])
        fits = [A.surface_fit(ms, scan, start, None, replace(A.SurfaceFitParams(), noise_power=p))
                for p in (A.SurfaceFitParams.noise_power, 0.0)]
        out.append([float(np.sqrt(np.mean(np.sum((f.face - truth) ** 2, 1)))) for f in fits])
    weighted, flat = np.array(out).T
    # median 1.3 mm against 3.5 with one noise level; better on 7 of the 8 faces
    assert np.median(weighted) < 0.5 * np.median(flat) and np.sum(weighted < flat) >= 6, out


def test_a_scan_with_one_noise_level_is_fitted_as_before(model):
    ms, local, truth, pose = _face(model, 9)
    n = vertex_normals(truth, model.faces)
    rng = np.random.default_rng(0)
    for sd in (0.1, 1.0):
        even = A.ScanSurface(truth + rng.normal(0, sd, len(local))[:, None] * n, model.faces)
        assert even.noisy_share < 0.25
        start = (pose[0], pose[1], pose[2] + [3.0, -2.0, 2.0])
        a = A.surface_fit(ms, even, start)
        b = A.surface_fit(ms, even, start, None, replace(A.SurfaceFitParams(), noise_power=0.0))
        assert np.array_equal(a.face, b.face)
