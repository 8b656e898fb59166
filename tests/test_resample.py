"""Normal ray-cast resampling (DESIGN.md §2.4)."""
import numpy as np
import pytest

from stages.errors import ScanError
from stages.geometry.mesh import boundary_vertices
from stages.registration.resample import ResampleParams, cast_normals, resample


def _subdivided(ref):
    """The reference surface with a different, denser topology (each triangle split in 4)."""
    import trimesh
    v, f = trimesh.remesh.subdivide(ref.vertices, ref.faces)
    return np.asarray(v, float), np.asarray(f, np.int64)


@pytest.mark.parametrize("method", ["paper", "refined"])
def test_unwarped_reference_resamples_to_itself(ref, method):
    r = resample(ref.vertices, ref.faces, ref.vertices, ref, ResampleParams(method=method))
    assert r.valid.all()
    np.testing.assert_allclose(r.registered, ref.vertices, atol=1e-9)
    np.testing.assert_allclose(r.distance, 0.0, atol=1e-9)
    assert (r.triangle >= 0).all() and r.barycentric.shape == (ref.n_vertices, 3)
    np.testing.assert_allclose(r.barycentric.sum(1), 1.0, atol=1e-12)


def test_registered_vertices_come_from_the_unwarped_scan(ref):
    """Triangle + barycentrics found on the warped mesh are applied to the unwarped one."""
    v, f = _subdivided(ref)
    rng = np.random.default_rng(0)
    A = np.eye(3) + rng.normal(scale=0.05, size=(3, 3))
    b = np.array([10.0, -250.0, 400.0])
    unwarped = v @ A.T + b                       # "scan frame": an affine copy
    r = resample(v, f, unwarped, ref, ResampleParams(method="paper"))
    assert r.valid.mean() > 0.999
    np.testing.assert_allclose(r.registered[r.valid], ref.vertices[r.valid] @ A.T + b, atol=1e-6)


def test_flipped_winding_and_offset_surface(ref):
    """A scan 2 mm out along the normals, triangles wound the other way: hits at t ≈ 2."""
    v, f = _subdivided(ref)
    import trimesh
    n = trimesh.Trimesh(v, f, process=False).vertex_normals
    out = v + 2.0 * n
    r = resample(out, f[:, ::-1], out, ref, ResampleParams(method="paper", max_residual=0))
    inner = ~boundary_vertices(ref.faces, ref.n_vertices)
    assert r.valid[inner].mean() > 0.99
    assert np.median(np.abs(r.distance[inner & r.valid] - 2.0)) < 0.05
    # with the residual check on, a surface 2 mm off the reference fails as a poor fit
    with pytest.raises(ScanError) as ei:
        resample(out, f, out, ref, ResampleParams(max_residual=1.25))
    assert ei.value.stage == "resample" and ei.value.reason == "poor_fit"


def test_holes_stay_missing(ref):
    v, f = _subdivided(ref)
    nose = ref.vertices[ref.landmarks[30]]
    centroid = v[f].mean(1)
    hole = np.linalg.norm(centroid - nose, axis=1) < 12.0
    r = resample(v, f[~hole], v, ref, ResampleParams(method="paper", border_distance=1.0))
    d = np.linalg.norm(ref.vertices - nose, axis=1)
    assert not r.valid[d < 10.0].any()                  # inside the hole: missing
    assert r.valid[d > 14.0].mean() > 0.999             # elsewhere: found
    assert np.isnan(r.registered[~r.valid]).all()
    assert (r.triangle[~r.valid] == -1).all()
    # filled from `fill` when given, still flagged missing
    fill = ref.vertices + 100.0
    r2 = resample(v, f[~hole], v, ref, ResampleParams(method="paper", border_distance=1.0), fill=fill)
    np.testing.assert_array_equal(r2.valid, r.valid)
    np.testing.assert_allclose(r2.registered[~r.valid], fill[~r.valid])
    r3 = resample(v, f[~hole], v, ref, ResampleParams(method="paper", border_distance=1.0),
                  fill=lambda p: p + 100.0)
    np.testing.assert_allclose(r3.registered[~r.valid], fill[~r.valid])
    # a rim vertex just beside the hole is taken from the closest point only within border_distance
    r0 = resample(v, f[~hole], v, ref, ResampleParams(method="paper", border_distance=0.0))
    assert r0.valid.sum() <= r.valid.sum()
    assert (r.kind[r.valid & ~r0.valid] == 2).all()


def test_far_surface_is_rejected_by_t_max(ref):
    v, f = _subdivided(ref)
    far = v + np.array([0.0, 0.0, 15.0])
    tri, bary, t, kind = cast_normals(far, f, ref.vertices, ref.normals, 10.0, 60.0)
    # rays whose hit along the normal is farther than t_max give nothing
    hit = tri >= 0
    assert np.all(np.abs(t[hit]) <= 10.0)
    assert hit.mean() < 0.5
    tri2, _, t2, _ = cast_normals(far, f, ref.vertices, ref.normals, 40.0, 60.0)
    assert (tri2 >= 0).mean() > hit.mean()


def test_edge_and_vertex_lines_are_not_missed(ref):
    """Lines exactly through mesh vertices (the worst case for Embree) all hit."""
    tri, bary, t, kind = cast_normals(ref.vertices, ref.faces, ref.vertices, ref.normals, 5.0, 60.0)
    assert (tri >= 0).all() and (kind == 1).all()
    np.testing.assert_allclose(t, 0.0, atol=1e-9)


def test_bad_inputs(ref):
    with pytest.raises(ScanError) as ei:
        resample(ref.vertices, np.zeros((0, 3), int), ref.vertices, ref)
    assert ei.value.stage == "resample" and ei.value.reason == "no_faces"
    far = ref.vertices + 500.0
    with pytest.raises(ScanError) as ei:
        resample(far, ref.faces, far, ref)
    assert ei.value.reason == "too_little_data"
    with pytest.raises(ValueError):
        resample(ref.vertices, ref.faces, ref.vertices[:10], ref)
    bad = ref.vertices.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        resample(bad, ref.faces, ref.vertices, ref)
    with pytest.raises(ValueError):
        ResampleParams(method="magic")
    with pytest.raises(ValueError, match="unknown"):
        ResampleParams.from_dict({"tmax": 3})


@pytest.mark.parametrize("method", ["paper", "refined"])
def test_triangles_far_from_the_reference_are_left_out_but_ids_stay(ref, method):
    """A scan whose faces start with a large sheet far from the face (a shoulder): the
    ray scene leaves it out, and every hit still names the triangle of the *whole*
    scan that carries it (registered = barycentric combination of that triangle)."""
    import trimesh

    sheet = trimesh.creation.box(extents=(300.0, 300.0, 1.0)).subdivide().subdivide()
    sv = np.asarray(sheet.vertices) + [0.0, -400.0, 0.0]
    sf = np.asarray(sheet.faces, np.int64)
    v = np.r_[sv, ref.vertices]
    f = np.r_[sf, ref.faces + len(sv)]
    r = resample(v, f, v, ref, ResampleParams(method=method))
    assert r.valid.all() and (r.triangle >= len(sf)).all()
    np.testing.assert_allclose(r.registered, ref.vertices, atol=1e-9)
    rebuilt = np.einsum("ij,ijk->ik", r.barycentric, v[f[r.triangle]])
    np.testing.assert_allclose(rebuilt, r.registered, atol=1e-9)


def test_placement_measures_the_bend_beyond_an_affine_map_and_the_squash(ref):
    """placement(): an affine copy is not bent; a 15 mm bump over the nose is bent by about
    its height (95th percentile over the face); the squash is the smallest singular value
    of the local maps."""
    from stages.registration.resample import placement

    rng = np.random.default_rng(1)
    A = np.eye(3) + rng.normal(scale=0.05, size=(3, 3))
    scan = ref.vertices @ A.T + np.array([5.0, -30.0, 200.0])
    bend, squash = placement(scan, ref.vertices)
    assert bend < 1e-6 and squash == 1.0
    nose = ref.vertices[ref.landmarks[30]]
    d2 = ((ref.vertices - nose) ** 2).sum(1)
    bumped = ref.vertices + 15.0 * np.exp(-d2 / (2 * 25.0 ** 2))[:, None] * ref.normals
    bend, _ = placement(scan, bumped)
    assert 8.0 < bend < 15.0
    local = np.tile(np.eye(4), (68, 1, 1))
    local[30, :3, :3] = np.diag([1.1, 0.3, 0.9])
    assert placement(scan, ref.vertices, local)[1] == pytest.approx(0.3)


def test_a_bent_scan_with_a_squashed_patch_is_in_the_wrong_place(ref):
    """resample(): the place check fails a registration only when both of its symptoms are
    there (the warped scan bent beyond max_bend, a landmark patch squashed below
    min_patch_scale), and never without the landmark stage's local maps or with max_bend 0."""
    from stages.geometry.mesh import vertex_normals

    v, f = _subdivided(ref)
    nose = ref.vertices[ref.landmarks[30]]
    d2 = ((v - nose) ** 2).sum(1)
    n = vertex_normals(v, f)
    scan = v - 14.0 * np.exp(-d2 / (2 * 22.0 ** 2))[:, None] * n    # a flat forehead, say
    squashed = np.tile(np.eye(4), (68, 1, 1))
    squashed[33, :3, :3] = np.diag([1.0, 0.25, 1.0])
    params = ResampleParams()
    with pytest.raises(ScanError) as e:
        resample(v, f, scan, ref, params, local=squashed)
    assert (e.value.stage, e.value.reason) == ("resample", "wrong_place")
    assert "wrong part of the scan" in e.value.message
    resample(v, f, scan, ref, params, local=np.tile(np.eye(4), (68, 1, 1)))   # not squashed
    resample(v, f, scan, ref, params)                                         # no local maps
    resample(v, f, scan, ref, ResampleParams(max_bend=0.0), local=squashed)   # check off
    resample(v, f, v, ref, params, local=squashed)                            # not bent
