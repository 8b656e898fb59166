"""``mfm export --what registered`` for a scan above ``cleanup.max_vertices`` (cleaned
as its working copy): triangle + barycentric of the npz index the scan FILE's faces
and reproduce ``registered`` there; a valid vertex not found on the file within
``cleanup.scan_tolerance_mm`` has triangle -1, is marked (``on_scan`` False) and keeps
the working copy's point; the working copy's own hit indexes ``cleanup/faces``."""

import numpy as np
import pytest

from data_synth import make_scan
from helpers import build_working_copy_store


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from pipeline import store as st
    from pipeline.cli import main

    d = tmp_path_factory.mktemp("export_workcopy")
    # ~36k vertices, a budget below: a working copy; a tight tolerance so that some
    # valid vertices are not put back on the file (the -1 case)
    build_working_copy_store(d, make_scan(9011, "realistic"), tolerance_mm=0.1)
    with pytest.raises(SystemExit) as e:
        main(["export", "--store", f"{d}/s.zarr", "--what", "registered", "--out", str(d / "ex")])
    assert e.value.code == 0
    root = st.open_store(f"{d}/s.zarr", mode="r")
    return dict(d=d, root=root, npz=dict(np.load(d / "ex" / "s1.npz")))


def test_export_working_copy_triangles_index_the_scan_file(exported):
    from pipeline import store as st
    from pipeline.io import read_mesh

    e, root = exported["npz"], exported["root"]
    v, f = read_mesh(str(exported["d"] / "scans" / "s1.ply"))
    c, _ = st.read_stage(root, "s1", "cleanup")
    r, _ = st.read_stage(root, "s1", "resample")
    assert len(c["faces"]) < len(f)                           # two different meshes
    valid, tri, bary, on = e["valid"], e["triangle"], e["barycentric"], e["on_scan"]
    assert e["registered"].tobytes() == r["registered"].tobytes()
    assert on.dtype == bool and not on[~valid].any()
    np.testing.assert_array_equal(on, tri >= 0)
    assert tri.max() < len(f)
    # on the file: the barycentric combination of the file's triangle is `registered`
    rec = np.einsum("ij,ijk->ik", bary[on], v[f[tri[on]]])
    np.testing.assert_allclose(rec, e["registered"][on], atol=1e-9)
    # valid but not on the file: marked, no triangle, the working copy's point
    off = valid & ~on
    assert 0 < off.sum() < 0.5 * valid.sum()
    assert (tri[off] == -1).all() and (bary[off] == 0).all()
    wt, wb = e["work_triangle"], e["work_barycentric"]
    assert (wt[valid] >= 0).all() and (wt[~valid] == -1).all() and wt.max() < len(c["faces"])
    work_point = np.einsum("ij,ijk->ik", wb[valid], c["vertices"][c["faces"][wt[valid]]])
    moved = np.linalg.norm(work_point - e["registered"][valid], axis=1)
    assert moved[off[valid]].max() < 1e-9                     # kept where it was
    assert moved[on[valid]].max() <= 0.1 + 1e-9               # within scan_tolerance_mm


def test_registration_from_store_pairs_triangles_with_cleaned_faces(exported):
    """The in-memory Registration: triangle/barycentric index its cleaned_faces
    (the working copy's hit), -1 exactly where not valid."""
    from pipeline.cmd_export import registration_from_store

    reg = registration_from_store(exported["root"], "s1")
    ok = reg.valid
    assert (reg.triangle[ok] >= 0).all() and (reg.triangle[~ok] == -1).all()
    assert reg.triangle.max() < len(reg.cleaned_faces)
    p = np.einsum("ij,ijk->ik", reg.barycentric[ok],
                  reg.cleaned_vertices[reg.cleaned_faces[reg.triangle[ok]]])
    assert np.linalg.norm(p - reg.registered[ok], axis=1).max() <= 0.1 + 1e-9
