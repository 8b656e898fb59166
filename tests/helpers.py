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


def fake_adapters(calls):
    """Stand-in stage adapters: cheap arrays of the right kinds, from the file's bytes."""
    from pipeline import fingerprint as fp
    from pipeline.reference import load_reference

    ref = load_reference()

    def cleanup(ctx, sid, path, inputs):
        calls.append(("cleanup", sid))
        with open(path, "rb") as fh:
            seed = int.from_bytes(fp.hash_bytes(fh.read()).encode()[:8], "little")
        rng = np.random.default_rng(seed)
        v = ref.vertices + rng.normal(0, 0.3, ref.vertices.shape)
        return ({"vertices": v, "faces": ref.faces},
                {"removed": {"spikes": 1}, "n_vertices_read": len(v) + 1})

    def landmarks(ctx, sid, path, inputs):
        calls.append(("landmarks", sid))
        v = inputs["cleanup"]["vertices"]
        return ({"landmarks": v[ref.landmarks], "residual": np.full(68, 0.5),
                 "confidence": np.ones(68), "rigid": np.eye(4), "affine": np.eye(4)}, {})

    def warp(ctx, sid, path, inputs):
        calls.append(("warp", sid))
        return {"vertices": inputs["cleanup"]["vertices"], "inverse_centers": np.zeros((1, 3)),
                "inverse_weights": np.zeros((1, 3)), "inverse_affine": np.eye(4)}, {}

    def resample(ctx, sid, path, inputs):
        calls.append(("resample", sid))
        v = inputs["cleanup"]["vertices"]
        return ({"registered": v, "valid": np.ones(len(v), bool),
                 "distance": np.full(len(v), 0.1)}, {})

    return {"cleanup": cleanup, "landmarks": landmarks, "warp": warp, "resample": resample}
