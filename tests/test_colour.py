"""The colour stage and colour maths (issue 27 item 2): CIEDE2000 against Sharma et al.'s
test data, the map-back across UV seams, bilinear texels, the stage on registered
synthetic scans against the true albedo, invalid vertices never coloured, the
exposure normalisation."""
import numpy as np
import pytest

import data_synth as ds
from pipeline.io import read_colour, read_mesh
from stages.errors import ScanError
from stages.model import colour as MC
from stages.registration import colour as RC
from stages.registration.cleanup import CleanupParams, cleanup
from stages.registration.register import register

# Sharma, Wu & Dalal (2005), Table 1: (Lab1, Lab2, ΔE00)
SHARMA = [((50, 2.6772, -79.7751), (50, 0, -82.7485), 2.0425),
          ((50, 3.1571, -77.2803), (50, 0, -82.7485), 2.8615),
          ((50, 2.8361, -74.0200), (50, 0, -82.7485), 3.4412),
          ((50, 0, 0), (50, -1, 2), 2.3669),
          ((50, 2.49, -0.001), (50, -2.49, 0.0009), 7.1792),
          ((50, 2.49, -0.001), (50, -2.49, 0.0011), 7.2195),
          ((50, 2.5, 0), (73, 25, -18), 27.1492),
          ((50, 2.5, 0), (61, -5, 29), 22.8977),
          ((50, 2.5, 0), (56, -27, -3), 31.9030),
          ((50, 2.5, 0), (58, 24, 15), 19.4535),
          ((60.2574, -34.0099, 36.2677), (60.4626, -34.1751, 39.4387), 1.2644)]


def test_ciede2000_sharma_and_conversions():
    a = np.array([s[0] for s in SHARMA], float)
    b = np.array([s[1] for s in SHARMA], float)
    want = np.array([s[2] for s in SHARMA])
    assert np.allclose(MC.ciede2000(a, b), want, atol=1e-4)
    assert np.allclose(MC.ciede2000(b, a), want, atol=1e-4)          # symmetric
    x = np.random.default_rng(0).random((500, 3))
    assert np.allclose(MC.lab_to_srgb(MC.srgb_to_lab(x)), x, atol=1e-9)
    assert np.allclose(MC.srgb_to_lab([1, 1, 1]), [100, 0, 0], atol=1e-6)
    assert np.allclose(MC.linear_to_srgb(MC.srgb_to_linear(x)), x, atol=1e-12)
    for space in MC.SPACES:
        assert np.allclose(MC.from_space(MC.to_space(x, space), space), x, atol=1e-9)


def test_map_back_takes_the_scan_triangle_across_a_uv_seam():
    # a square of two triangles; the second triangle's corners are duplicates (a UV seam)
    raw = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 0], [1, 1, 0], [0, 1, 0.]])
    raw_faces = np.array([[0, 1, 2], [3, 4, 5]])
    uv = np.array([[0, 0], [0.4, 0], [0.4, 0.4], [0.6, 0.6], [1, 1], [0.6, 1]])
    # cleanup merged the duplicates: 4 vertices, kept_vertex_ids into the raw ones
    kept = np.array([0, 1, 2, 5])
    cfaces = np.array([[0, 1, 2], [2, 3, 0]])            # the second face rotated
    valid = np.array([True, True])
    tri = np.array([0, 1])
    bary = np.array([[0.2, 0.3, 0.5], [0.5, 0.3, 0.2]])
    corners, b, matched = RC.map_back(valid, tri, bary, cfaces, kept, raw, raw_faces)
    assert matched.all()
    assert list(corners[1]) == [3, 4, 5]
    # the same point: cleaned corners (2, 3, 0) = raw positions (2, 5, 0) = (4, 5, 3)
    assert np.allclose(b[1], [0.2, 0.5, 0.3])
    p_clean = bary[1] @ raw[kept[cfaces[1]]]
    assert np.allclose(b[1] @ raw[corners[1]], p_clean)
    img = np.random.default_rng(1).random((16, 16, 3))
    res = RC.colour(valid, corners, b, matched, uv=uv, image=img)
    assert res.valid.all() and res.n_seam == 0
    assert np.allclose(res.colour[1], RC.bilinear(img, (b[1] @ uv[corners[1]])[None])[0],
                       atol=1e-6)
    # without the match the merged corners straddle the seam: invalid, never a wrong colour
    c2, b2, m2 = RC.map_back(valid, tri, bary, cfaces, kept, raw, raw_faces, match=False)
    m2[1] = False                          # as if triangle 1 were not among the scan's
    res2 = RC.colour(valid, c2, b2, m2, uv=uv, image=img)
    assert res2.n_seam == 1 and not res2.valid[1] and res2.valid[0]
    assert np.all(res2.colour[1] == 0)


def test_bilinear_is_exact_on_a_linear_image():
    H, W = 9, 13
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    u, v = (jj + 0.5) / W, 1 - (ii + 0.5) / H
    img = np.stack([u, v, 0.3 * u + 0.5 * v], -1)
    q = np.random.default_rng(2).uniform([0.5 / W, 0.5 / H], [1 - 0.5 / W, 1 - 0.5 / H],
                                         (200, 2))
    got = RC.bilinear(img, q)
    assert np.allclose(got, np.c_[q, 0.3 * q[:, 0] + 0.5 * q[:, 1]], atol=1e-12)


@pytest.fixture(scope="module")
def coloured_db(tmp_path_factory):
    out = tmp_path_factory.mktemp("coldb")
    res = {}
    for kind in ("vertex", "texture"):
        m = ds.write_database(out / kind, 1, seed=31, profile="realistic", progress=False,
                              colour=kind)
        res[kind] = (out / kind / m.file[0], ds.load_truth(out / kind / m.truth[0]))
    m = ds.write_database(out / "exposed", 1, seed=31, profile="realistic", progress=False,
                          colour=ds.ColourSpec("vertex", exposure=0.6))
    res["exposed"] = (out / "exposed" / m.file[0], ds.load_truth(out / "exposed" / m.truth[0]))
    return res


def _run(path, ref, params=RC.ColourParams(), source=None):
    v, f = read_mesh(path)
    reg = register(v, f, ref)
    kept = cleanup(v, f, CleanupParams()).kept_vertex_ids
    src = read_colour(source or path, n_vertices=len(v))
    corners, bary, matched = RC.map_back(reg.valid, reg.triangle, reg.barycentric,
                                         reg.cleaned_faces, kept, v, f,
                                         match=src.kind == "texture")
    kw = (dict(vertex_colours=src.colours) if src.kind == "vertex"
          else dict(uv=src.uv, image=src.image))
    return reg, RC.colour(reg.valid, corners, bary, matched, reg.kind, params=params, **kw), \
        (corners, bary, matched)


@pytest.mark.parametrize("kind", ["vertex", "texture"])
def test_stage_against_the_true_albedo(coloured_db, ref, kind):
    path, truth = coloured_db[kind]
    reg, res, _ = _run(path, ref)
    assert res.valid.sum() >= 0.98 * reg.valid.sum()
    assert not (res.valid & ~reg.valid).any()                  # holes are never coloured
    assert np.all(res.colour[~res.valid] == 0)
    de = MC.delta_e(res.colour[res.valid], truth["reference_colour"][res.valid])
    assert np.median(de) < 1.5 and np.percentile(de, 95) < 5.0
    # the texture path's seams: every triangle found among the scan's own
    if kind == "texture":
        assert res.n_unmatched == 0 and res.n_seam == 0


def _map_back_by_sorting(valid, tri, bary, cfaces, kept, raw, raw_faces):
    """The look-up written plainly (np.unique of all positions, a dict of every scan
    triangle's sorted position triple, the first one kept): what map_back must equal."""
    _, canon = np.unique(raw, axis=0, return_inverse=True)
    canon = canon.ravel()
    first = {}
    for i, t in enumerate(np.sort(canon[raw_faces], axis=1).tolist()):
        first.setdefault(tuple(t), i)
    V = len(valid)
    corners, b, matched = np.full((V, 3), -1), np.zeros((V, 3)), np.zeros(V, bool)
    for i in np.flatnonzero(valid & (tri >= 0)):
        c = kept[cfaces[tri[i]]]
        f = first.get(tuple(sorted(canon[c].tolist())))
        matched[i] = f is not None
        if f is None:
            corners[i], b[i] = c, bary[i]
            continue
        corners[i] = raw_faces[f]
        for q in range(3):
            b[i, list(canon[raw_faces[f]]).index(canon[c[q]])] += bary[i, q]
    return corners, b, matched


def test_map_back_lookup_is_unchanged_on_a_textured_scan(coloured_db, ref, monkeypatch):
    """The hashed candidate look-up equals the plain sort of every triangle on a
    registered textured scan, with its seams, a scan triangle duplicated earlier in the
    file (the first is taken), triangles cleanup made (not found) and a forced hash
    collision (the exact fallback)."""
    path, _ = coloured_db["texture"]
    v, f = read_mesh(path)
    reg = register(v, f, ref)
    kept = cleanup(v, f, CleanupParams()).kept_vertex_ids
    cf, tri = reg.cleaned_faces.copy(), reg.triangle.copy()
    # three hit triangles replaced by ones no scan triangle has (cleanup-made)
    hit = np.flatnonzero(reg.valid)[:3]
    cf = np.vstack([cf, [[cf[t, 0], cf[t, 1], cf[(t + 7) % len(cf), 2]] for t in tri[hit]]])
    tri[hit] = len(reg.cleaned_faces) + np.arange(3)
    # a scan triangle of a hit vertex duplicated (rotated) at the top of the file
    row = np.flatnonzero(reg.valid)[10]
    dup = np.roll(RC.map_back(reg.valid, tri, reg.barycentric, cf, kept, v, f)[0][row], 1)
    rf = np.vstack([dup[None], f])
    args = (reg.valid, tri, reg.barycentric, cf, kept, v, rf)
    want = _map_back_by_sorting(*args)
    got = RC.map_back(*args)
    for a, b in zip(got, want):
        assert np.array_equal(a, b) if a.dtype != float else np.allclose(a, b, atol=1e-15)
    assert (~got[2] & reg.valid).sum() == 3 and got[2].sum() > 1000
    assert list(got[0][row]) == list(dup)                # the first of the two
    crossed = (got[0] != RC.map_back(*args, match=False)[0]).any(1)
    assert crossed.sum() > 5                             # seams: the lookup took other corners
    src = read_colour(path, n_vertices=len(v))
    assert np.array_equal(RC.colour(reg.valid, *got, uv=src.uv, image=src.image).colour,
                          RC.colour(reg.valid, *want, uv=src.uv, image=src.image).colour)
    monkeypatch.setattr(RC, "_MIX", np.zeros(3, np.uint64))     # every key collides
    for a, b in zip(RC.map_back(*args), got):
        assert np.array_equal(a, b)


def test_gain_normalisation_removes_the_exposure(coloured_db, ref):
    path, truth = coloured_db["vertex"]
    epath, etruth = coloured_db["exposed"]
    assert not np.allclose(etruth["colour_gain"], 1.0)
    reg, plain, (c, b, m) = _run(path, ref, RC.ColourParams(normalise="gain"))
    src = read_colour(epath)
    raw = RC.colour(reg.valid, c, b, m, reg.kind, vertex_colours=src.colours)
    norm = RC.colour(reg.valid, c, b, m, reg.kind, vertex_colours=src.colours,
                     params=RC.ColourParams(normalise="gain"))
    v = plain.valid
    # the exposed scan is far from the truth; normalised, it equals the normalised plain scan
    assert np.median(MC.delta_e(raw.colour[v], truth["reference_colour"][v])) > 3
    assert np.median(MC.delta_e(norm.colour[v], plain.colour[v])) < 0.5
    assert np.allclose(norm.gain * etruth["colour_gain"], plain.gain, rtol=0.02)


def test_stage_refuses_missing_or_short_colour():
    valid = np.array([True])
    corners = np.array([[0, 1, 5]])
    bary = np.array([[0.3, 0.3, 0.4]])
    with pytest.raises(ScanError) as e:
        RC.colour(valid, corners, bary)
    assert e.value.stage == "colour" and e.value.reason == "no_colour"
    with pytest.raises(ScanError) as e:
        RC.colour(valid, corners, bary, vertex_colours=np.zeros((3, 3)))
    assert e.value.reason == "bad_colours"
    with pytest.raises(ValueError):
        RC.ColourParams(normalise="auto")


def test_colour_model_reduction_equals_batch_pca_and_fills_missing(ref):
    from data_synth import albedo as A
    from pipeline.modelbuild._colour import ArrayColours, ColourModelParams, reduce_colour
    from stages.model import pca
    from stages.template.regions import regions_from_reference

    regions = regions_from_reference(ref)
    V = ref.n_vertices
    cols = np.stack([np.clip(MC.linear_to_srgb(A.albedo_linear(A.draw_traits(
        A.colour_rng(s))))[:V], 0, 1) for s in range(12)])
    valid = np.ones(cols.shape[:2], bool)
    p = ColourModelParams(chunk=4, components=4)
    res = reduce_colour(ArrayColours(cols[:10], valid[:10], "lab"), list(range(10)), regions,
                        ref.faces, p, parts=2)
    batch = pca.fit_model(MC.to_space(cols[:10], "lab"), np.asarray(regions.names),
                          regions.vertex_ids, regions.weights, ref.faces, n_components=4)
    for a, b in zip(res["model"].means, batch.means):
        assert np.allclose(a, b, atol=1e-9)
    for a, b in zip(res["model"].variances, batch.variances):
        assert np.allclose(a, b, rtol=1e-8)
    # a third of each face's colour missing: filled (mean, then the model), the model
    # reconstructs held-out faces better than the mean, within 1.5x the model of the
    # complete colours (10 faces: the per-vertex grain of the filled third is lost)
    full = res["model"]
    rng = np.random.default_rng(0)
    holes = valid.copy()
    for h in holes[:10]:
        h[rng.choice(V, V // 3, replace=False)] = False
    m = reduce_colour(ArrayColours(cols[:10], holes[:10], "lab"), list(range(10)), regions,
                      ref.faces, p)["model"]

    def err(model, x, t):
        return np.median(MC.delta_e(MC.from_space(pca.reconstruct(model, pca.project(model, x)),
                                                  "lab"), t))

    for x, t in zip(MC.to_space(cols[10:], "lab"), cols[10:]):
        mean = np.median(MC.delta_e(MC.from_space(m.mean_face(), "lab"), t))
        assert err(m, x, t) < min(1.5 * err(full, x, t), mean)
