"""stages.geometry.surface: exact point-to-triangle distances, surface sampling and the
surface-error figures (DESIGN.md §4) on hand-made and synthetic faces."""
import numpy as np
import pytest

from stages.geometry.surface import closest_on_triangles, point_to_surface, sample_surface, surface_error

TRI_V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
TRI_F = np.array([[0, 1, 2]])


@pytest.mark.parametrize("point, expected", [
    ((0.2, 0.2, 3.0), 3.0),                       # face interior, above
    ((0.25, 0.25, -0.5), 0.5),                    # face interior, below
    ((-1.0, -1.0, 0.0), np.sqrt(2.0)),            # corner a
    ((3.0, 0.0, 0.0), 2.0),                       # corner b
    ((0.0, 3.0, 4.0), np.sqrt(20.0)),             # corner c
    ((0.5, -2.0, 1.0), np.sqrt(5.0)),             # edge ab
    ((-2.0, 0.5, 0.0), 2.0),                      # edge ac
    ((2.0, 2.0, 0.0), 3.0 / np.sqrt(2.0)),        # edge bc
    ((0.5, 0.5, 0.0), 0.0),                       # on edge bc
])
def test_exact_distance_by_region(point, expected):
    d = point_to_surface(np.array([point]), TRI_V, TRI_F)
    assert d.shape == (1,) and abs(d[0] - expected) < 1e-12


def test_degenerate_triangle_and_bad_input():
    v = np.array([[0.0, 0, 0], [2, 0, 0], [1, 0, 0]])    # collinear: a segment
    d = point_to_surface(np.array([[1.0, 1, 0], [3.0, 0, 0]]), v, np.array([[0, 1, 2]]))
    np.testing.assert_allclose(d, [1.0, 1.0], atol=1e-12)
    assert np.isnan(point_to_surface(np.array([[np.nan, 0, 0]]), TRI_V, TRI_F)[0])
    assert np.isinf(point_to_surface(np.zeros((2, 3)), TRI_V, np.zeros((0, 3), int))).all()
    with pytest.raises(ValueError):
        point_to_surface(np.zeros((2, 2)), TRI_V, TRI_F)


def test_matches_brute_force_on_mixed_triangle_sizes(ref):
    """The reference face plus a few huge triangles (the size classes must not miss them)."""
    rng = np.random.default_rng(1)
    big = np.array([[-300.0, -300, 40], [300, -300, 40], [0, 300, 40]])
    v = np.concatenate([ref.vertices, big])
    f = np.concatenate([ref.faces[::4], [[len(ref.vertices), len(ref.vertices) + 1,
                                          len(ref.vertices) + 2]]])
    q = ref.vertices[rng.choice(len(ref.vertices), 150)] + rng.normal(0, 8.0, (150, 3))
    q = np.concatenate([q, rng.uniform(-150, 150, (50, 3))])
    t = v[f]
    brute = np.linalg.norm(closest_on_triangles(q[:, None], t[None, :, 0], t[None, :, 1],
                                                t[None, :, 2]) - q[:, None], axis=2).min(1)
    np.testing.assert_allclose(point_to_surface(q, v, f), brute, rtol=0, atol=1e-9)
    orig = v.copy()
    point_to_surface(q, v, f)
    np.testing.assert_array_equal(v, orig)             # inputs untouched


def _plane(n=21, step=2.0):
    x, y = np.meshgrid(np.arange(n) * step, np.arange(n) * step)
    v = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.concatenate([np.c_[a, b, d], np.c_[a, d, c]])


def test_shifted_plane_normal_and_tangential():
    v, f = _plane()
    up = surface_error(v + [0, 0, 1.5], f, v, f, true_reference=v, n_samples=2000)
    assert abs(up["rms_mm"] - 1.5) < 1e-12 and abs(up["p95_mm"] - 1.5) < 1e-12
    assert abs(up["reverse_rms_mm"] - 1.5) < 1e-12 and abs(up["vertex_rms_mm"] - 1.5) < 1e-12
    # a slide along the surface: vertex-wise 3 mm, surface error only where it leaves the plane
    inner = (v[:, 0] < 30).astype(bool)
    slide = surface_error(v + [3.0, 0, 0], f, v, f, true_reference=v, n_samples=2000)
    assert abs(slide["vertex_median_mm"] - 3.0) < 1e-12
    assert slide["median_mm"] < 1e-12
    assert abs(np.mean(point_to_surface(v[inner] + [3.0, 0, 0], v, f))) < 1e-12


def test_mask_figures_count_the_missing_part_only():
    v, f = _plane()
    mask = v[:, 0] >= 20.0
    out = v.copy()
    out[mask, 2] += 2.0
    e = surface_error(out, f, v, f, mask=mask, n_samples=2000)
    assert e["n_missing"] == mask.sum()
    assert abs(e["missing_rms_mm"] - 2.0) < 1e-12
    assert abs(e["rms_mm"] - 2.0 * np.sqrt(mask.mean())) < 1e-12
    assert e["reverse_missing_rms_mm"] > 1.5 and e["reverse_rms_mm"] < e["reverse_missing_rms_mm"]


def test_shrunk_face_scores_badly_on_the_reverse_figure(ref):
    """Every vertex outside a 35 mm disc round the nose tip moved onto its nearest
    vertex inside: the output lies on the true surface (forward error 0) but covers
    only the middle of the face; the reverse figure sees it."""
    v, f = ref.vertices, ref.faces
    tip = v[ref.landmarks[30]]
    inside = np.linalg.norm(v - tip, axis=1) < 35.0
    from scipy.spatial import cKDTree

    out = v.copy()
    _, j = cKDTree(v[inside]).query(v[~inside])
    out[~inside] = v[inside][j]
    e = surface_error(out, f, v, f, true_reference=v, n_samples=2000)
    assert e["rms_mm"] < 1e-9
    assert e["reverse_rms_mm"] > 15.0 and e["reverse_p95_mm"] > 30.0
    assert e["vertex_median_mm"] > 10.0
    same = surface_error(v, f, v, f, n_samples=2000)
    assert same["rms_mm"] < 1e-9 and same["reverse_rms_mm"] < 1e-9


def test_true_face_part_and_synthetic_truth(ref):
    """n_face restricts the reverse figure to the true face (ICT vertices < 6706)."""
    import data_synth as ds

    s = ds.make_scan(2, "clean")
    t = s.truth
    e = surface_error(t["reference_vertices"], ref.faces, t["surface_vertices"], t["surface_faces"],
                      mask=~t["measured"], n_face=6706, true_reference=t["reference_vertices"],
                      n_samples=4000)
    assert e["rms_mm"] < 1e-9 and e["reverse_rms_mm"] < 1e-9 and e["vertex_rms_mm"] == 0.0
    whole = surface_error(t["reference_vertices"], ref.faces, t["surface_vertices"],
                          t["surface_faces"], n_samples=4000)
    assert whole["reverse_rms_mm"] > 10.0      # head and neck are not in the output


def test_sample_surface_uniform_by_area_and_deterministic():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 5], [3, 0, 5], [0, 2, 5]])
    f = np.array([[0, 1, 2], [3, 4, 5]])          # areas 0.5 and 3
    p, tri = sample_surface(v, f, 7000, seed=3)
    p2, tri2 = sample_surface(v, f, 7000, seed=3)
    np.testing.assert_array_equal(p, p2)
    assert p.shape == (7000, 3) and tri.dtype == np.int64
    assert abs(np.mean(tri == 1) - 3.0 / 3.5) < 0.02
    assert point_to_surface(p, v, f).max() < 1e-12
    np.testing.assert_allclose(p[tri == 0, 2], 0.0)


def test_surface_G_and_S_never_exceed_the_vertex_wise_figures(ict, ref):
    """Vertex i of the truth lies on the true surface, so the surface distance of a
    reconstructed vertex is at most its vertex-wise error: G_surface <= G, S_surface <= S;
    and a slide along the surface is not counted (G_surface clearly below G)."""
    from stages.model import pca
    from stages.model.model_quality import generalisation, specificity
    from stages.template.regions import regions_from_reference

    neutral, modes = ict
    reg = regions_from_reference(ref)
    w = np.random.default_rng(4).standard_normal((23, len(modes)))
    faces = neutral + np.einsum("nm,mvk->nvk", w, modes)
    m = pca.fit_model(faces[:20], reg.names, reg.vertex_ids, reg.weights, ref.faces, 3, 19)
    g = generalisation(m, faces[20:], None, [3], triangles=ref.faces)
    assert 0 < g["G_surface"][0] < 0.9 * g["G"][0]
    s = specificity(m, faces[:20], [3], n_samples=3, triangles=ref.faces)
    assert 0 < s["S_surface"][0] <= s["S"][0]


def test_closest_on_triangles_barycentric_names_the_closest_point():
    """The barycentric output rebuilds the closest point (flat triangles included), is
    >= 0 and sums to 1; the point is the one without it."""
    rng = np.random.default_rng(7)
    a, b, c, p = (rng.normal(size=(5000, 3)) for _ in range(4))
    c[:100] = a[:100] + 1e-9 * (b[:100] - a[:100])          # flat: collinear corners
    b[100:150] = a[100:150]                                 # two corners coincide
    q, bary = closest_on_triangles(p, a, b, c, barycentric=True)
    rebuilt = bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c
    assert np.abs(rebuilt - q).max() < 1e-12
    assert bary.min() >= 0 and np.abs(bary.sum(1) - 1).max() < 1e-12
    assert np.array_equal(q, closest_on_triangles(p, a, b, c))
    # the closest point: no sampled point of a triangle is nearer
    w = rng.dirichlet(np.ones(3), size=200)
    samples = np.einsum("sk,nkd->nsd", w, np.stack([a, b, c], 1)[:200])
    nearest = np.linalg.norm(samples - p[:200, None], axis=2).min(1)
    assert (np.linalg.norm(q[:200] - p[:200], axis=1) <= nearest + 1e-12).all()
