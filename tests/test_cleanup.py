"""Cleanup stage (DESIGN.md §2.1): removals counted right, fragments and spikes
dealt with, holes left open, inputs untouched, bad input rejected with a reason."""
import json
import os

import numpy as np
import pytest

from data_synth.database import make_scan
from data_synth.defects import FRAGMENT, SPIKE, SURFACE, surface_distance
from pipeline.io import read_mesh
from stages.registration import cleanup as C
from stages.errors import ScanError

GLB = os.path.join(os.path.dirname(__file__), "data", "lee-perry-smith", "LeePerrySmith.glb")


@pytest.fixture(scope="module")
def realistic():
    return make_scan(9001, "realistic")


@pytest.fixture(scope="module")
def clean():
    return make_scan(9002, "clean")


@pytest.fixture(scope="module")
def realistic_result(realistic):
    return C.cleanup(realistic.vertices, realistic.faces)


def _face_set(faces):
    return {tuple(r) for r in np.sort(np.asarray(faces), axis=1)}


def test_realistic_fragments_removed_holes_kept(realistic, realistic_result):
    s, r = realistic, realistic_result
    kind = s.truth["vertex_kind"]
    n_frag = int((kind == FRAGMENT).sum())
    assert n_frag > 0
    kept_kind = kind[r.kept_vertex_ids]
    assert (kept_kind == FRAGMENT).sum() == 0
    # everything removed as a small component: the fragments, and at most a few
    # stray bits of the scan itself
    assert n_frag <= r.removed["small_components"] <= n_frag + 0.01 * len(kind)
    # no face invented: every output face is an input face (through the id map)
    assert _face_set(r.kept_vertex_ids[r.faces]) <= _face_set(s.faces)
    # holes stay open: the boundary is that of the input faces that were kept
    kept = np.zeros(len(kind), bool)
    kept[r.kept_vertex_ids] = True
    sub = s.faces[kept[s.faces].all(1)]
    assert len(sub) == len(r.faces)
    before = C.boundary_stats(s.vertices, sub)
    assert r.boundary_edges == before["boundary_edges"]
    assert r.n_holes >= before["n_holes"] - r.removed["nonmanifold_vertices"]
    n_blobs = sum(d["kind"] == "hole" for d in json.loads(s.truth["defects"]))
    assert r.n_holes >= n_blobs > 0


def test_realistic_spikes_put_back(realistic, realistic_result):
    s, r = realistic, realistic_result
    kind = s.truth["vertex_kind"]
    surf_faces = s.faces[(kind[s.faces] == SURFACE).all(1)]
    ids = r.kept_vertex_ids
    spike = kind[ids] == SPIKE
    d_before = surface_distance(s.vertices[ids[spike]], s.vertices, surf_faces)
    d_after = surface_distance(r.vertices[spike], s.vertices, surf_faces)
    far = d_before > 1.5
    assert far.sum() > 100
    # at least 90% of the spikes that stick out are back on the surface
    assert np.mean(d_after[far] <= 1.5) >= 0.9
    # unflagged vertices are untouched; few surface vertices are moved, and little
    moved = np.linalg.norm(r.vertices - s.vertices[ids], axis=1) > 0
    assert moved.sum() == r.removed["spikes"]
    surface_moved = moved & (kind[ids] == SURFACE)
    assert surface_moved.sum() <= 0.2 * spike.sum()
    d_surf = surface_distance(r.vertices[surface_moved], s.vertices, surf_faces)
    assert np.all(d_surf <= 1.0)


def test_injected_duplicates_counted(clean):
    v, f = clean.vertices, clean.faces
    base = C.cleanup(v, f)
    rng = np.random.default_rng(0)
    n = len(v)
    # 150 duplicate vertices: copies that one face corner points to instead
    dv = rng.choice(np.unique(f), 150, replace=False)
    v2 = np.r_[v, v[dv]]
    f2 = f.copy()
    for k, i in enumerate(dv):
        fi = np.flatnonzero((f2 == i).any(1))[0]
        f2[fi][f2[fi] == i] = n + k
    # 40 duplicate faces (half of them rotated), 25 faces with a repeated vertex,
    # 10 zero-area faces on collinear points (3 new vertices each)
    dup = f2[rng.choice(len(f), 40, replace=False)].copy()
    dup[::2] = dup[::2][:, [1, 2, 0]]
    a, b = rng.choice(n, (2, 25), replace=False)
    rep = np.c_[a, a, b]
    p = v[rng.choice(n, 10, replace=False)]
    col = np.concatenate([p + [0, 0, 50.0], p + [1.0, 0, 50.0], p + [2.0, 0, 50.0]])
    m = len(v2)
    coll = np.c_[np.arange(10), np.arange(10) + 10, np.arange(10) + 20] + m
    v3 = np.r_[v2, col]
    f3 = np.r_[f2, dup, rep, coll]
    r = C.cleanup(v3, f3)
    assert r.removed["duplicate_vertices"] == 150
    assert r.removed["duplicate_faces"] == 40
    assert r.removed["null_faces"] == 25 + 10
    assert r.removed["unreferenced_vertices"] == 30
    assert len(r.vertices) == len(base.vertices)
    assert len(r.faces) == len(base.faces)
    assert r.n_holes == base.n_holes


def _grid(n=40, h=5.0):
    g = (np.arange(n) - (n - 1) / 2) * h
    x, y = np.meshgrid(g, g)
    z = 40 * np.exp(-(x ** 2 + y ** 2) / 5000)
    v = np.c_[x.ravel(), y.ravel(), z.ravel()]
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.r_[np.c_[a, b, d], np.c_[a, d, c]]


def test_nonmanifold_vertex_split_and_edge_repaired():
    v, f = _grid()
    n = len(v)
    centre = 20 * 40 + 20
    around = np.flatnonzero((f == centre).any(1))
    assert len(around) == 6
    # drop two faces of the fan that share no edge: the fan splits in two
    fa = f[around]
    pick = None
    for i in range(6):
        for j in range(i + 1, 6):
            if len(set(fa[i]) & set(fa[j])) == 1:
                pick = (around[i], around[j])
                break
        if pick:
            break
    f_bow = np.delete(f, pick, axis=0)
    # a flap: a third face on an interior edge (non-manifold edge)
    e = f[1000, :2]
    v2 = np.r_[v, [[v[e].mean(0)[0], v[e].mean(0)[1], 30.0]]]
    f2 = np.r_[f_bow, [[e[0], e[1], n]]]
    r = C.cleanup(v2, f2)
    assert r.removed["nonmanifold_vertices"] == 1
    assert r.removed["nonmanifold_edges"] >= 1
    assert len(r.vertices) == n + 1 + (0 if r.removed["unreferenced_vertices"] else 1)
    # the result is manifold: every edge in ≤ 2 faces, one fan per vertex
    topo = C._Topology(r.faces, len(r.vertices))
    assert topo.count.max() <= 2
    assert C._split_nonmanifold_vertices(topo)[2] == 0
    # the split vertex appears twice in the id map
    assert np.sum(r.kept_vertex_ids == centre) == 2
    # the flap went, the surface stayed
    assert _face_set(r.kept_vertex_ids[r.faces]) == _face_set(f_bow)
    assert r.removed["spikes"] == 0


def test_inputs_not_mutated(realistic):
    v = realistic.vertices.copy()
    f = realistic.faces.copy()
    v.setflags(write=False)
    f.setflags(write=False)
    C.cleanup(v, f)
    C.cleanup(v, f, C.CleanupParams(spike_action="remove"))
    np.testing.assert_array_equal(v, realistic.vertices)
    np.testing.assert_array_equal(f, realistic.faces)


def test_spike_remove_mode(realistic, realistic_result):
    s = realistic
    r = C.cleanup(s.vertices, s.faces, C.CleanupParams(spike_action="remove"))
    kind = s.truth["vertex_kind"][r.kept_vertex_ids]
    assert r.removed["spikes"] > 0.8 * (s.truth["vertex_kind"] == SPIKE).sum()
    assert (kind == SPIKE).sum() < 0.2 * (s.truth["vertex_kind"] == SPIKE).sum()
    np.testing.assert_array_equal(r.vertices, s.vertices[r.kept_vertex_ids])
    assert r.n_holes > realistic_result.n_holes          # removed spikes leave holes
    assert r.faces.min() >= 0 and r.faces.max() < len(r.vertices)


def test_point_cloud_meshed_by_ball_pivoting(clean):
    pts = clean.vertices[::2]
    with pytest.raises(ScanError) as e:
        C.cleanup(pts, np.zeros((0, 3), int))
    assert (e.value.stage, e.value.reason) == ("cleanup", "no_faces")
    r = C.cleanup(pts, None, C.CleanupParams(mesh_point_clouds=True))
    assert r.removed["meshed_point_cloud"] == 1
    assert len(r.faces) > 1.5 * len(pts)
    assert len(r.vertices) > 0.9 * len(pts)
    moved = np.linalg.norm(r.vertices - pts[r.kept_vertex_ids], axis=1) > 0
    assert moved.sum() == r.removed["spikes"]


def _bad(v, f, **kw):
    with pytest.raises(ScanError) as e:
        C.cleanup(v, f, C.CleanupParams(**kw))
    assert e.value.stage == "cleanup"
    return e.value


def test_bad_inputs(clean):
    v, f = clean.vertices, clean.faces
    e = _bad(v / 1000.0, f)                       # metres read as mm
    assert e.reason == "units" and "units m" in e.message and "too small" in e.message
    e = _bad(v / 10.0, f)                         # cm read as mm
    assert e.reason == "units" and "units cm" in e.message
    e = _bad(v * 1000.0, f)                       # mm read as m
    assert e.reason == "units" and "too large" in e.message
    e = _bad(v * (80.0 / np.ptp(v, axis=0).max()), f)   # right units, a piece of a face
    assert e.reason == "units" and "too small for a face scan" in e.message, e.message
    assert "mfm repair" in e.message and "1x" not in e.message and "1e0" not in e.message
    bad = v.copy()
    bad[5, 1] = np.nan
    assert _bad(bad, f).reason == "nan"
    bad[5, 1] = np.inf
    assert _bad(bad, f).reason == "nan"
    assert _bad(v, f + len(v)).reason == "bad_faces"
    assert _bad(v, np.zeros((0, 3), int)).reason == "no_faces"
    line = np.c_[np.linspace(0, 300, 2000), np.zeros(2000), np.zeros(2000)]
    tri = np.c_[np.arange(1998), np.arange(1998) + 1, np.arange(1998) + 2]
    assert _bad(line, tri).reason == "degenerate"
    gv, gf = _grid(20, 10.0)                      # 400 vertices < min_vertices
    e = _bad(gv, gf)
    assert e.reason == "too_little_data" and "400" in e.message
    assert _bad(np.zeros((0, 3)), np.zeros((0, 3), int)).reason == "too_little_data"
    with pytest.raises(ValueError):
        C.cleanup(v[:, :2], f)
    with pytest.raises(ValueError):
        C.cleanup(v, f.astype(float))


def test_real_glb_scan():
    v, f = read_mesh(GLB)
    with pytest.raises(ScanError) as e:              # no units: 1 unit is about 5 cm
        C.cleanup(v, f)
    assert e.value.reason == "units" and "too small" in e.value.message
    v, f = read_mesh(GLB, units=50.0)
    r = C.cleanup(v, f)
    assert 200 < r.extent_mm < 600
    assert len(r.vertices) > 0.95 * len(v)
    assert r.removed["spikes"] < 0.01 * len(v)
    assert r.faces.max() < len(r.vertices)


def test_params():
    p = C.CleanupParams(spike_threshold=1.2, size_range_mm=[50, 900])
    assert C.CleanupParams.from_dict(p.to_dict()) == p
    assert p.size_range_mm == (50.0, 900.0)
    for bad in (dict(min_component_ratio=1.5), dict(spike_threshold=0), dict(spike_action="x"),
                dict(size_range_mm=(10, 5)), dict(min_vertices=1), dict(spike_passes=-1)):
        with pytest.raises(ValueError):
            C.CleanupParams(**bad)
    with pytest.raises(ValueError, match="unknown"):
        C.CleanupParams.from_dict({"nope": 1})
    with pytest.raises(TypeError):
        C.cleanup(np.zeros((3, 3)), np.zeros((1, 3), int), params={"spike_threshold": 1})


@pytest.mark.parametrize("defect", ["duplicate_vertex", "duplicate_face", "null_face",
                                    "unreferenced_vertex", "nonmanifold_edge"])
def test_single_defect_found(defect):
    """Each kind alone is found (the numpy pre-check must not skip PyMeshLab)."""
    v, f = _grid()
    n = len(v)
    expect = {"duplicate_vertex": "duplicate_vertices", "duplicate_face": "duplicate_faces",
              "null_face": "null_faces", "unreferenced_vertex": "unreferenced_vertices",
              "nonmanifold_edge": "nonmanifold_edges"}[defect]
    if defect == "duplicate_vertex":
        v = np.r_[v, v[[700]]]
        f = f.copy()
        i = np.flatnonzero((f == 700).any(1))[0]
        f[i][f[i] == 700] = n
    elif defect == "duplicate_face":
        f = np.r_[f, f[[500]][:, [2, 0, 1]]]
    elif defect == "null_face":
        f = np.r_[f, [[10, 11, 11]]]
    elif defect == "unreferenced_vertex":
        v = np.r_[v, [[0.0, 0.0, 300.0]]]
    else:
        e = f[900, :2]
        v = np.r_[v, [[v[e, 0].mean(), v[e, 1].mean(), 80.0]]]
        f = np.r_[f, [[e[0], e[1], n]]]
    r = C.cleanup(v, f)
    assert r.removed[expect] == 1
    others = {k: x for k, x in r.removed.items()
              if k not in (expect, "unreferenced_vertices") and x}
    assert others == {}


def test_holes_counted_and_left_open():
    v, f = _grid(60, 4.0)
    centres = v[[15 * 60 + 15, 30 * 60 + 40, 45 * 60 + 20]]
    cent = v[f].mean(1)
    hole = (np.linalg.norm(cent[:, None, :2] - centres[None, :, :2], axis=2) < 9.0).any(1)
    r = C.cleanup(v, f[~hole])
    assert (r.n_holes, r.n_boundary_loops, r.n_components) == (3, 4, 1)
    assert r.boundary_edges == C.boundary_stats(v, f[~hole])["boundary_edges"]
    assert len(r.faces) == (~hole).sum()
    assert C.boundary_stats(v, f)["n_holes"] == 0


def test_spike_scores_single_spike():
    v, f = _grid(40, 5.0)
    s0 = C.spike_scores(v, f)
    assert s0.max() < 0.3
    w = v.copy()
    w[820, 2] += 6.0
    s = C.spike_scores(w, f)
    assert np.argmax(s) == 820 and s[820] > 1.0
    assert np.sort(s)[-2] < 0.5 * s[820]
    r = C.cleanup(w, f)
    assert r.removed["spikes"] == 1
    assert abs(r.vertices[820, 2] - v[820, 2]) < 0.5
