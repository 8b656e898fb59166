"""Registration robustness over many realistic scans (issue 17 item 4): which good
scans fail, and why.

    OMP_NUM_THREADS=1 python benchmarks/robustness.py [--seeds 3 21 41] [--n 340]
        [--workers 2] [--cache /tmp/mfm-bench-robustness] [--out benchmarks/out]
        [--json FILE]

Synthesizes scans ``0 .. n-1`` of ``mfm synth --profile realistic --seed S`` for
every seed S (``data_synth.make_scan(scan_seed(S, i), "realistic")``: the same
scans as ``mfm synth``), registers each with ``stages.registration.register.register``
(default parameters) on one core per process in a pool of ``--workers``, and
prints a JSON summary and a table of

- every failure: scan id, stage, reason, message;
- every *silent* bad result: a scan that registered with its inner-51 landmark
  error (against the synthetic truth, evaluation only) above 5 mm median;
- failures per 1,000 scans, the landmark error and the CPU seconds per scan
  (median, p95, max), and the registered scans whose median ray distance |t|
  (the resample stage's ``poor_fit`` figure) lies above 1.05 mm.

For each failed or silently bad scan a picture goes to
``OUT/robustness-<scan id>.png``: the scan seen from the front of its true pose
with its true (green) and found (red) landmarks, beside the reference at the
pose the landmark stage chose (T_a T_r), drawn in the same frame.

Per-scan results are cached in ``CACHE/<key>/<scan id>.json``; the key hashes the
stage versions and the default parameters, so a changed stage never serves stale
results and an interrupted run resumes where it stopped.
"""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

SILENT_MM = 5.0          # inner-51 median landmark error of a "silent" bad registration


def registration_key():
    """Short hash of the stage versions and the default registration parameters."""
    from stages.registration import cleanup, landmarks, resample, warp
    from stages.registration.register import RegistrationParams

    text = json.dumps([[m.VERSION for m in (cleanup, landmarks, warp, resample)],
                       RegistrationParams().to_dict()], sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=6).hexdigest()


PROFILE = os.environ.get("MFM_ROBUSTNESS_PROFILE", "realistic")   # set by --profile (workers)


def _scan(seed, index):
    from data_synth import make_scan
    from data_synth.database import scan_id, scan_seed

    return scan_id(PROFILE, seed, index), make_scan(scan_seed(seed, index), PROFILE)


def _one(args):
    """Register one scan (cached): a dict with id, ok, stage/reason/message, the
    inner-51 median landmark error (mm) and the CPU seconds."""
    seed, index, cache = args
    from data_synth.database import scan_id

    sid = scan_id(PROFILE, seed, index)
    path = os.path.join(cache, f"{sid}.json")
    if os.path.exists(path):
        with open(path) as fh:
            return json.load(fh)
    from pipeline.reference import load_reference
    from stages.errors import ScanError
    from stages.registration.register import register

    _, scan = _scan(seed, index)
    out = dict(scan=sid, seed=seed, index=index, ok=True, pose=scan.meta["pose"])
    t0 = time.process_time()
    try:
        reg = register(scan.vertices, scan.faces, load_reference())
        err = np.linalg.norm(reg.landmarks - scan.truth["landmarks"], axis=1)
        hits = reg.kind == 1                       # the resample stage's poor_fit figure
        out.update(lm51_median=float(np.median(err[17:])), coverage=reg.coverage,
                   median_t=float(np.median(np.abs(reg.distance[hits]))))
    except ScanError as e:
        out.update(ok=False, stage=e.stage, reason=e.reason, message=e.message)
    out["cpu_s"] = time.process_time() - t0
    tmp = f"{path}.{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(out, fh)
    os.replace(tmp, path)
    return out


def _frontal(points, R, t):
    """Points (k, 3) of the scan frame in the reference frame of the true pose
    (x right, y up, seen along -z)."""
    return (np.asarray(points, float) - t) @ R


def _true_pose(reference_vertices, truth_vertices):
    """Rotation R (3, 3) and translation t (3,) of the similarity reference -> truth
    (least squares, scale left out)."""
    a0, b0 = reference_vertices.mean(0), truth_vertices.mean(0)
    U, _, Vt = np.linalg.svd((truth_vertices - b0).T @ (reference_vertices - a0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt, b0


def picture(row, png):
    """Render a failed (or silently bad) scan: the scan frontal with its true and
    found landmarks, beside the reference at the landmark stage's pose."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.reference import load_reference
    from pipeline.report import draw_mesh
    from stages.geometry import icp
    from stages.registration.cleanup import cleanup
    from stages.errors import ScanError
    from stages.registration.landmarks import find_landmarks
    from stages.registration.register import RegistrationParams

    ref = load_reference()
    params = RegistrationParams()
    _, scan = _scan(row["seed"], row["index"])
    R, t = _true_pose(ref.vertices, scan.truth["reference_vertices"])
    cl = cleanup(scan.vertices, scan.faces, params.cleanup)
    try:
        lm = find_landmarks(cl.vertices, cl.faces, ref, params.landmarks)
        found, G = lm.landmarks, lm.affine @ lm.rigid
        note = f"landmark stage: scale {lm.scale:.2f}, inliers {lm.inlier_fraction:.0%}"
    except ScanError as e:
        found, G, note = None, None, f"landmark stage: {e.reason}"
    fig, axes = plt.subplots(1, 2, figsize=(8, 4.6))
    sv = _frontal(cl.vertices, R, t)
    draw_mesh(axes[0], sv, cl.faces)
    tl = _frontal(scan.truth["landmarks"], R, t)
    axes[0].scatter(tl[:, 0], tl[:, 1], s=6, c="#2ca02c", zorder=3, label="truth")
    if found is not None:
        fl = _frontal(found, R, t)
        axes[0].scatter(fl[:, 0], fl[:, 1], s=6, c="#d62728", zorder=4, label="found")
    axes[0].legend(loc="lower left", fontsize=7, frameon=False)
    axes[0].set_title("scan (true frontal view)", fontsize=8)
    if G is not None:
        draw_mesh(axes[1], _frontal(icp.apply_transform(G, ref.vertices), R, t), ref.faces,
                  base=(0.55, 0.7, 0.9))
        axes[1].set_xlim(axes[0].get_xlim())
        axes[1].set_ylim(axes[0].get_ylim())
        axes[1].set_title("reference at the landmark stage's pose T_a T_r", fontsize=8)
    else:
        axes[1].axis("off")
    what = (f"{row['stage']} [{row['reason']}] {row['message']}" if not row["ok"] else
            f"registered, inner-51 median error {row['lm51_median']:.1f} mm")
    fig.suptitle(f"{row['scan']}: {what}\n{note}", fontsize=8)
    fig.savefig(png, dpi=90)
    plt.close(fig)


def summarize(rows, seeds, n):
    fails = [r for r in rows if not r["ok"]]
    silent = [r for r in rows if r["ok"] and r["lm51_median"] > SILENT_MM]
    ok = [r for r in rows if r["ok"]]
    lm = np.array([r["lm51_median"] for r in ok]) if ok else np.zeros(1)
    cpu = np.array([r["cpu_s"] for r in rows])
    return dict(
        seeds=list(seeds), n_per_seed=n, scans=len(rows), failed=len(fails),
        failures_per_1000=1000.0 * len(fails) / max(len(rows), 1),
        silent_bad=len(silent),
        lm51_median_of_scans=dict(median=float(np.median(lm)), p95=float(np.percentile(lm, 95)),
                                  max=float(lm.max())),
        cpu_s=dict(median=float(np.median(cpu)), p95=float(np.percentile(cpu, 95)),
                   max=float(cpu.max())),
        failures=[{k: r[k] for k in ("scan", "stage", "reason", "message")} for r in fails],
        silent=[{k: r[k] for k in ("scan", "lm51_median")} for r in silent],
        median_t_over_1_05=[{k: r[k] for k in ("scan", "median_t", "lm51_median")}
                            for r in ok if r["median_t"] > 1.05],
        by_yaw=_by_yaw(rows))


YAW_BINS = (0, 15, 30, 45, 60)   # degrees: |yaw| bins of the per-pose figures


def _by_yaw(rows):
    """Per |yaw| bin: scans, failed, silently bad, inner-51 median of the registered."""
    out = []
    for lo, hi in zip(YAW_BINS[:-1], YAW_BINS[1:]):
        sel = [r for r in rows if "pose" in r and lo <= abs(r["pose"]["yaw"]) < hi]
        ok = [r["lm51_median"] for r in sel if r["ok"]]
        out.append(dict(yaw=f"{lo}-{hi}", scans=len(sel), failed=sum(not r["ok"] for r in sel),
                        silent_bad=sum(r["ok"] and r["lm51_median"] > SILENT_MM for r in sel),
                        lm51_median=float(np.median(ok)) if ok else None,
                        lm51_max=float(np.max(ok)) if ok else None))
    return out


def table(s):
    lines = [f"{s['scans']} {PROFILE} scans (seeds {s['seeds']}, {s['n_per_seed']} each): "
             f"{s['failed']} failed ({s['failures_per_1000']:.1f} per 1,000), "
             f"{s['silent_bad']} registered with inner-51 median > {SILENT_MM:g} mm",
             f"  inner-51 median per scan: median {s['lm51_median_of_scans']['median']:.2f}, "
             f"p95 {s['lm51_median_of_scans']['p95']:.2f}, max "
             f"{s['lm51_median_of_scans']['max']:.2f} mm; CPU per scan median "
             f"{s['cpu_s']['median']:.2f} s, p95 {s['cpu_s']['p95']:.2f}, max "
             f"{s['cpu_s']['max']:.2f}"]
    for b in s["by_yaw"]:
        if b["scans"]:
            lines.append(f"  |yaw| {b['yaw']:>5} deg: {b['scans']:4d} scans, {b['failed']} failed, "
                         f"{b['silent_bad']} bad, inner-51 median {b['lm51_median'] or 0:.2f} "
                         f"(max {b['lm51_max'] or 0:.2f}) mm")
    for f in s["failures"]:
        lines.append(f"  failed {f['scan']}: {f['stage']} [{f['reason']}] {f['message']}")
    for f in s["silent"]:
        lines.append(f"  bad    {f['scan']}: inner-51 median {f['lm51_median']:.1f} mm")
    for f in s["median_t_over_1_05"]:
        lines.append(f"  |t|>1.05 {f['scan']}: median |t| {f['median_t']:.2f} mm, inner-51 "
                     f"median {f['lm51_median']:.1f} mm")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 21, 41],
                    help="database seeds (default 3 21 41)")
    ap.add_argument("--n", type=int, default=340, help="scans per seed (default 340)")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--cache", default="/tmp/mfm-bench-robustness",
                    help="per-scan result cache (resumable)")
    ap.add_argument("--out", default=os.path.join(HERE, "out"),
                    help="folder for the pictures of the failures")
    ap.add_argument("--json", default=None, help="also write the JSON summary here")
    ap.add_argument("--profile", default="realistic",
                    help="mfm synth profile of the scans (default realistic; turned: up to "
                         "60 degrees yaw, 25 pitch and roll)")
    a = ap.parse_args(argv)
    global PROFILE
    PROFILE = os.environ["MFM_ROBUSTNESS_PROFILE"] = a.profile   # spawned workers read it
    cache = os.path.join(a.cache, registration_key())
    os.makedirs(cache, exist_ok=True)
    os.makedirs(a.out, exist_ok=True)
    # index-major: an interrupted run has the first k scans of every seed cached, so
    # a rerun with --n k reports at once
    jobs = [(s, i, cache) for i in range(a.n) for s in a.seeds]
    t0 = time.perf_counter()
    if a.workers > 1:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(a.workers) as pool:
            rows = []
            for k, r in enumerate(pool.imap_unordered(_one, jobs, chunksize=4), 1):
                rows.append(r)
                if k % 50 == 0 or k == len(jobs):
                    print(f"{k}/{len(jobs)} scans, {sum(not x['ok'] for x in rows)} failed, "
                          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    else:
        rows = [_one(j) for j in jobs]
    rows.sort(key=lambda r: (r["seed"], r["index"]))
    s = summarize(rows, a.seeds, a.n)
    for r in rows:
        if not r["ok"] or r["lm51_median"] > SILENT_MM:
            picture(r, os.path.join(a.out, f"robustness-{r['scan']}.png"))
    s["pictures"] = sorted(f"robustness-{f['scan']}.png" for f in s["failures"] + s["silent"])
    text = json.dumps(s, indent=1)
    print(text)
    if a.json:
        with open(a.json, "w") as fh:
            fh.write(text + "\n")
    print()
    print(table(s))


if __name__ == "__main__":
    main()
