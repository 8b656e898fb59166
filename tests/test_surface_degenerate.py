"""stages.geometry.surface with flat (degenerate) triangles: collinear or coincident corners,
as where registered vertices meet at a hole rim. The closest point is the nearest
point of the edge segments, exactly, and no RuntimeWarning is raised (Ericson's face
term divided by a zero area gave inf - inf; his region tests compared rounding noise)."""
import warnings

import numpy as np
import trimesh

from stages.geometry.surface import closest_on_triangles, point_to_surface


def _segment_distance(p, a, b, c):
    """Exact distance of points (n, 3) to the union of the segments ab, bc, ca."""
    best = np.full(len(p), np.inf)
    for u, w in ((a, b), (b, c), (c, a)):
        e = w - u
        t = np.clip(np.einsum("ij,ij->i", p - u, e) / np.maximum(np.einsum("ij,ij->i", e, e),
                                                                  1e-300), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (u + e * t[:, None]), axis=1))
    return best


def _flat_triangles(n, seed):
    """n triangles whose corners lie on one line (up to rounding) or coincide, in mm,
    with query points around them."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 3)) * 50.0
    d = rng.normal(size=(n, 3))
    b = a + rng.normal(size=(n, 1)) * d
    c = a + rng.normal(size=(n, 1)) * d
    c[: n // 8] = b[: n // 8]                      # two corners coincide
    b[n // 8: n // 4] = a[n // 8: n // 4]
    return a, b, c, a + rng.normal(size=(n, 3)) * 5.0


def test_flat_triangles_exact_and_no_warning():
    a, b, c, p = _flat_triangles(2000, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")             # the old code: "invalid value in add"
        q = closest_on_triangles(p, a, b, c)
    assert np.isfinite(q).all()
    np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), _segment_distance(p, a, b, c),
                               rtol=0, atol=1e-9)
    # the closest point lies on the segment union (distance from the point is realised)
    np.testing.assert_allclose(_segment_distance(q, a, b, c), 0.0, atol=1e-9)


def test_point_to_surface_with_a_flat_triangle_in_the_mesh():
    """A square (two triangles) with a flat triangle along its edge (a vertex on the
    edge's midpoint, as a fold at a rim): distances are those to the square."""
    v = np.array([[0.0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [5, 0, 0],
                  [3.7, 3.7, 0]])                                   # on the diagonal
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 4, 1], [0, 5, 2]])
    rng = np.random.default_rng(0)
    p = rng.uniform(-5, 15, size=(500, 3))
    xy = np.clip(p[:, :2], 0, 10)
    want = np.linalg.norm(np.c_[p[:, :2] - xy, p[:, 2]], axis=1)
    # turned and moved: the flat triangles are flat up to rounding only
    rot = trimesh.transformations.random_rotation_matrix(rng.random(3))[:3, :3]
    v, p = v @ rot.T + [30.0, -20.0, 70.0], p @ rot.T + [30.0, -20.0, 70.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = point_to_surface(p, v, f)
    np.testing.assert_allclose(d, want, rtol=0, atol=1e-9)


def test_non_degenerate_triangles_unchanged():
    """Ordinary triangles: the same closest points as trimesh's implementation."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(3000, 3)) * 30.0
    b, c = a + rng.normal(size=(3000, 3)) * 2.0, a + rng.normal(size=(3000, 3)) * 2.0
    p = a + rng.normal(size=(3000, 3)) * 4.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        q = closest_on_triangles(p, a, b, c)
    want = trimesh.triangles.closest_point(np.stack([a, b, c], 1), p)
    np.testing.assert_allclose(q, want, rtol=0, atol=1e-9)
