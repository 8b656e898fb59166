"""Repair and fit of new faces with the model (issue 6; DESIGN.md §2.7, §4 repair error).

Usage::

    python benchmarks/repair.py [--train 200] [--test 30] [--workers 2]
                                [--model-source truth|registered|both] [--out benchmarks/out]
                                [--scans 30] [--passes 2] [--components 15,30]

Data: ``--train`` realistic synthetic scans (data_synth seeds 0..) give the model,
``--test`` further ones (seeds 100000..) the held-out faces. The model is built by
the pipeline's model builder (``pipeline.modelbuild.build_from_arrays``: generalised
Procrustes, fills, incremental regional PCA, QC) from either

- ``registered``: every training scan registered by ``stages.register.register``
  (registered vertices, valid mask) — the real pipeline, registration errors included;
- ``truth``: the scans' true reference-vertex positions (exact correspondence) —
  isolates the model from the registration.

Repair: each test face keeps only 20% of its 6706 vertices (``blobs``: random
discs of 5-12 mm until 20%; ``patch``: the 20% nearest one random vertex), with
0.2 mm noise (the profile's range noise) on the true positions; RMS error against
the truth on the whole face and on the missing part, for the repair
(``stages.applications.repair``, β by cross-validation; ``repair_joint`` with the
joint prior of the training parameters, what ``mfm repair`` uses on a built store;
``repair`` with the per-region variances; ``model_only`` without the measured part)
and two naive fills that
also keep the measured 20%: the model mean similarity-aligned on the valid part, and
the reference warped by a TPS (``stages.warp.fit_tps``) fitted on ≤ 300 valid vertices.
End to end (``--scans``, seeds 200000..; no test uses them): realistic synthetic
scans *cut* to 20% of the face — the scan's vertices whose nearest true reference
vertex is kept (and lies within 3 mm; the truth only makes the input) with their
triangles, both mask kinds — written to PLY and repaired as ``mfm repair`` does
(``pipeline.appcli.register_file`` with ``partial_registration_params``, then
``stages.applications.repair_scan``, joint prior, ``--passes``); how many register,
and whole-face / missing-part RMS of the registered ones vs the truth, beside the
two naive fills made from the registration's valid part.
``--components``: the same repair rows with models of more components per region
(the catalog's ``model.components``), beside the default c = 5.
Fit: each full test scan is registered and fitted (``stages.applications.fit``, what
``mfm fit`` runs); mean per-vertex error of the reconstruction against the truth and
the fit residual; and the fit of the true faces themselves (no registration error). Prints a table and one JSON line; writes OUT/repair.png (a
repaired face beside its truth) and OUT/repair.json. Scans and registrations are
cached in OUT/cache/<hash of the stage versions and parameters>.
"""
import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

# this folder holds benchmarks/pipeline.py etc.: keep it from shadowing the packages
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

TEST_SEED0 = 100000
SCAN_SEED0 = 200000
CUT_DISTANCE = 3.0
PLACED_RMS = 10.0     # mm: a registered cut scan whose repair is this close to the truth was
                      # put at the right place on the face (the others: a wrong pose)
KEEP = 0.2
NOISE = 0.2


def registration_key():
    """Short hash of the registration code's stage versions and default parameters:
    the cache folder, so that a changed stage never serves stale registrations."""
    import hashlib

    from stages import cleanup, landmarks, resample, warp
    from stages.register import RegistrationParams

    text = json.dumps([[m.VERSION for m in (cleanup, landmarks, warp, resample)],
                       RegistrationParams().to_dict()], sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=6).hexdigest()


def _one(args):
    """make_scan + register (cached): truth (V,3), registered (V,3), valid (V,), ok."""
    seed, cache, do_register = args
    path = os.path.join(cache, f"scan_{seed:06d}.npz")
    if os.path.exists(path):
        d = np.load(path)
        if "registered" in d.files or not do_register:
            return {k: d[k] for k in d.files}
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    from data_synth import make_scan
    from pipeline.reference import load_reference
    from stages.errors import ScanError
    from stages.register import RegistrationParams, register

    scan = make_scan(seed, "realistic")
    out = {"truth": scan.truth["reference_vertices"].astype(np.float64)}
    if do_register:
        t0 = time.process_time()
        try:
            reg = register(scan.vertices, scan.faces, load_reference(), RegistrationParams())
            out.update(registered=reg.registered, valid=reg.valid, ok=np.array(True))
        except ScanError as exc:
            V = len(out["truth"])
            out.update(registered=np.zeros((V, 3)), valid=np.zeros(V, bool), ok=np.array(False),
                       error=np.array(str(exc)))
        out["cpu"] = np.array(time.process_time() - t0)
    np.savez_compressed(path + ".tmp.npz", **out)
    os.replace(path + ".tmp.npz", path)
    return out


def load_scans(seeds, cache, workers, do_register=True):
    jobs = [(s, cache, do_register) for s in seeds]
    if workers <= 1:
        return [_one(j) for j in jobs]
    with ProcessPoolExecutor(workers) as ex:
        return list(ex.map(_one, jobs, chunksize=2))


def blobs_mask(ref_v, rng, frac=KEEP):
    V = len(ref_v)
    keep = np.zeros(V, bool)
    while keep.mean() < frac:
        c = ref_v[rng.integers(V)]
        keep |= np.linalg.norm(ref_v - c, axis=1) < rng.uniform(5.0, 12.0)
    return keep


def patch_mask(ref_v, rng, frac=KEEP):
    d = np.linalg.norm(ref_v - ref_v[rng.integers(len(ref_v))], axis=1)
    keep = np.zeros(len(ref_v), bool)
    keep[np.argsort(d)[:int(round(frac * len(ref_v)))]] = True
    return keep


def rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def naive_fills(model_mean, ref_v, meas, keep, rng):
    """(mean fill, TPS fill), both keeping the measured valid vertices (V, 3) mm."""
    from stages.procrustes import apply_similarity, similarity_procrustes as similarity
    from stages.warp import apply_tps, fit_tps

    mean = apply_similarity(model_mean, *similarity(model_mean[keep], meas[keep]))
    vid = np.flatnonzero(keep)
    sub = vid[rng.choice(len(vid), min(300, len(vid)), replace=False)]
    tps = apply_tps(fit_tps(ref_v[sub], meas[sub], 0.0), ref_v)
    for f in (mean, tps):
        f[keep] = meas[keep]
    return mean, tps


def cut_scan(vertices, faces, truth, keep, max_distance=CUT_DISTANCE):
    """The part of a scan (vertices (n,3) mm, faces (m,3)) over the kept reference
    vertices: scan vertices whose nearest true reference vertex (truth (V,3) mm) is
    kept and within ``max_distance`` mm, and the triangles among them."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(truth).query(vertices)
    k = keep[i] & (d < max_distance)
    f = faces[k[faces].all(1)]
    used = np.zeros(len(vertices), bool)
    used[f.ravel()] = True
    return vertices[used], (np.cumsum(used) - 1)[f]


def end_to_end(model, prior_cov, ref, n, passes, tmp):
    """Cut scans registered and repaired as ``mfm repair`` does; rows per mask kind."""
    from data_synth import make_scan
    from pipeline.appcli import partial_registration_params, register_file
    from pipeline.io import write_ply
    from stages import applications as A
    from stages.errors import ScanError

    mb_ = A.model_basis(model)
    params = partial_registration_params()
    rows, example = {}, {}
    for kind, maskfn in (("blobs", blobs_mask), ("patch", patch_mask)):
        r = {k: [] for k in ("repair", "pass1", "mean", "tps")}
        fails, t_cpu = [], []
        for seed in range(SCAN_SEED0, SCAN_SEED0 + n):
            scan = make_scan(seed, "realistic")
            truth = scan.truth["reference_vertices"].astype(np.float64)
            rng = np.random.default_rng(seed)
            keep = maskfn(ref.vertices, rng)
            v, f = cut_scan(scan.vertices, scan.faces, truth, keep)
            path = os.path.join(tmp, f"cut_{kind}_{seed}.ply")
            write_ply(path, v, f)
            t0 = time.process_time()
            try:
                reg, _, _ = register_file(path, "mm", params)
            except ScanError as exc:
                fails.append(f"{seed}: {exc.stage}/{exc.reason}")
                continue
            rep, valid, info = A.repair_scan(model, reg.registered, reg.valid,
                                             reg.cleaned_vertices, passes=passes, basis=mb_,
                                             prior_cov=prior_cov)
            p1 = A.repair(model, reg.registered, reg.valid, basis=mb_, prior_cov=prior_cov)
            t_cpu.append(time.process_time() - t0)
            meas = np.where(reg.valid[:, None], reg.registered, np.nan)
            mean, tps = naive_fills(mb_.mean, ref.vertices, meas, reg.valid, rng)
            for k, fc in (("repair", rep.vertices), ("pass1", p1.vertices), ("mean", mean),
                          ("tps", tps)):
                r[k].append((rms(fc, truth), rms(fc[~keep], truth[~keep])))
            if kind not in example:
                example[kind] = (truth, np.where(keep[:, None], truth, np.nan), rep.vertices, tps)
        placed = np.array([w < PLACED_RMS for w, _ in r["repair"]], bool)
        out = {"n": n, "registered": n - len(fails), "failed": fails,
               "placed": int(placed.sum()),
               "cpu_s_per_scan": float(np.mean(t_cpu)) if t_cpu else None}
        for k, v in r.items():
            if v:
                v = np.asarray(v)
                out[k] = {"whole_rms_mm": float(v[:, 0].mean()),
                          "missing_rms_mm": float(v[:, 1].mean()),
                          "whole_rms_median_mm": float(np.median(v[:, 0]))}
                if placed.any():
                    out[k]["placed_whole_rms_mm"] = float(v[placed, 0].mean())
                    out[k]["placed_missing_rms_mm"] = float(v[placed, 1].mean())
        if placed.any():
            better = min(out["mean"]["placed_whole_rms_mm"], out["tps"]["placed_whole_rms_mm"])
            out["reduction_vs_better_naive_placed"] = 1.0 - out["repair"]["placed_whole_rms_mm"] / better
        if r["repair"]:
            better = min(out["mean"]["whole_rms_mm"], out["tps"]["whole_rms_mm"])
            out["reduction_vs_better_naive"] = 1.0 - out["repair"]["whole_rms_mm"] / better
        rows[kind] = out
    return rows, example


def build(faces, valid, ref, components=None):
    """The model of faces (N, V, 3) mm with the catalog defaults (``components`` per
    region if given)."""
    from pipeline import modelbuild as mb
    from stages.regions import regions_from_reference

    params = None if components is None else {**mb.DEFAULTS, "components": int(components)}
    return mb.build_from_arrays(faces, valid, regions_from_reference(ref), ref, params)


def joint_prior(result, faces, valid):
    """Covariance of the training parameters (cK, cK): the joint prior, computed as
    ``pipeline.appcli.joint_prior`` does from a store (faces aligned to the Procrustes
    mean and filled by the model builder, then projected)."""
    from pipeline import modelbuild as mb
    from stages import applications as A
    from stages import pca

    model, target = result["model"], result["target"]
    ids = list(result["used"])
    aligned, _ = mb._prepared(mb.ArrayFaces(faces, valid), ids, target, model,
                              result["params"]["beta"])
    return A.parameter_covariance(np.stack([pca.project(model, f) for f in aligned]))


def evaluate(model, prior_cov, tests, ref, rng_seed=0):
    """Repair rows per mask kind and the fit of the full test scans."""
    from stages import applications as A

    mb_ = A.model_basis(model)
    rows = {}
    example = {}
    for kind, maskfn in (("blobs", blobs_mask), ("patch", patch_mask)):
        rng = np.random.default_rng(rng_seed)
        r = {k: [] for k in ("repair", "repair_joint", "model_only", "mean", "tps")}
        t_rep = []
        betas = []
        for i, sc in enumerate(tests):
            truth = sc["truth"]
            keep = maskfn(ref.vertices, rng)
            meas = truth + rng.normal(0.0, NOISE, truth.shape)
            scan = np.where(keep[:, None], meas, np.nan)
            t0 = time.process_time()
            rep = A.repair(model, scan, keep, basis=mb_)
            t_rep.append(time.process_time() - t0)
            betas.append(rep.beta)
            repj = A.repair(model, scan, keep, basis=mb_, prior_cov=prior_cov)
            mean, tps = naive_fills(mb_.mean, ref.vertices, meas, keep, rng)
            for k, f in (("repair", rep.vertices), ("repair_joint", repj.vertices),
                         ("model_only", rep.model_face), ("mean", mean), ("tps", tps)):
                r[k].append((rms(f, truth), rms(f[~keep], truth[~keep])))
            if i == 0:
                example[kind] = (truth, scan, repj.vertices, tps)
        out = {}
        for k, v in r.items():
            v = np.asarray(v)
            out[k] = {"whole_rms_mm": float(v[:, 0].mean()), "missing_rms_mm": float(v[:, 1].mean()),
                      "whole_rms_median_mm": float(np.median(v[:, 0]))}
        better = min(out["mean"]["whole_rms_mm"], out["tps"]["whole_rms_mm"])
        out["reduction_vs_better_naive"] = 1.0 - out["repair_joint"]["whole_rms_mm"] / better
        out["reduction_vs_better_naive_diagonal"] = 1.0 - out["repair"]["whole_rms_mm"] / better
        out["beta_median_mm2"] = float(np.median(betas))
        out["cpu_s_per_repair"] = float(np.mean(t_rep))
        rows[kind] = out
    # fit of the full scans (registered)
    fit_err, fit_res, n_fail = [], [], 0
    exact = [np.mean(np.linalg.norm(A.fit(model, sc["truth"], basis=mb_).reconstruction
                                    - sc["truth"], axis=1)) for sc in tests]
    for sc in tests:
        if "registered" not in sc or not bool(sc["ok"]):
            n_fail += 1
            continue
        res = A.fit(model, sc["registered"], sc["valid"], basis=mb_)
        fit_err.append(np.mean(np.linalg.norm(res.reconstruction - sc["truth"], axis=1)))
        fit_res.append(res.rms)
    rows["fit"] = {"n": len(fit_err), "failed_registration": n_fail,
                   "reconstruction_mean_error_mm": float(np.mean(fit_err)) if fit_err else None,
                   "residual_rms_mm": float(np.mean(fit_res)) if fit_res else None,
                   "true_face_mean_error_mm": float(np.mean(exact))}
    return rows, example


def draw(example, ref, path):
    from stages.procrustes import apply_similarity, similarity_procrustes as similarity

    faces, titles, values = [], [], []
    for kind, (truth, scan, rep, tps) in example.items():
        T = similarity(truth, ref.vertices)
        err = np.linalg.norm(rep - truth, axis=1)
        for f, t, v in ((truth, f"truth ({kind})", None), (scan, "kept 20%", None),
                        (rep, f"repaired (RMS {rms(rep, truth):.2f} mm)", None),
                        (rep, "repair error", err),
                        (tps, f"TPS fill (RMS {rms(tps, truth):.2f} mm)", None)):
            faces.append(apply_similarity(f, *T))
            titles.append(t)
            values.append(v)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.report import draw_mesh

    n = len(faces)
    ncols = 5
    fig, axes = plt.subplots(n // ncols, ncols, figsize=(2.6 * ncols, 3.2 * (n // ncols)),
                             squeeze=False)
    for ax, f, t, v in zip(axes.ravel(), faces, titles, values):
        sm = draw_mesh(ax, f, ref.faces, values=v, cmap="magma", vmin=0.0 if v is not None else None,
                       vmax=5.0 if v is not None else None)
        ax.set_xlim(ref.vertices[:, 0].min() - 5, ref.vertices[:, 0].max() + 5)
        ax.set_ylim(ref.vertices[:, 1].min() - 5, ref.vertices[:, 1].max() + 5)
        ax.set_title(t, fontsize=8)
        if sm is not None:
            fig.colorbar(sm, ax=ax, shrink=0.7, label="mm")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=200)
    ap.add_argument("--test", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--model-source", choices=["truth", "registered", "both"], default="both")
    ap.add_argument("--scans", type=int, default=30,
                    help="cut scans repaired end to end (0: skip)")
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--components", default="",
                    help="comma-separated c per region: also repair with models of these "
                         "many components (the main rows keep the catalog's c = 5)")
    ap.add_argument("--skip-masked", action="store_true",
                    help="only the end-to-end cut scans (model from the truth)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "out"))
    a = ap.parse_args(argv)
    from pipeline.reference import load_reference

    cache = os.path.join(a.out, "cache", registration_key())
    os.makedirs(cache, exist_ok=True)
    ref = load_reference()
    sweep = [int(c) for c in a.components.split(",") if c.strip()]
    t0 = time.time()
    need_reg = a.model_source in ("registered", "both")
    train = load_scans(range(a.train), cache, a.workers, do_register=need_reg)
    tests = [] if a.skip_masked else load_scans(range(TEST_SEED0, TEST_SEED0 + a.test), cache,
                                                a.workers)
    t_data = time.time() - t0
    sources = ["truth", "registered"] if a.model_source == "both" else [a.model_source]
    models = {}
    report = {"train": a.train, "test": a.test, "keep": KEEP, "noise_mm": NOISE,
              "data_seconds": t_data}
    example = None
    for src in sources:
        t1 = time.time()
        if src == "truth":
            faces = np.stack([s["truth"] for s in train])
            valid = None
        else:
            ok = [s for s in train if bool(s["ok"])]
            faces = np.stack([s["registered"] for s in ok])
            valid = np.stack([s["valid"] for s in ok])
            report["registered_train_failed"] = len(train) - len(ok)
        res = build(faces, valid, ref)
        C = joint_prior(res, faces, valid)
        models[src] = (res["model"], C)
        if a.skip_masked:
            continue
        rows, ex = evaluate(res["model"], C, tests, ref)
        rows["model_seconds"] = time.time() - t1
        rows["n_train_used"] = len(res["used"])
        report[src] = rows
        if example is None:
            example = ex
        for c in sweep:
            res_c = build(faces, valid, ref, c)
            rows_c, _ = evaluate(res_c["model"], joint_prior(res_c, faces, valid), tests, ref)
            report.setdefault("components", {}).setdefault(str(c), {})[src] = rows_c
    if a.scans:
        import tempfile

        src = "registered" if "registered" in models else sources[0]
        with tempfile.TemporaryDirectory() as tmp:
            t1 = time.time()
            e2e, ex = end_to_end(*models[src], ref, a.scans, a.passes, tmp)
        e2e["model"] = src
        e2e["passes"] = a.passes
        e2e["seconds"] = time.time() - t1
        report["end_to_end"] = e2e
        draw(ex, ref, os.path.join(a.out, "repair_end_to_end.png"))
    if example is not None:
        draw(example, ref, os.path.join(a.out, "repair.png"))
    print(f"{a.train} training scans, {a.test} test faces, {int(KEEP * 100)}% kept, "
          f"noise {NOISE} mm (data {t_data:.0f} s)")
    print(f"{'model':<11}{'mask':<7}{'method':<14}{'whole RMS':>10}{'missing RMS':>13}")
    for src in ([] if a.skip_masked else sources):
        for kind in ("blobs", "patch"):
            r = report[src][kind]
            for k in ("repair_joint", "repair", "model_only", "mean", "tps"):
                print(f"{src:<11}{kind:<7}{k:<14}{r[k]['whole_rms_mm']:>10.3f}"
                      f"{r[k]['missing_rms_mm']:>13.3f}")
            print(f"{'':<18}repair (joint prior) vs better naive fill: "
                  f"{100 * r['reduction_vs_better_naive']:.1f}% lower (diagonal prior "
                  f"{100 * r['reduction_vs_better_naive_diagonal']:.1f}%); beta median {r['beta_median_mm2']:.3g} mm^2; "
                  f"{r['cpu_s_per_repair']:.2f} CPU s/repair")
        for c in sweep:
            for kind in ("blobs", "patch"):
                r = report["components"][str(c)][src][kind]
                print(f"{src:<11}{kind:<7}{'c = ' + str(c):<14}{r['repair_joint']['whole_rms_mm']:>10.3f}"
                      f"{r['repair_joint']['missing_rms_mm']:>13.3f}   "
                      f"{100 * r['reduction_vs_better_naive']:.1f}% below the better naive fill")
        f = report[src]["fit"]
        print(f"{src:<11}fit of {f['n']} full registered test scans: reconstruction mean error "
              f"{f['reconstruction_mean_error_mm']:.3f} mm, fit residual RMS {f['residual_rms_mm']:.3f} mm; "
              f"fit of the true faces (exact correspondence): mean error {f['true_face_mean_error_mm']:.3f} mm")
    if a.scans:
        e = report["end_to_end"]
        print(f"end to end: {a.scans} realistic scans cut to {int(KEEP * 100)}% of the face, "
              f"registered for a partial scan and repaired ({a.passes} passes, {e['model']} model)")
        for kind in ("blobs", "patch"):
            r = e[kind]
            print(f"{'cut':<11}{kind:<7}registered {r['registered']}/{r['n']}, of them placed "
                  f"right (repair RMS < {PLACED_RMS:g} mm) {r['placed']}"
                  + (f"; failed: {', '.join(r['failed'])}" if r["failed"] else ""))
            print(f"{'':<18}{'method':<14}{'whole RMS':>10}{'missing RMS':>13}{'median whole':>14}"
                  f"{'placed whole':>14}{'placed missing':>16}")
            for k in ("repair", "pass1", "mean", "tps"):
                if k in r:
                    q = r[k]
                    print(f"{'cut':<11}{kind:<7}{k:<14}{q['whole_rms_mm']:>10.3f}"
                          f"{q['missing_rms_mm']:>13.3f}{q['whole_rms_median_mm']:>14.3f}"
                          f"{q.get('placed_whole_rms_mm', float('nan')):>14.3f}"
                          f"{q.get('placed_missing_rms_mm', float('nan')):>16.3f}")
            if "reduction_vs_better_naive" in r:
                print(f"{'':<18}repair vs better naive fill: {100 * r['reduction_vs_better_naive']:.1f}% "
                      f"lower (placed ones: {100 * r.get('reduction_vs_better_naive_placed', float('nan')):.1f}%); "
                      f"{r['cpu_s_per_scan']:.2f} CPU s/scan")
    with open(os.path.join(a.out, "repair.json"), "w") as fh:
        json.dump(report, fh, indent=1)
    print(json.dumps(report))


if __name__ == "__main__":
    sys.exit(main())
