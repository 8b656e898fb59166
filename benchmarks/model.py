"""Benchmark of the regional model (issue 5; not a test). Prints a JSON document.

    python benchmarks/model.py [--part exact,memory,ntrain,qc,figures] [--store PATH] [--mixed]

1. ``exact``: the incremental reduction (chunks of 32, pairwise merges) against the
   exact batch SVD (numpy) of the same faces, per region and for the whole face:
   relative error of the top-c variances and the largest principal angle of the top c
   components, for r = 64 (the default, below the data's rank 100) and r = 128 ≥ rank.
2. ``memory``: peak memory of ``pipeline.modelbuild.reduce_model`` (Dask bag tree
   reduction, faces generated chunk by chunk) for N = 200 and N = 2000 faces, each in
   a fresh subprocess: tracemalloc peak (numpy allocations) and peak RSS.
3. ``figures``: C, G, S of the regional 5×c model vs a global PCA with 5c components —
   on the registered faces of a built store (``--store``), else on faces drawn from the
   ICT identity modes (200: 160 training, 40 held out), or (``--mixed``) on ICT faces
   whose five regions come from independent identities; the JSON says which. On a
   store, ``evaluate_store`` refits the Procrustes mean, the fills and both models on
   the training split (no held-out face leaks into what evaluates it).

4. ``qc`` (with ``--store`` of a synthetic database): median correspondence error of the
   scans the model used vs those its χ² QC flagged.
5. ``ntrain``: G of the regional 5×5 vs the global 25 model against the number of
   training faces (10..160) on ICT identity-mode faces.

G and S are given as the surface error (DESIGN.md §4: each reconstructed / sampled
vertex's distance to the held-out / nearest training face's surface, point to triangle;
``stages.model.model_quality`` with ``triangles``; at c = 5 per region, S over 20 samples) beside
the vertex-wise figures (mean per-vertex distance, which also counts the slide along the
surface).

Faces from the ICT modes: neutral + Σ_i w_i mode_i, w ~ N(0, I_100), ICT vertices
[0, 6706) (mm). They are benchmark data only: the method never sees the modes.
"""
import argparse
import json
import os
import subprocess
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# run as a script, this folder comes first on sys.path and its pipeline.py would shadow
# the package
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import numpy as np  # noqa: E402

V = 6706
_ICT = None


def ict():
    global _ICT
    if _ICT is None:
        from data_synth.face import data_path as synth_data_path

        with synth_data_path("ict_synth_identity.npz").open("rb") as fh:
            d = np.load(fh)
            _ICT = d["neutral"][:V].astype(np.float64), d["identity_modes"][:, :V].astype(np.float64)
    return _ICT


class ICTFaces:
    """Loader for reduce_model: face i = ICT neutral + modes · w_i, w_i ~ N(0, I) from seed i,
    in a random similarity pose, with ~5% invalid vertices (generated on demand)."""

    def __call__(self, ids):
        neutral, modes = ict()
        faces, valid = [], []
        for i in ids:
            rng = np.random.default_rng(int(i))
            f = neutral + np.tensordot(rng.standard_normal(len(modes)), modes, axes=1)
            Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
            Q *= np.sign(np.linalg.det(Q))
            faces.append(rng.uniform(0.9, 1.1) * f @ Q.T + rng.uniform(-100, 100, 3))
            valid.append(rng.random(V) > 0.05)
        return np.stack(faces), np.stack(valid)


def ict_faces(n, seed):
    neutral, modes = ict()
    w = np.random.default_rng(seed).standard_normal((n, len(modes)))
    return neutral + np.einsum("nm,mvk->nvk", w, modes)


def angle(A, B):
    s = np.linalg.svd(A @ B.T, compute_uv=False)
    return float(np.arccos(np.clip(s.min(), -1, 1)))


def part_exact(n=400, c=5, chunk=32):
    from pipeline.reference import load_reference
    from stages.model import pca
    from stages.template.regions import regions_from_reference

    reg = regions_from_reference(load_reference())
    faces = ict_faces(n, seed=11)
    blocks = list(zip(list(reg.names) + ["whole face"],
                      pca.region_data(faces, reg.vertex_ids) + [faces.reshape(n, -1)]))
    out = []
    for rank in (64, 128):
        for name, X in blocks:
            t = time.perf_counter()
            inc = pca.merge_tree([pca.summarize(X[i:i + chunk], rank)
                                  for i in range(0, n, chunk)], rank)
            t_inc = time.perf_counter() - t
            t = time.perf_counter()
            _, s, vt = np.linalg.svd(X - X.mean(0), full_matrices=False)
            t_batch = time.perf_counter() - t
            var = s[:c] ** 2 / (n - 1)
            out.append(dict(rank=rank, block=name, d=X.shape[1],
                            variance_rel_error=float(np.max(np.abs(inc.variances[:c] / var - 1))),
                            max_principal_angle_rad=angle(inc.vt[:c], vt[:c]),
                            seconds_incremental=round(t_inc, 2), seconds_batch=round(t_batch, 2)))
    return dict(n_faces=n, c=c, chunk=chunk, data_rank=100, rows=out)


def _vm_hwm_mb():
    """Peak resident set size of this process (MB): VmHWM, reset at exec (ru_maxrss
    is not: it would carry the parent's peak)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def memory_child(n, chunk):
    """Runs in a subprocess: peak memory of reduce_model over n generated faces."""
    import tracemalloc

    from pipeline.modelbuild import reduce_model
    from pipeline.reference import load_reference
    from stages.template.regions import regions_from_reference

    ref = load_reference()
    reg = regions_from_reference(ref)
    load = ICTFaces()
    load([0])                                          # the modes, loaded before the count
    rss0 = _vm_hwm_mb()
    tracemalloc.start()
    t = time.perf_counter()
    res = reduce_model(load, list(range(n)), reg, ref,
                       dict(chunk=chunk, rank=64, procrustes_rounds=1, fill_rounds=1, qc=False))
    sec = time.perf_counter() - t
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss = _vm_hwm_mb()
    print(json.dumps(dict(n_faces=n, chunk=chunk, seconds=round(sec, 1),
                          tracemalloc_peak_mb=round(peak / 2 ** 20, 1),
                          peak_rss_mb=round(rss, 1), rss_before_mb=round(rss0, 1),
                          n_used=len(res["used"]),
                          all_faces_in_memory_mb=round(n * V * 3 * 8 / 2 ** 20, 1))))


def part_memory(sizes=(200, 2000), chunk=32):
    rows = []
    for n in sizes:
        r = subprocess.run([sys.executable, __file__, "--memory-child", str(n), "--chunk",
                            str(chunk)], capture_output=True, text=True, check=True)
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    return dict(rows=rows)


def part_figures(store=None, n=200, c_max=10, samples=100, mixed=False):
    from pipeline.modelbuild import evaluate_faces, evaluate_store
    from pipeline.reference import load_reference
    from stages.template.regions import regions_from_reference

    if store:
        from pipeline.store import open_store

        res = evaluate_store(open_store(store, mode="r"), c_max=c_max, n_samples=samples)
        res["source"] = f"registered faces of the store {store}"
        return res
    ref = load_reference()
    reg = regions_from_reference(ref)
    k = int(0.8 * n)
    if mixed:
        # each region's shape from its own independent identity, blended by the weights
        parts = np.stack([ict_faces(n, seed=31 + j) for j in range(len(reg.names))])
        faces = np.einsum("vk,knvd->nvd", reg.weights, parts)
        source = "ICT faces with independent identities per region (blended)"
    else:
        faces = ict_faces(n, seed=21)
        source = "ICT identity-mode faces (not registered scans)"
    res = evaluate_faces(faces[:k], faces[k:], reg, ref.faces, c_max, n_samples=samples)
    res["source"] = source
    return res


def part_ntrain(sizes=(10, 15, 20, 30, 60, 160), n_test=40):
    """G of the regional 5×5 vs the global 25-component model against the number of
    training faces (ICT identity-mode faces; the same 40 held-out faces)."""
    from pipeline.reference import load_reference
    from stages.model import pca
    from stages.model.model_quality import generalisation
    from stages.template.regions import regions_from_reference

    ref = load_reference()
    reg = regions_from_reference(ref)
    faces = ict_faces(max(sizes) + n_test, seed=21)
    test = faces[max(sizes):]
    rows = []
    for n in sizes:
        tr = faces[:n]
        m = pca.fit_model(tr, reg.names, reg.vertex_ids, reg.weights, ref.faces, 5, 64)
        g = pca.global_model(tr, ref.faces, 25, 64)
        gm = generalisation(m, test, None, [5], triangles=ref.faces)
        gg = generalisation(g, test, None, [25], triangles=ref.faces)
        rows.append(dict(n_train=n, G_surface_regional_5x5_mm=float(gm["G_surface"][0]),
                         G_surface_global_25_mm=float(gg["G_surface"][0]),
                         G_regional_5x5_mm=float(gm["G"][0]), G_global_25_mm=float(gg["G"][0]),
                         global_components_with_variance=int((g.variances[0] > 0).sum())))
    return dict(source="ICT identity-mode faces", n_test=n_test, rows=rows)


def part_qc(store):
    """Model QC against the synthetic truth of a built store: per-scan median
    correspondence error (registered vs true reference vertices, valid vertices, mm)
    of the scans the model used and of those it flagged as outliers."""
    from pipeline.modelbuild import model_info
    from pipeline.store import open_store, read_stage, scan_attrs

    root = open_store(store, mode="r")
    info = model_info(root)
    truth = (root.attrs.asdict().get("catalog") or {}).get("database", {}).get("truth")
    if info is None or not truth:
        return {"skipped": "needs a built store with a truth folder"}
    rows = {}
    for group, ids in (("used", info["scans_used"]), ("flagged", info["flagged"])):
        med = []
        for sid in ids:
            a, _ = read_stage(root, sid, "resample", ["registered", "valid"])
            with np.load(os.path.join(truth, f"{sid}.npz")) as t:
                e = np.linalg.norm(a["registered"] - t["reference_vertices"], axis=1)[a["valid"]]
            med.append(float(np.median(e)))
        rows[group] = dict(n=len(ids), median_of_median_error_mm=float(np.median(med)) if med else None,
                           n_median_error_over_3mm=int(np.sum(np.asarray(med) > 3.0)),
                           per_scan=dict(zip(ids, [round(m, 2) for m in med])) if group == "flagged" else None,
                           outlier_p=[scan_attrs(root, i).get("outlier_p") for i in ids] if group == "flagged" else None)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", default="exact,memory,ntrain,qc,figures")
    ap.add_argument("--store", default=None, help="evaluate a built store for part 3")
    ap.add_argument("--sizes", default="200,2000")
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--memory-child", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--png", default=None, help="write the C/G/S plot of part 3")
    ap.add_argument("--mixed", action="store_true",
                    help="part 3 on ICT faces whose regions vary independently")
    a = ap.parse_args()
    if a.memory_child:
        memory_child(a.memory_child, a.chunk)
        return
    out = {}
    parts = a.part.split(",")
    if "exact" in parts:
        out["exact"] = part_exact(chunk=a.chunk)
        print(json.dumps({"exact": out["exact"]}), flush=True)
    if "memory" in parts:
        out["memory"] = part_memory(tuple(int(s) for s in a.sizes.split(",")), a.chunk)
        print(json.dumps({"memory": out["memory"]}), flush=True)
    if "qc" in parts and a.store:
        out["qc"] = part_qc(a.store)
        print(json.dumps({"qc": out["qc"]}), flush=True)
    if "ntrain" in parts:
        out["ntrain"] = part_ntrain()
        print(json.dumps({"ntrain": out["ntrain"]}), flush=True)
    if "figures" in parts:
        out["figures"] = part_figures(a.store, mixed=a.mixed)
        if a.png:
            from pipeline.modelbuild import plot_evaluation

            plot_evaluation(out["figures"], a.png)
        f = out["figures"]
        i5 = f["c"].index(5) if 5 in f["c"] else None
        if i5 is not None:
            out["figures_summary"] = dict(
                source=f["source"],
                G_surface_regional_5x5_mm=f["regional"]["surface"]["G"],
                G_surface_global_25_mm=f["global"]["surface"]["G"],
                S_surface_regional_5x5_mm=f["regional"]["surface"]["S"],
                S_surface_global_25_mm=f["global"]["surface"]["S"],
                G_regional_5x5_mm=f["regional"]["G"][i5],
                G_global_25_mm=f["global"]["G"][i5], S_regional_5x5_mm=f["regional"]["S"][i5],
                S_global_25_mm=f["global"]["S"][i5], C_regional_5x5=f["regional"]["C"][i5],
                C_global_25=f["global"]["C"][i5])
        print(json.dumps({"figures": out["figures"], "summary": out.get("figures_summary")}),
              flush=True)


if __name__ == "__main__":
    main()
