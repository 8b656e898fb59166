"""stages.registration.landmarks: three-stage ICP landmarks against synthetic truth; non-faces and bad input."""
import dataclasses

import numpy as np
import pytest

from data_synth.face import data_path as synth_data_path
from stages.geometry import icp
from stages.errors import ScanError
from stages.registration.landmarks import VERSION, LandmarkParams, LandmarkResult, find_landmarks


@pytest.fixture(scope="module")
def ict():
    """All of ict_synth_identity.npz (neutral, faces, identity_modes; 11248 vertices)."""
    with synth_data_path("ict_synth_identity.npz").open("rb") as fh:
        d = np.load(fh)
        return {k: d[k].astype(np.float64 if k != "faces" else np.int64) for k in d.files}


def _front_scan(ict, ref, seed, rotation_deg, noise=0.2):
    """A crude front 'scan' of a random ICT identity: the triangles facing +z in the
    neutral frame, range noise, then an arbitrary similarity. Truth landmarks go along."""
    rng = np.random.default_rng(seed)
    w = rng.standard_normal(len(ict["identity_modes"]))
    v = ict["neutral"] + np.tensordot(w, ict["identity_modes"], 1)
    f = ict["faces"]
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    f = f[fn[:, 2] > 0.15 * np.linalg.norm(fn, axis=1)]
    v = v + rng.normal(0, noise, v.shape)
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    truth = v[ref.landmarks]
    v, f = v[used], remap[f]
    T = icp.similarity_matrix(rng.uniform(0.9, 1.1),
                              icp.rotation_from_vector(np.deg2rad(rotation_deg)),
                              rng.uniform(-500, 500, 3))
    return icp.apply_transform(T, v), f, icp.apply_transform(T, truth)


def _check_result(r, ref):
    assert isinstance(r, LandmarkResult)
    assert r.landmarks.shape == (68, 3) and r.residual.shape == (68,)
    assert r.local.shape == (68, 4, 4) and r.rigid.shape == r.affine.shape == (4, 4)
    assert ((r.confidence >= 0) & (r.confidence <= 1)).all()
    assert (r.residual >= 0).all() and np.isfinite(r.landmarks).all()
    # q_i = T_a,i T_a T_r p_i (DESIGN.md 2.2), p_i on the reference deformed by the
    # expression prior's weights (stage 2b; none: the reference itself)
    p = ref.landmark_points if r.reference_landmarks is None else r.reference_landmarks
    if len(r.expression_weights):             # the prior moved them, by at most its offsets
        d = np.linalg.norm(r.reference_landmarks - ref.landmark_points, axis=1)
        off = np.tensordot(r.expression_weights, ref.extras["expression_modes"], axes=1)
        assert (d <= np.linalg.norm(off[ref.landmarks], axis=1) + 1e-6).all()
    P = np.c_[p, np.ones(68)]
    q = np.einsum("lij,lj->li", r.local @ (r.affine @ r.rigid), P)[:, :3]
    assert np.allclose(q, r.landmarks, atol=1e-6)


def test_synthetic_realistic_scan(ref):
    from data_synth import make_scan
    from stages.registration.cleanup import cleanup

    sc = make_scan(7, "realistic")
    cl = cleanup(sc.vertices, sc.faces)
    r = find_landmarks(cl.vertices, cl.faces, ref)
    _check_result(r, ref)
    err = np.linalg.norm(r.landmarks - sc.truth["landmarks"], axis=1)
    assert np.median(err[17:]) < 3.0, err[17:]
    assert np.percentile(err[17:], 90) < 8.0
    assert np.median(err[:17]) < 10.0
    assert 0.9 < r.scale < 1.1 and r.rms < 1.5 and r.inlier_fraction > 0.25
    # the local stage helps: better than the global affine alone
    g = icp.apply_transform(r.affine @ r.rigid, ref.landmark_points)
    assert np.median(err[17:]) < np.median(np.linalg.norm(g - sc.truth["landmarks"], axis=1)[17:])
    # deterministic
    r2 = find_landmarks(cl.vertices, cl.faces, ref)
    assert np.array_equal(r.landmarks, r2.landmarks)


@pytest.mark.parametrize("seed,rotation", [(11, [10.0, 170.0, 60.0]), (12, [-80.0, 20.0, -30.0])])
def test_any_orientation(ict, ref, seed, rotation):
    """Arbitrary scanner frames (not only the synthetic scanner's): upside down, sideways."""
    v, f, truth = _front_scan(ict, ref, seed, rotation)
    r = find_landmarks(v, f, ref)
    _check_result(r, ref)
    err = np.linalg.norm(r.landmarks - truth, axis=1)
    assert np.median(err[17:]) < 3.0, err[17:]


def _sphere(radius=90.0, n=40000):
    import trimesh
    s = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


def test_sphere_is_not_a_face(ref):
    v, f = _sphere()
    with pytest.raises(ScanError) as e:
        find_landmarks(v, f, ref)
    assert e.value.stage == "landmarks" and e.value.reason == "not_a_face"
    # an open cap of a sphere (what a range scanner sees of a ball)
    keep = (v[f][:, :, 2] > -20).all(1)
    with pytest.raises(ScanError) as e:
        find_landmarks(v, f[keep], ref)
    assert e.value.reason == "not_a_face"


def test_box_is_not_a_face(ref):
    import trimesh
    b = trimesh.creation.box((150.0, 200.0, 120.0)).subdivide_to_size(3.0)
    v, f = np.asarray(b.vertices), np.asarray(b.faces)
    with pytest.raises(ScanError) as e:
        find_landmarks(v, f, ref)
    assert e.value.reason == "not_a_face"
    front = b.face_normals[:, 2] > -0.5                     # open at the back
    with pytest.raises(ScanError) as e:
        find_landmarks(v, f[front], ref)
    assert e.value.reason == "not_a_face"


def test_part_of_a_face_is_too_little_data_not_a_non_face(ref, ict):
    """A crop round the nose (under 20% of the reference matches) is a part of a face
    (the reference explains the scan under it): too_little_data, not not_a_face."""
    v, f, truth = _front_scan(ict, ref, 3, [0.0, 0.4, 0.0])
    keep = np.linalg.norm(v - truth[30], axis=1) < 38.0
    with pytest.raises(ScanError) as e:
        find_landmarks(v, f[keep[f].all(1)], ref)
    assert e.value.reason == "too_little_data", e.value.message
    assert "of the scan under it" in e.value.message


def test_head_with_its_face_cut_away_is_too_little_data(ref):
    """A realistic head scan with all of the face but a chin patch removed is never
    registered. With the start search's yaws and pitches to +-45/+-20 (landmarks v11)
    every start failed in the landmark stage, the error the plausible fit's (too
    little data), not an implausible start's (scaled to a bound); with yaws to +-67.5
    and pitches to +-30 (v12, for faces turned 60 degrees from the scanner) a start
    lays the reference, shrunk to 0.83, ~140 mm off on what is left of the head, and
    the resample stage fails it (``poor_fit``, the warped scan 2 mm off)."""
    from stages.registration.register import register

    from scipy.spatial import cKDTree

    from data_synth import make_scan
    from stages.registration.cleanup import cleanup

    sc = make_scan(1001, "realistic")
    truth = sc.truth["reference_vertices"]
    d, nearest = cKDTree(truth).query(sc.vertices)
    chin = truth[ref.landmarks[8]]
    keep_ref = np.argsort(np.linalg.norm(truth - chin, axis=1))[: int(0.1 * len(truth))]
    keep = (d >= 3.0) | np.isin(nearest, keep_ref)
    cl = cleanup(sc.vertices, sc.faces[keep[sc.faces].all(1)])
    with pytest.raises(ScanError) as e:
        register(cl.vertices, cl.faces, ref)
    assert (e.value.stage, e.value.reason) in {("landmarks", "too_little_data"),
                                               ("resample", "poor_fit")}, e.value


def test_random_mesh_and_plane_are_not_faces(ref):
    rng = np.random.default_rng(0)
    v = rng.uniform(-100, 100, (3000, 3))
    f = rng.integers(0, 3000, (6000, 3))
    with pytest.raises(ScanError) as e:
        find_landmarks(v, f, ref)
    assert e.value.reason == "not_a_face"
    from scipy.spatial import Delaunay
    xy = np.mgrid[0:150:1.5, 0:200:1.5].reshape(2, -1).T
    v = np.c_[xy, rng.normal(0, 5, len(xy))]
    with pytest.raises(ScanError) as e:
        find_landmarks(v, Delaunay(xy).simplices, ref)
    assert e.value.reason == "not_a_face"


def test_bad_input(ict, ref):
    v, f, _ = _front_scan(ict, ref, 3, [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        find_landmarks(v[:, :2], f, ref)
    with pytest.raises(ValueError, match=r"\(m, 3\)"):
        find_landmarks(v, f[:, :2], ref)
    with pytest.raises(ValueError, match="integer"):
        find_landmarks(v, f.astype(float), ref)
    with pytest.raises(TypeError, match="Reference"):
        find_landmarks(v, f, "reference")
    with pytest.raises(TypeError, match="LandmarkParams"):
        find_landmarks(v, f, ref, params={})
    bad = v.copy()
    bad[5] = np.nan
    with pytest.raises(ScanError) as e:
        find_landmarks(bad, f, ref)
    assert e.value.reason == "nan"
    with pytest.raises(ScanError) as e:
        find_landmarks(v, np.r_[f, [[0, 1, len(v)]]], ref)
    assert e.value.reason == "bad_faces"
    with pytest.raises(ScanError) as e:                      # a few triangles only
        find_landmarks(v[:300], f[(f < 300).all(1)], ref)
    assert e.value.reason == "too_little_data"
    with pytest.raises(ScanError) as e:                      # metres read as millimetres
        find_landmarks(v / 1000.0, f, ref)
    assert e.value.reason == "units"


def test_params_roundtrip_and_version():
    p = LandmarkParams(patch_radius=12.0, init_yaws=[-30.0, 0.0, 30.0])
    assert p.init_yaws == (-30.0, 0.0, 30.0)
    d = p.to_dict()
    assert isinstance(d["init_yaws"], list)
    assert LandmarkParams.from_dict(d) == p
    with pytest.raises(ValueError, match="unknown"):
        LandmarkParams.from_dict({"nope": 1})
    with pytest.raises(ValueError, match="patch_radius"):
        LandmarkParams(patch_radius=-1.0)
    assert isinstance(VERSION, str) and VERSION
    assert dataclasses.is_dataclass(LandmarkResult)


def test_optional_refinements_run_and_stay_accurate(ict, ref):
    """The non-default options (coarse-to-fine patches, restarts, point-to-point start
    search, coverage-weighted regularisation) give valid, accurate results too."""
    v, f, truth = _front_scan(ict, ref, 13, [5.0, -20.0, 10.0])
    p = LandmarkParams(pre_patch_radii=(25.0,), max_restarts=1, restart_best=True,
                       init_point_weight=0.5, coverage_power=1.0, rank_on_inner=True,
                       init_halving=False)
    r = find_landmarks(v, f, ref, p)
    _check_result(r, ref)
    err = np.linalg.norm(r.landmarks - truth, axis=1)
    assert np.median(err[17:]) < 3.0


def test_neighbour_blending_and_affine_sample_options(ict, ref):
    """Blending of the local affines (blend_sigma) and the inner-face affine sample
    can be switched off; every setting gives valid, accurate results; bad values raise."""
    v, f, truth = _front_scan(ict, ref, 14, [-5.0, 15.0, -8.0])
    errs = []
    for p in (LandmarkParams(), LandmarkParams(blend_sigma=0.0, affine_inner_fraction=-1.0),
              LandmarkParams(blend_sigma=20.0, blend_self=3.0, affine_inner_fraction=0.5),
              LandmarkParams(local_normal_weight=0.0, blend_sigma=7.0)):   # landmarks v9
        r = find_landmarks(v, f, ref, p)
        _check_result(r, ref)
        errs.append(np.median(np.linalg.norm(r.landmarks - truth, axis=1)[17:]))
    assert max(errs) < 3.0, errs
    with pytest.raises(ValueError, match="blend_sigma"):
        LandmarkParams(blend_sigma=-1.0)
    with pytest.raises(ValueError, match="blend_self"):
        LandmarkParams(blend_self=0.0)
    with pytest.raises(ValueError, match="local_normal_weight"):
        LandmarkParams(local_normal_weight=-1.0)


def test_oriented_correspondences_pair_points_of_the_same_orientation():
    """The local stage's oriented matching (local_normal_weight kappa): on a cylinder of
    radius 10 mm, a point on the surface at 0 degrees carrying the normal of the 20-degree
    line pairs with the nearest vertex in space when kappa is 0 (stages.geometry.icp.match) and
    with a vertex of its own orientation (within 5 degrees) when kappa is large; a point
    beyond local_max_distance, or whose normal is more than max_angle off, is rejected."""
    from stages.registration.landmarks._local import _oriented_match, _oriented_tree

    ang = np.deg2rad(np.arange(-60.0, 61.0, 2.5))
    ys = np.arange(-10.0, 10.1, 2.5)
    A, Y = np.meshgrid(ang, ys, indexing="ij")
    v = np.stack([10 * np.sin(A), Y, 10 * np.cos(A)], -1).reshape(-1, 3)
    nrm = v * [1.0, 0.0, 1.0] / 10.0
    na, ny = len(ang), len(ys)
    idx = np.arange(na * ny).reshape(na, ny)
    q = np.c_[idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()]
    r = np.c_[idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()]
    target = icp.build_target(v, np.r_[q, r], normals=nrm)
    t20 = np.deg2rad(20.0)
    pts = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 25.0], [0.0, 0.0, 10.0]])
    pn = np.array([[np.sin(t20), 0.0, np.cos(t20)], [np.sin(t20), 0.0, np.cos(t20)],
                   [0.0, 1.0, 0.0]])
    m0 = icp.match(target, pts[:1], pn[:1], k_median=np.inf, max_angle_deg=45.0)
    assert m0.inlier[0] and abs(target.normals[m0.index[0]][0]) < 1e-9     # 0 degrees
    p = LandmarkParams(local_normal_weight=30.0, local_max_distance=10.0, max_angle=45.0)
    m = _oriented_match(target, _oriented_tree(target, p.local_normal_weight), pts, pn, p)
    got = np.rad2deg(np.arctan2(*target.normals[m.index[0], [0, 2]]))
    assert m.inlier[0] and abs(got - 20.0) <= 5.0, got
    assert abs(m.residual[0]) < 1.0 and m.distance[0] > 1.0
    assert not m.inlier[1] and not m.inlier[2]     # 15 mm off; normal 90 degrees off
    with pytest.raises(ValueError, match="affine_points"):
        LandmarkParams(affine_points=0)


def test_geodesic_patches_do_not_cross_the_mouth_or_eyes(ref):
    """Patches measured along the reference surface stop at the mouth and eye openings:
    the upper inner lip's patch holds no lower-inner-lip vertex, while a ball of the
    same radius in space reaches across; from an upper lid to its lower lid the path
    goes round the eye corner."""
    from stages.registration.landmarks._local import _geodesic_from_landmarks, _patches

    rng = np.random.default_rng(0)
    geo = _geodesic_from_landmarks(ref, 20.0)
    assert geo.shape == (68, ref.n_vertices)
    lm = ref.landmarks
    # along the surface never shorter than straight through space
    assert (geo[np.arange(68), lm] == 0).all()
    straight = np.linalg.norm(ref.vertices[None] - ref.landmark_points[:, None], axis=2)
    fin = np.isfinite(geo)
    assert (geo[fin] >= straight[fin] - 1e-9).all()
    ids_g, grp_g = _patches(ref, 20.0, 10 ** 6, rng, geo)
    ids_e, grp_e = _patches(ref, 20.0, 10 ** 6, rng)
    for upper, lower in ((62, 66), (61, 67), (63, 65)):   # inner lips, 1 mm apart in space
        assert straight[upper, lm[lower]] < 2.0 and geo[upper, lm[lower]] > 20.0
        assert lm[lower] not in ids_g[grp_g == upper]
        assert lm[lower] in ids_e[grp_e == upper]
    for upper, lower in ((43, 47), (38, 40)):               # lids: round the eye corner
        assert geo[upper, lm[lower]] > 2 * straight[upper, lm[lower]]
    with pytest.raises(ValueError, match="patch_metric"):
        LandmarkParams(patch_metric="manhattan")
    with pytest.raises(ValueError, match="jaw_base"):
        LandmarkParams(jaw_base="local")


def test_two_sided_rank_rejects_a_shrunk_face(ref):
    """The scan side of the start ranking: the reference fitted onto itself explains
    the whole scan under it; the reference shrunk to 0.75 onto the forehead explains
    much less (its own nose and eyes are not where the scan's are)."""
    from scipy.spatial import cKDTree

    from stages.registration.landmarks._start import _scan_side_fraction
    from stages.geometry.mesh import boundary_vertices

    p = LandmarkParams()
    v, n = ref.vertices, ref.normals
    args = (v[::4], n[::4], cKDTree(v), n, boundary_vertices(ref.faces, len(v)), p)
    assert _scan_side_fraction(np.eye(4), *args) > 0.95
    forehead = ref.vertices[ref.landmarks[27]] + [0.0, 40.0, 0.0]
    T = icp.similarity_matrix(0.75, np.eye(3), 0.25 * forehead)
    assert _scan_side_fraction(T, *args) < 0.6


def test_open_jaw_is_followed(ref):
    """The reference with ICT's jawOpen at 0.3 (a 12 mm gap between the inner lips) as a
    scan: the lower lip's landmarks follow it (the patches are geodesic and the local
    stage keeps its far matches); with the k x median rejection inside the patches
    (and the expression prior off, which would open the reference)
    they stay shut, about 11 mm off."""
    from pipeline.reference import load_blendshapes

    names, modes = load_blendshapes()
    v = ref.vertices + 0.3 * modes[list(names).index("jawOpen")]
    truth = v[ref.landmarks]
    assert np.linalg.norm(truth[62] - truth[66]) > 10.0
    err = np.linalg.norm(find_landmarks(v, ref.faces, ref).landmarks - truth, axis=1)
    assert err[55:60].max() < 2.5 and err[64:68].max() < 2.5, err[55:68]
    shut = find_landmarks(v, ref.faces, ref, LandmarkParams(local_k_median=3.0,
                                                            expression_iterations=0))
    assert np.linalg.norm(shut.landmarks - truth, axis=1)[55:60].max() > 8.0


def test_doubted_first_fit_sends_the_next_hypotheses_through(ref):
    """realistic-21-0000 of `mfm synth --seed 21` (yawed 27°, pitched -14°, four dropouts):
    the best starts of every direction group lay the reference ~100 mm off (a face
    turned onto the cheek; its warp then failed `poor_fit` in resample); its
    two-sided score is low, so every start is ranked and more are fitted: the best
    two-sided fit is the face, inner-51 landmarks within 3 mm (median) of the truth
    (with ``wide_restarts=0``, as in landmarks v8: ~100 mm)."""
    from data_synth import make_scan
    from data_synth.database import scan_seed
    from stages.registration.cleanup import cleanup

    sc = make_scan(scan_seed(21, 0), "realistic")
    cl = cleanup(sc.vertices, sc.faces)
    truth = sc.truth["landmarks"]
    r = find_landmarks(cl.vertices, cl.faces, ref)
    assert np.median(np.linalg.norm(r.landmarks - truth, axis=1)[17:]) < 3.0


def test_wide_search_skips_starts_that_repeat_a_fitted_one():
    """``distinct_starts``: a candidate whose pose moves the sample points < tol_mm
    (mean) from a start already fitted on the same target repeats that fit and is
    dropped; one farther off, on the other target, or with tol 0 is kept."""
    from stages.registration.landmarks._global import distinct_starts

    pts = np.random.default_rng(0).uniform(-60, 60, (200, 3))
    a, b = object(), object()                       # two targets (normal orientations)

    def pose(shift_mm=0.0, deg=0.0):
        T = np.eye(4)
        T[:3, :3] = icp.rotation_from_vector(np.array([0.0, 0.0, np.deg2rad(deg)]))
        T[:3, 3] = [shift_mm, 0.0, 0.0]
        return T

    fitted = [(0.3, pose(), a)]
    cands = [(0.29, pose(1.0), a),          # 1 mm off: the same hypothesis
             (0.28, pose(0.0, 10.0), a),    # turned 10 degrees: a new one
             (0.27, pose(0.5, 10.2), a),    # repeats the one just kept
             (0.26, pose(1.0), b),          # the other target: new
             (0.25, pose(5.0), a)]          # 5 mm off: new
    kept = distinct_starts(cands, fitted, pts, 2.0)
    assert [c[0] for c in kept] == [0.28, 0.26, 0.25]
    assert len(distinct_starts(cands, fitted, pts, 0.0)) == len(cands)
    with pytest.raises(ValueError, match="same_start_mm"):
        LandmarkParams(same_start_mm=-1.0)


def test_free_space_fraction_counts_points_in_front_of_the_surface(ref):
    """``_free_space_fraction``: the reference itself as the scan, seen along its mean
    normal: its own vertices lie on the surface (~0); the same vertices 10 mm towards
    the scanner float in free space (every one facing the scanner: the fraction is
    the facing share), 10 mm behind it they are only hidden (0)."""
    from stages.geometry.rays import RayScene
    from stages.registration.landmarks._start import _free_space_fraction

    target = icp.build_target(ref.vertices, ref.faces)
    scene = RayScene(ref.vertices, ref.faces)
    view = target.normals.mean(0)
    view /= np.linalg.norm(view)
    pts, nrm = ref.vertices[::5], ref.normals[::5]
    facing = float(np.mean(nrm @ view > 0.3))
    assert facing > 0.5
    assert _free_space_fraction(pts, nrm, target, scene, 5.0) < 0.01
    assert _free_space_fraction(pts + 10.0 * view, nrm, target, scene, 5.0) > 0.9 * facing
    assert _free_space_fraction(pts - 10.0 * view, nrm, target, scene, 5.0) < 0.01
    with pytest.raises(ValueError, match="free_space_weight"):
        LandmarkParams(free_space_weight=-1.0)


def test_face_turned_sixty_degrees_from_the_scanner(ref):
    """turned-30-0058 of `mfm synth --profile turned --seed 30` (yaw 57°, pitch 17°: the
    far cheek and the far side of the nose unseen): with the start search's yaws and
    pitches up to +-45/+-20 (landmarks v11) no start came near the face and every fit
    shrank the reference onto the cheek (`not_a_face`, scaled 0.70); the turned-face
    search (yaws to +-67.5, pitches to +-30) finds it, inner-51 within 3 mm (median),
    and without it the scan still fails."""
    from data_synth import make_scan
    from data_synth.database import scan_seed
    from stages.registration.cleanup import cleanup

    sc = make_scan(scan_seed(30, 58), "turned")
    assert abs(sc.meta["pose"]["yaw"]) > 55
    cl = cleanup(sc.vertices, sc.faces)
    r = find_landmarks(cl.vertices, cl.faces, ref)
    assert np.median(np.linalg.norm(r.landmarks - sc.truth["landmarks"], axis=1)[17:]) < 3.0
    with pytest.raises(ScanError):
        find_landmarks(cl.vertices, cl.faces, ref, LandmarkParams(turned_search=False))
