"""stages.geometry.nearest (k-d tree) and stages.geometry.rays (Embree first hits) against brute force."""
import numpy as np
import pytest

from stages.geometry.nearest import KDTree
from stages.geometry.rays import RayScene
from stages.registration.resample import _line_triangle


def test_kdtree_matches_brute_force_with_bound_and_k():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, (2000, 3))
    q = rng.uniform(-70, 70, (500, 3))
    d_all = np.linalg.norm(q[:, None] - pts[None], axis=2)
    tree = KDTree(pts)
    d, i = tree.query(q)
    assert i.dtype == np.int64 and d.dtype == np.float64
    assert np.array_equal(i, d_all.argmin(1))
    assert np.allclose(d, d_all.min(1))
    # nothing within the bound: index len(points), distance inf (scipy's convention)
    d, i = tree.query(q, distance_upper_bound=5.0)
    far = d_all.min(1) > 5.0
    assert far.any() and (~far).any()
    assert (i[far] == len(pts)).all() and np.isinf(d[far]).all()
    assert np.array_equal(i[~far], d_all.argmin(1)[~far])
    d, i = tree.query(q, k=4)
    assert i.shape == (500, 4)
    assert np.array_equal(np.sort(i, 1), np.sort(np.argsort(d_all, 1)[:, :4], 1))
    # approximate: never farther than (1 + eps) x the nearest
    d, _ = tree.query(q, eps=0.5)
    assert (d <= 1.5 * d_all.min(1) + 1e-9).all()
    assert tree.query(np.zeros((0, 3)))[1].shape == (0,)
    with pytest.raises(ValueError, match=r"\(n, 3\)"):
        KDTree(np.zeros((5, 2)))


def test_kdtree_in_six_dimensions_matches_brute_force():
    """The landmark stage's oriented points (position, kappa x normal): (n, 6)."""
    rng = np.random.default_rng(1)
    pts = rng.uniform(-50, 50, (1500, 6))
    q = rng.uniform(-60, 60, (300, 6))
    d_all = np.linalg.norm(q[:, None] - pts[None], axis=2)
    tree = KDTree(pts, dim=6)
    d, i = tree.query(q, distance_upper_bound=30.0)
    far = d_all.min(1) > 30.0
    assert far.any() and (~far).any()
    assert np.array_equal(i[~far], d_all.argmin(1)[~far]) and (i[far] == len(pts)).all()
    assert np.allclose(d[~far], d_all.min(1)[~far]) and np.isinf(d[far]).all()
    with pytest.raises(ValueError, match=r"\(n, 6\)"):
        KDTree(pts[:, :3], dim=6)


def test_ray_scene_first_hits_match_exact_intersection():
    rng = np.random.default_rng(1)
    # a wavy height field of triangles, rays from above and below, any direction
    x, y = np.meshgrid(np.linspace(0, 100, 41), np.linspace(0, 100, 41))
    v = np.c_[x.ravel(), y.ravel(), 5 * np.sin(x.ravel() / 9.0) * np.cos(y.ravel() / 7.0)]
    i = np.arange(40)[:, None] * 41 + np.arange(40)[None]
    i = i.ravel()
    f = np.r_[np.c_[i, i + 1, i + 42], np.c_[i, i + 42, i + 41]]
    v = np.r_[v, [[1e4, 1e4, 1e4]]]               # an unused vertex far away
    o = np.c_[rng.uniform(5, 95, (400, 2)), rng.choice([-30.0, 30.0], 400)]
    d = np.c_[rng.normal(0, 0.2, (400, 2)), -np.sign(o[:, 2])]
    d[::7] *= -1                                  # some rays point away: no hit
    hit = RayScene(v, f).first_hits(o, d)
    assert hit.dtype == np.int64 and hit.shape == (400,)
    # brute force: smallest t > 0 over all triangles
    t, _, ok = _line_triangle(np.repeat(o, len(f), 0), np.repeat(d, len(f), 0),
                              np.tile(v[f], (len(o), 1, 1)))
    t = np.where(ok & (t > 0), t, np.inf).reshape(len(o), len(f))
    truth = np.where(np.isfinite(t.min(1)), t.argmin(1), -1)
    assert (truth[::7] == -1).all() and (truth >= 0).mean() > 0.8
    assert (hit == truth).mean() > 0.99
    with pytest.raises(ValueError, match="faces"):
        RayScene(v, np.zeros((0, 3), int))


def test_ray_scene_all_hits_in_order_within_reach():
    # three stacked squares at z = 0, 10, 30; rays up from z = -5
    sq = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    v = np.concatenate([np.c_[sq, np.full(4, z)] for z in (0.0, 10.0, 30.0)])
    f = np.concatenate([np.array([[0, 1, 2], [0, 2, 3]]) + 4 * k for k in range(3)])
    scene = RayScene(v, f)
    o = np.array([[3.0, 4.0, -5.0], [6.0, 2.0, -5.0], [20.0, 20.0, -5.0]])
    d = np.tile([0.0, 0.0, 1.0], (3, 1))
    ray, tri, t = scene.all_hits(o, d, t_max=20.0)
    # rays 0 and 1 cross z = 0 and z = 10 (t = 5, 15); z = 30 is beyond reach; ray 2 misses
    assert ray.tolist() == [0, 0, 1, 1]
    assert np.all(tri // 2 == [0, 1, 0, 1])
    np.testing.assert_allclose(t, [5.0, 15.0, 5.0, 15.0], atol=1e-4)
    ray, tri, t = scene.all_hits(o[:1], d[:1], t_max=40.0)     # one ray: all three
    assert np.all(tri // 2 == [0, 1, 2]) and np.allclose(t, [5, 15, 35], atol=1e-4)
    f1, t1 = scene.first_hits_t(o[:1], d[:1], t_max=4.0)       # nothing within 4 mm
    assert f1.tolist() == [-1] and np.isinf(t1).all()
