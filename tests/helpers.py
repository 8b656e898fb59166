"""Plain helper functions shared by tests (import as ``from helpers import ...``)."""
import numpy as np


def ict_faces(ict, n, seed):
    """n faces neutral + Σ w_i mode_i, w ~ N(0, I_100) (mm, reference frame)."""
    neutral, modes = ict
    w = np.random.default_rng(seed).standard_normal((n, len(modes)))
    return neutral + np.einsum("nm,mvk->nvk", w, modes)


def random_pose(rng):
    """A random similarity (scale, rotation (3,3), translation (3,)) ."""
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    return rng.uniform(0.9, 1.1), Q, rng.uniform(-200, 200, 3)


def build_working_copy_store(folder, scan, tolerance_mm=None):
    """``mfm build`` (no model, no report) of one scan file ``folder/scans/s1.ply`` with
    a cleanup budget below its size (max_vertices 20,000, working copy 15,000), so it is
    registered on its working copy; ``tolerance_mm``: cleanup.scan_tolerance_mm.
    Returns (store URL, scan path)."""
    import os

    from pipeline.build import build
    from pipeline.catalog import load_catalog
    from pipeline.io import write_ply

    os.makedirs(folder / "scans", exist_ok=True)
    path = str(folder / "scans" / "s1.ply")
    write_ply(path, scan.vertices, scan.faces)
    tol = "" if tolerance_mm is None else f", scan_tolerance_mm: {tolerance_mm:g}"
    cat = folder / "catalog.yaml"
    cat.write_text(f"database: {{scans: '{folder}/scans/*.ply'}}\nstore: '{folder}/s.zarr'\n"
                   "scheduler: {kind: synchronous}\n"
                   "stages: {cleanup: {max_vertices: 20000, working_vertices: 15000" + tol +
                   "}, resample: {method: paper}}\n")
    res = build(load_catalog(str(cat)), echo=lambda m: None, progress=False, model=False,
                no_report=True)
    assert res.ok == ["s1"], res.failed
    return f"{folder}/s.zarr", path
