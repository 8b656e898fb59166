"""The working copy of bounded size (issue 15 item 1): a scan above the vertex
budget is cleaned, landmarked and ray cast as its vertex-clustering decimation,
and the registered points end on the full-resolution scan with triangle +
barycentric coordinates into the scan's own faces. Scans at or below the budget
are cleaned exactly as before."""

import numpy as np
import pytest
import trimesh

from data_synth import make_scan
from helpers import build_working_copy_store
from data_synth.defects import FRAGMENT
from stages.registration import cleanup as C
from stages.errors import ScanError
from stages.registration import workcopy as WC


@pytest.fixture(scope="module")
def scan():
    return make_scan(9011, "realistic")


@pytest.fixture(scope="module")
def fine(scan):
    """The scan subdivided once (4x the vertices; same surface, same truth)."""
    return trimesh.remesh.subdivide(scan.vertices, scan.faces)


def _edge_counts(faces):
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    return np.unique(e[:, 0] * (int(faces.max()) + 1) + e[:, 1], return_counts=True)[1]


def test_cluster_decimate_bounded_exact_vertices_manifold(fine):
    v, f = fine
    wc = WC.cluster_decimate(v, f, 30_000)
    assert 0.6 * 30_000 < len(wc.vertices) <= 30_000
    np.testing.assert_array_equal(wc.vertices, v[wc.vertex_ids])   # scan vertices, exact
    assert (wc.cluster >= 0).mean() > 0.99
    ok = wc.cluster >= 0
    # every scan vertex is represented by a working vertex of its own grid cell
    d = np.linalg.norm(v[ok] - wc.vertices[wc.cluster[ok]], axis=1)
    assert d.max() <= np.sqrt(3) * wc.cell_mm + 1e-9
    assert np.all(wc.cluster[wc.vertex_ids] == np.arange(len(wc.vertex_ids)))
    assert _edge_counts(wc.faces).max() <= 2                         # no fins
    fs = np.sort(wc.faces, axis=1)
    n = len(wc.vertices)
    assert len(np.unique((fs[:, 0] * n + fs[:, 1]) * n + fs[:, 2])) == len(fs)
    assert np.bincount(wc.faces.ravel(), minlength=len(wc.vertices)).min() > 0


def test_below_budget_unchanged(scan):
    a = C.cleanup(scan.vertices, scan.faces)                  # 36k < 50k: in full
    b = C.cleanup(scan.vertices, scan.faces, C.CleanupParams(max_vertices=0))
    assert a.scan_to_work is None and a.working_copy is None
    for name in ("vertices", "faces", "kept_vertex_ids"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert a.removed == b.removed


def _noisy_plane(seed=0, n=201, size=100.0, noise=0.2, tilt=0.02, spikes=100):
    """A natively dense scan's stand-in: a gently tilted plane (100 mm, 0.5 mm
    spacing) with 0.2 mm noise along its normal, crossing the grid's z planes over
    bands ~20 mm wide, and single-vertex spikes 8 mm high (plus one unreferenced
    vertex)."""
    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.c_[x.ravel(), y.ravel(), (tilt * x + rng.normal(0, noise, x.shape)).ravel()]
    g = np.arange(x.size).reshape(x.shape)
    q = np.c_[g[:-1, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, 1:].ravel(), g[1:, :-1].ravel()]
    f = np.r_[q[:, [0, 1, 2]], q[:, [0, 2, 3]]]
    inner = np.flatnonzero((np.abs(v[:, 0] - 50) < 45) & (np.abs(v[:, 1] - 50) < 45))
    spike = rng.choice(inner, spikes, replace=False)
    v[spike, 2] += 8.0
    return np.r_[v, [[50.0, 50.0, 30.0]]], f, spike


def test_cluster_decimate_of_a_dense_noisy_scan_is_a_clean_sheet():
    """~100 scan vertices per cell: spikes are adopted by their neighbours' clusters
    (none is a working vertex), the noise along the normal does not cut the sheet
    into islands, and the renamed faces form an oriented manifold with nearly no
    holes: 3 boundary loops (the previous clustering: 16, with 28 spike vertices
    kept, 14 directed edges twice, 253 of 400 vertices)."""
    v, f, spike = _noisy_plane()
    wc = WC.cluster_decimate(v, f, 400)
    assert 0.85 * 400 <= len(wc.vertices) <= 400
    np.testing.assert_array_equal(wc.vertices, v[wc.vertex_ids])
    assert not np.isin(wc.vertex_ids, spike).any()
    assert (wc.cluster[spike] >= 0).all() and wc.cluster[-1] == -1     # unreferenced
    assert (wc.cluster[:-1] >= 0).all()
    assert np.abs(wc.vertices[:, 2] - 0.02 * wc.vertices[:, 0]).max() < 1.0
    # every directed edge once: an oriented manifold, each edge in at most two faces
    e = np.concatenate([wc.faces[:, [0, 1]], wc.faces[:, [1, 2]], wc.faces[:, [2, 0]]])
    n = len(wc.vertices)
    assert len(np.unique(e[:, 0] * n + e[:, 1])) == len(e)
    assert _edge_counts(wc.faces).max() <= 2
    # a sheet with a few small holes at most
    assert C.boundary_stats(wc.vertices, wc.faces)["n_boundary_loops"] <= 5


def test_unique_first_and_group_best_match_the_stable_sorts():
    """The unstable-sort replacements of np.unique(return_index) and of the
    lexsort picking each group's best give numpy's answers, ties included."""
    rng = np.random.default_rng(3)
    keys = rng.integers(0, 500, 5000)                          # ~10 repeats per key
    u, first, counts = WC._unique_first(keys)
    u0, first0, counts0 = np.unique(keys, return_index=True, return_counts=True)
    for a, b in ((u, u0), (first, first0), (counts, counts0)):
        np.testing.assert_array_equal(a, b)
    assert all(len(x) == 0 for x in WC._unique_first(np.zeros(0, np.int64)))
    support = rng.integers(1, 4, len(keys))                     # ties: the earlier wins
    score = support * np.int64(len(keys) + 1) - np.arange(len(keys))
    o = np.lexsort((np.arange(len(keys)), -support, keys))
    ks = keys[o]
    np.testing.assert_array_equal(WC._group_best(keys, score),
                                  o[np.r_[True, ks[1:] != ks[:-1]]])


def test_neighbour_max_of_some_cells_equals_the_full_table():
    """The sparse cells' neighbour test (``rows``) reads the same counts as the
    whole table, through the dense table and through the sorted keys alike, and
    a brute-force scan of the 26 neighbours."""
    rng = np.random.default_rng(5)
    dims = np.array([7, 9, 11])
    cells = np.sort(rng.choice(int(np.prod(dims)), 150, replace=False))
    count = rng.integers(1, 50, len(cells))
    lut = np.full(int(np.prod(dims)), -1, np.int32)
    lut[cells] = np.arange(len(cells))
    rows = np.flatnonzero(count < 10)
    full = WC._neighbour_max(count, cells, lut, dims)
    np.testing.assert_array_equal(WC._neighbour_max(count, cells, lut, dims, rows), full[rows])
    # away from the grid's faces (where neighbour keys leave the grid or wrap)
    ijk = np.stack(np.unravel_index(cells, dims), axis=1)
    inner = rows[((ijk[rows] >= 1) & (ijk[rows] <= dims - 2)).all(axis=1)]
    assert len(inner) > 10
    np.testing.assert_array_equal(WC._neighbour_max(count, cells, None, dims, inner), full[inner])
    for r in inner:
        near = (np.abs(ijk - ijk[r]).max(axis=1) == 1)
        assert full[r] == (count[near].max() if near.any() else 0)


def test_cell_keys_float_and_integer_paths_equal_the_plain_formula():
    """Each point's cell key and position in its cell are the plain integer formula's
    (key = (i * dy + j) * dz + k, position = the fractional part as float32 below 1),
    on the float path (keys below 2**53) and on the integer path (a grid of more
    cells), also for points on cell borders and at the box's far corner."""
    rng = np.random.default_rng(11)
    p = rng.uniform(-50.0, 80.0, (5000, 3))
    p[:500] = np.round(p[:500] / 0.5) * 0.5                    # on cell borders (h = 0.5)
    lo, hi = WC._bounds(p)
    for h in (0.5, 1.7, float((hi - lo).max()) * 1e-6):        # the last: > 2**53 cells
        dims = WC._dims(lo, hi, h)
        x = (p - lo) * (1.0 / h)
        i = x.astype(np.int64)
        want_key = (i[:, 0] * dims[1] + i[:, 1]) * dims[2] + i[:, 2]
        want_fr = np.clip((x - i).T.astype(np.float32), 0.0,
                          np.nextafter(np.float32(1), np.float32(0)))
        key, fr = WC._cell_keys(p, lo, dims, h)
        np.testing.assert_array_equal(key, want_key)
        np.testing.assert_array_equal(fr, want_fr)
        np.testing.assert_array_equal(WC._cell_keys(p, lo, dims, h, frac=False)[0], want_key)
        assert fr.dtype == np.float32 and key.dtype == np.int64 and fr.max() < 1.0


def test_voronoi_labels_are_the_nearest_of_seven_representatives():
    """The lower bound that spares most vertices the six neighbour tests drops no
    vertex that a neighbour's representative is nearer to: the labels equal the
    brute-force nearest among the own and six face-neighbour cells'
    representatives (strictly nearer; ties keep the earlier candidate)."""
    v, f, _ = _noisy_plane(seed=1, n=121, spikes=0)
    h = 3.0
    lo, hi = WC._bounds(v)
    dims = WC._dims(lo, hi, h)
    key, frac = WC._cell_keys(v, lo, dims, h)
    group, k, cells, lut = WC._label(key, int(np.prod(dims)), table=True)
    rep = np.array([np.flatnonzero(group == c)[0] for c in range(k)])   # any vertex of each cell
    label = np.arange(k, dtype=np.int32)
    label[::7] = -1                                             # some outlier cells
    inl = label >= 0
    label[inl] = np.arange(inl.sum(), dtype=np.int32)
    rep_frac = frac[:, rep[inl]]
    got = WC._voronoi_labels(frac, group, dims, cells, lut, label, rep_frac)
    # brute force, in cell units: candidate order own, -x, +x, -y, +y, -z, +z
    ijk = np.stack(np.unravel_index(cells, dims), axis=1)
    cell_of = {tuple(c): i for i, c in enumerate(ijk)}
    want = np.full(len(v), -1)
    for i in range(len(v)):
        c = group[i]
        if label[c] < 0:
            continue
        best, lab = None, None
        for off in ((0, 0, 0), (-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)):
            j = cell_of.get(tuple(ijk[c] + off))
            if j is None or label[j] < 0:
                continue
            d = frac[:, i].astype(np.float32) - rep_frac[:, label[j]] - np.array(off, np.float32)
            d = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            if best is None or d < best:
                best, lab = d, label[j]
        want[i] = lab
    np.testing.assert_array_equal(got, want)
    assert (got != np.where(label[group] >= 0, label[group], -1)).sum() > 0.1 * len(v)


def test_cleanup_above_budget_is_bounded_and_maps_back(scan, fine):
    v, f = fine
    r = C.cleanup(v, f)                                       # 140k > 50k: working copy
    assert len(r.vertices) <= 35_000 and r.working_copy["n_vertices"] == len(v)
    # cleaned vertices are scan vertices (or flattened spikes: spikes are < 8 mm)
    moved = np.linalg.norm(r.vertices - v[r.kept_vertex_ids], axis=1)
    assert np.mean(moved == 0) > 0.99 and moved.max() < 12.0
    s2w = r.scan_to_work
    assert s2w.shape == (len(v),) and s2w.max() < len(r.vertices)
    kept = s2w >= 0
    np.testing.assert_array_equal(s2w[r.kept_vertex_ids[np.unique(s2w[kept])]],
                                  np.unique(s2w[kept]))
    # floating fragments are removed from the working copy: not mapped
    kind = scan.truth["vertex_kind"]
    frag = np.flatnonzero(kind == FRAGMENT)                   # original ids survive subdivision
    assert len(frag) and (s2w[frag] == -1).mean() > 0.95
    assert kept.mean() > 0.95


def test_onto_scan_plane():
    """Points near a finely meshed plane move onto it; points too far keep theirs."""
    x, y = np.meshgrid(np.linspace(0, 100, 201), np.linspace(0, 100, 201))
    v = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    g = np.arange(x.size).reshape(x.shape)
    q = np.c_[g[:-1, :-1].ravel(), g[:-1, 1:].ravel(), g[1:, 1:].ravel(), g[1:, :-1].ravel()]
    f = np.r_[q[:, [0, 1, 2]], q[:, [0, 2, 3]]]
    wc = WC.cluster_decimate(v, f, 2000)
    rng = np.random.default_rng(1)
    p = np.c_[rng.uniform(10, 90, (50, 2)), np.r_[np.full(40, 0.3), np.full(10, 2.0)]]
    # the working faces under each point (nearest working vertex's first face)
    wt = np.array([np.flatnonzero((wc.faces == i).any(1))[0] for i in
                   np.argmin(((p[:, None, :2] - wc.vertices[None, :, :2]) ** 2).sum(-1), 1)])
    valid = np.ones(50, bool)
    valid[5] = False
    on = WC.onto_scan(p, valid, wc.faces, wt, v, f, wc.cluster, tolerance_mm=1.0)
    near = np.arange(40) != 5
    assert on.on_scan[:40][near].all() and not on.on_scan[40:].any() and not on.on_scan[5]
    np.testing.assert_allclose(on.points[:40][near], np.c_[p[:40, :2], np.zeros(40)][near],
                               atol=1e-9)
    np.testing.assert_allclose(on.distance[:40][near], 0.3)
    np.testing.assert_array_equal(on.points[40:], p[40:])
    rec = np.einsum("ij,ijk->ik", on.barycentric[on.on_scan], v[f[on.triangle[on.on_scan]]])
    np.testing.assert_allclose(rec, on.points[on.on_scan], atol=1e-12)
    assert (on.triangle[~on.on_scan] == -1).all()


def test_registration_of_a_fine_scan_lands_on_it(scan, fine, ref):
    """Subdivided 4x and registered (stages.registration.register.register) through the working
    copy: the landmarks keep their error against the truth, the registered points lie
    on the fine scan, located in its own faces (as the pipeline's store and mfm
    export), the working copy's hit beside them."""
    from stages.registration.register import RegistrationParams, register
    from stages.registration.resample import ResampleParams

    params = RegistrationParams(resample=ResampleParams(method="paper"))
    truth = scan.truth["landmarks"]
    reg0 = register(scan.vertices, scan.faces, ref, params)
    v, f = fine
    reg = register(v, f, ref, params)
    assert reg0.on_scan is None and "on_scan" not in reg0.arrays()
    assert reg.on_scan is not None
    e0 = np.linalg.norm(reg0.landmarks - truth, axis=1).mean()
    e1 = np.linalg.norm(reg.landmarks - truth, axis=1).mean()
    assert abs(e1 - e0) < 0.3, (e0, e1)
    assert abs(reg.valid.mean() - reg0.valid.mean()) < 0.03
    a = reg.arrays()
    on = a["on_scan"]
    assert on.sum() >= 0.99 * reg.valid.sum() and not on[~reg.valid].any()
    rec = np.einsum("ij,ijk->ik", a["barycentric"][on], v[f[a["triangle"][on]]])
    np.testing.assert_allclose(rec, reg.registered[on], atol=1e-9)
    assert (a["triangle"][~on] == -1).all()
    # the working copy's hit, on the cleaned working copy, within the tolerance
    ok = reg.valid
    cw = reg.cleaned_vertices[reg.cleaned_faces[a["work_triangle"][ok]]]
    hit = np.einsum("ij,ijk->ik", a["work_barycentric"][ok], cw)
    assert np.median(np.linalg.norm(hit - reg.registered[ok], axis=1)) < 0.1


def test_params():
    with pytest.raises(ValueError):
        C.CleanupParams(max_vertices=10)             # below min_vertices
    with pytest.raises(ValueError):
        C.CleanupParams(scan_tolerance_mm=0.0)
    with pytest.raises(ValueError):
        C.CleanupParams(max_vertices=20_000)         # working_vertices 35,000 above it
    assert C.CleanupParams(max_vertices=0).max_vertices == 0
    assert C.CleanupParams(max_vertices=20_000, working_vertices=15_000).working_vertices == 15_000
    assert C.CleanupParams.from_dict(C.CleanupParams().to_dict()) == C.CleanupParams()


def test_pipeline_working_copy_points_into_the_scan_file(tmp_path, scan, monkeypatch):
    """``mfm build`` with a budget below the scan's size: the store's registration
    lies on the file's full-resolution surface, triangle + barycentric into the
    file's faces; the working copy's own hit is kept beside it. The file is read
    once: the resample task gets the full-resolution scan its cleanup task read."""
    import pipeline.io
    from pipeline import stagetable as ST
    from pipeline import store as st
    from pipeline.io import read_mesh

    reads = []
    monkeypatch.setattr(pipeline.io, "read_mesh", lambda p, **k: reads.append(p) or
                        read_mesh(p, **k))
    monkeypatch.setattr(ST, "_DENSE", {})
    build_working_copy_store(tmp_path, scan)
    assert reads == [str(tmp_path / "scans" / "s1.ply")]
    root = st.open_store(f"{tmp_path}/s.zarr", mode="r")
    c, _ = st.read_stage(root, "s1", "cleanup")
    r, ra = st.read_stage(root, "s1", "resample")
    v, f = read_mesh(str(tmp_path / "scans" / "s1.ply"))
    assert len(c["vertices"]) <= 15000 and c["scan_to_work"].shape == (len(v),)
    on = r["on_scan"]
    assert ra["n_on_scan"] == on.sum() >= 0.98 * r["valid"].sum() and not on[~r["valid"]].any()
    rec = np.einsum("ij,ijk->ik", r["barycentric"][on], v[f[r["triangle"][on]]])
    np.testing.assert_allclose(rec, r["registered"][on], atol=1e-9)
    assert (r["triangle"][~on] == -1).all()
    w = r["work_triangle"][r["valid"]]
    assert w.min() >= 0 and w.max() < len(c["faces"])


def test_dense_scan_kept_for_its_resample_is_read_again_when_changed(tmp_path, monkeypatch):
    """pipeline.stagetable.read_scan keeps a scan above the budget (read-only), a smaller one
    not; a file rewritten since is read again; at most _DENSE_KEEP are kept."""
    from pipeline import build as B
    from pipeline import stagetable as ST
    from pipeline.io import write_ply

    monkeypatch.setattr(ST, "_DENSE", {})
    ctx = B.BuildContext(store="memory://x", params=ST.stage_params(
        {"cleanup": {"max_vertices": 1200, "working_vertices": 1000}}))
    n = 40
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    v = np.c_[i.ravel(), j.ravel(), np.zeros(n * n)].astype(float)
    q = (i[:-1, :-1] * n + j[:-1, :-1]).ravel()
    f = np.r_[np.c_[q, q + n, q + 1], np.c_[q + 1, q + n, q + n + 1]]
    paths = [str(tmp_path / f"m{k}.ply") for k in range(4)]
    for k, p in enumerate(paths):
        write_ply(p, v + k, f)
    a, fa = ST.read_scan(ctx, paths[0])
    b, _ = ST.read_scan(ctx, paths[0])
    assert b is a and not a.flags.writeable and not fa.flags.writeable
    write_ply(paths[0], v * 2, f)                        # rewritten: another stat key
    c, _ = ST.read_scan(ctx, paths[0])
    assert c is not a and np.allclose(c, v * 2)
    for p in paths[1:]:
        ST.read_scan(ctx, p)
    assert len(ST._DENSE) == ST._DENSE_KEEP and (paths[-1], "mm") in ST._DENSE
    small = str(tmp_path / "small.ply")                  # at or below the budget: not kept
    write_ply(small, v[:1200], f[(f < 1200).all(1)])
    s1, _ = ST.read_scan(ctx, small)
    assert s1.flags.writeable and (small, "mm") not in ST._DENSE


def test_bad_face_indices_of_a_mesh_above_the_budget_are_named():
    """The working-copy path checks face indices in its own pass: a negative index and
    a corrupt huge one (2**40: not a terabyte bincount) are ``bad_faces``."""
    g = np.arange(60)
    v = np.c_[np.repeat(g, 60), np.tile(g, 60), np.zeros(3600)].astype(float)
    i = (np.arange(59)[:, None] * 60 + np.arange(59)[None]).ravel()
    f = np.r_[np.c_[i, i + 1, i + 61], np.c_[i, i + 61, i + 60]]
    p = C.CleanupParams(max_vertices=2000, working_vertices=1500)
    for bad in (-1, 2 ** 40, len(v)):
        ff = f.copy()
        ff[7, 2] = bad
        with pytest.raises(ScanError) as ei:
            C.cleanup(v, ff, p)
        assert ei.value.reason == "bad_faces" and str(bad) in ei.value.message


def test_nan_and_inf_of_a_mesh_above_the_budget_are_named():
    """The working-copy path tests the coordinates by their sum first: a NaN, an Inf
    and an Inf cancelled by a -Inf are ``nan`` with the count of bad vertices; finite
    coordinates whose sum overflows are not."""
    g = np.arange(60)
    v = np.c_[np.repeat(g, 60), np.tile(g, 60), np.zeros(3600)].astype(float) * 3.0
    i = (np.arange(59)[:, None] * 60 + np.arange(59)[None]).ravel()
    f = np.r_[np.c_[i, i + 1, i + 61], np.c_[i, i + 61, i + 60]]
    p = C.CleanupParams(max_vertices=2000, working_vertices=1500)
    for bad in ([(7, 2, np.nan)], [(7, 0, np.inf)], [(7, 0, np.inf), (9, 1, -np.inf)]):
        w = v.copy()
        for r, c, x in bad:
            w[r, c] = x
        with pytest.raises(ScanError) as ei:
            C.cleanup(w, f, p)
        assert ei.value.reason == "nan" and ei.value.message.startswith(f"{len(bad)} of 3600")
    w = v.copy()
    w[:2, 0] = 1e308                                        # finite; the sum overflows
    got, _ = C._check_input(w, f, copy_at_most=p.max_vertices)
    assert got is w or np.shares_memory(got, w)              # checked, not copied


def test_huge_coordinates_of_a_mesh_above_the_budget_are_units():
    """A mesh above the budget with finite coordinates far beyond a face's (1e30 mm
    scaled, or spanning past float64 so that max - min overflows) is ``units`` with the
    factor named, before the clustering's grid arithmetic sees it (it raised ValueError);
    a far vertex that no face uses does not count."""
    g = np.arange(60)
    v = np.c_[np.repeat(g, 60), np.tile(g, 60), np.zeros(3600)].astype(float) * 3.0
    i = (np.arange(59)[:, None] * 60 + np.arange(59)[None]).ravel()
    f = np.r_[np.c_[i, i + 1, i + 61], np.c_[i, i + 61, i + 60]]
    p = C.CleanupParams(max_vertices=2000, working_vertices=1500, size_range_mm=(100.0, 800.0))
    with pytest.raises(ScanError) as ei:
        C.cleanup(v * 1e30, f, p)
    assert ei.value.reason == "units" and "1e+30x too large" in ei.value.message
    w = v.copy()
    w[0, 0], w[1, 0] = -1.7e308, 1.7e308                    # max - min overflows
    with pytest.raises(ScanError) as ei:
        C.cleanup(w, f, p)
    assert ei.value.reason == "units" and "1e308" in ei.value.message
    far = np.r_[v, [[1e300, 0.0, 0.0]]]                      # unused: cleaned as before
    np.testing.assert_array_equal(C.cleanup(far, f, p).vertices, C.cleanup(v, f, p).vertices)
