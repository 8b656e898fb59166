"""TPS warp (DESIGN.md §2.3): interpolation, affine reproduction, inverse, input checks."""
import numpy as np
import pytest

from stages.errors import ScanError
from stages.registration.warp import TPS, WarpParams, apply_tps, fit_tps, warp


def _smooth_field(points, rng, amp=4.0):
    """A smooth random displacement (mm) of (n, 3) points."""
    k = rng.normal(size=(3, 3)) / 80.0
    ph = rng.uniform(0, 2 * np.pi, size=3)
    return amp * np.sin(points @ k + ph)


def test_interpolates_landmarks_exactly_at_lambda_zero(ref):
    rng = np.random.default_rng(1)
    p = ref.landmark_points
    q = p + _smooth_field(p, rng) + rng.normal(scale=1.0, size=p.shape)
    tps = fit_tps(q, p, lam=0.0)
    assert isinstance(tps, TPS)
    assert tps.centers.shape == (68, 3) and tps.weights.shape == (68, 3) and tps.affine.shape == (4, 3)
    np.testing.assert_allclose(apply_tps(tps, q), p, atol=1e-8)
    # the side conditions P^T W = 0 hold
    P = np.hstack([np.ones((68, 1)), q])
    np.testing.assert_allclose(P.T @ tps.weights, 0, atol=1e-9)
    # smoothing gives up exact interpolation but stays close
    sm = apply_tps(fit_tps(q, p, lam=5.0), q)
    err = np.linalg.norm(sm - p, axis=1)
    assert err.max() > 1e-3 and np.median(err) < 2.0


@pytest.mark.parametrize("lam", [0.0, 3.0])
def test_affine_displacement_is_reproduced_exactly(ref, lam):
    rng = np.random.default_rng(2)
    q = ref.landmark_points
    A = np.eye(3) + rng.normal(scale=0.1, size=(3, 3))
    b = rng.normal(scale=20.0, size=3)
    p = q @ A.T + b
    tps = fit_tps(q, p, lam=lam)
    np.testing.assert_allclose(tps.weights, 0, atol=1e-9)
    s = ref.vertices[::7]
    np.testing.assert_allclose(apply_tps(tps, s), s @ A.T + b, atol=1e-8)


def test_kernel_is_built_on_the_scan_landmarks(ref):
    """f(s) = s + sum w_i ||s - q_i|| + affine with centres q (not p): check against the formula."""
    rng = np.random.default_rng(3)
    p = ref.landmark_points
    q = p + _smooth_field(p, rng, 6.0)
    tps = fit_tps(q, p)
    np.testing.assert_array_equal(tps.centers, q)
    s = rng.normal(scale=50, size=(5, 3))
    u = np.linalg.norm(s[:, None] - q[None], axis=2)
    manual = s + np.hstack([u, np.ones((5, 1)), s]) @ np.vstack([tps.weights, tps.affine])
    np.testing.assert_allclose(apply_tps(tps, s), manual, atol=1e-9)


def test_warp_moves_scan_onto_reference_and_back(ref):
    rng = np.random.default_rng(4)
    # a "scan": the reference moved by a smooth deformation and a pose
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R *= np.sign(np.linalg.det(R))
    t = rng.normal(scale=100, size=3)
    scan = (ref.vertices + _smooth_field(ref.vertices, rng, 2.0)) @ R.T + t
    q = scan[ref.landmarks]
    before = scan.copy()
    w = warp(scan, q, ref.landmark_points, WarpParams())
    np.testing.assert_array_equal(scan, before)  # input untouched
    assert w.vertices.shape == scan.shape and w.used.all()
    np.testing.assert_allclose(w.vertices[ref.landmarks], ref.landmark_points, atol=1e-7)
    # between landmarks the warp undoes the pose and most of the deformation
    err = np.linalg.norm(w.vertices - ref.vertices, axis=1)
    assert np.median(err) < 1.0, np.median(err)
    np.testing.assert_allclose(w.to_scan(ref.landmark_points), q, atol=1e-7)


def test_low_confidence_landmarks_are_left_out(ref):
    p = ref.landmark_points
    conf = np.ones(68)
    conf[:17] = 0.1
    w = warp(p + 1.0, p + 1.0, p, WarpParams(min_confidence=0.5), confidence=conf)
    assert w.used.sum() == 51 and not w.used[:17].any()


def test_bad_inputs(ref):
    p = ref.landmark_points
    with pytest.raises(ValueError, match="coplanar"):
        fit_tps(np.c_[p[:, :2], np.zeros(68)], p)
    with pytest.raises(ValueError, match="at least 4"):
        fit_tps(p[:3], p[:3])
    with pytest.raises(ValueError, match="NaN"):
        fit_tps(np.where(np.arange(68)[:, None] == 0, np.nan, p), p)
    with pytest.raises(ValueError):
        WarpParams(lam=-1)
    with pytest.raises(ValueError, match="unknown"):
        WarpParams.from_dict({"lambda": 1})
    q = np.full((68, 3), np.nan)
    q[:5] = p[:5]
    with pytest.raises(ScanError) as ei:
        warp(ref.vertices, q, p)
    assert ei.value.stage == "warp" and ei.value.reason == "degenerate_landmarks"
    flat = p.copy()
    flat[:, 2] = 0.0
    with pytest.raises(ScanError, match="coplanar"):
        warp(ref.vertices, flat, p)


def test_per_point_smoothing(ref):
    rng = np.random.default_rng(5)
    p = ref.landmark_points
    q = p + rng.normal(scale=1.5, size=p.shape)
    exact = fit_tps(q, p, lam=np.zeros(68))
    np.testing.assert_allclose(apply_tps(exact, q), p, atol=1e-8)
    lam = np.zeros(68)
    lam[:17] = 50.0                                  # smooth only the jawline
    t = fit_tps(q, p, lam=lam)
    r = np.linalg.norm(apply_tps(t, q) - p, axis=1)
    assert r[17:].max() < 1e-8 and r[:17].max() > 1e-3
    with pytest.raises(ValueError):
        fit_tps(q, p, lam=-np.ones(68))
