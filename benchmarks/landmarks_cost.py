"""CPU of the landmark stage's variants on the same scans, interleaved in one process
(issue 29 item 3; not a test). Prints a table and JSON.

    OMP_NUM_THREADS=1 python benchmarks/landmarks_cost.py [--profile realistic] [--n 20]
        [--seed 3] [--json OUT]

Variants: ``v11`` (start search yaws +-45, pitches +-20, 48 starts, no free-space term,
no turned-face search: landmarks v11's defaults), ``wide grid`` (the turned-face grid
for every scan: yaws +-67.5, pitches +-30, 72 starts), ``v12`` (the v11 grid,
the free-space term, the turned-face search only when the answer is doubted; no
expression prior), ``default`` (v13: v12 with the expression prior). Each scan
is cleaned once; the variants run on it in turn (the order rotated per scan), timed by
``time.process_time``; the inner-51 median against the synthetic truth beside.
"""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def variants():
    from stages.registration.landmarks import LandmarkParams

    d = LandmarkParams()
    return {"v11": LandmarkParams(turned_search=False, free_space_weight=0.0,
                                  expression_iterations=0),
            "wide grid": LandmarkParams(turned_search=False, init_yaws=d.turned_yaws,
                                        init_pitches=d.turned_pitches,
                                        coarse_keep=d.turned_keep, expression_iterations=0),
            "v12": LandmarkParams(expression_iterations=0),
            "default": d}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    from data_synth import make_scan
    from data_synth.database import scan_seed
    from pipeline.reference import load_reference
    from stages.errors import ScanError
    from stages.registration.cleanup import cleanup
    from stages.registration.landmarks import find_landmarks

    ref = load_reference()
    V = variants()
    names = list(V)
    cpu = {k: [] for k in names}
    err = {k: [] for k in names}
    for i in range(a.n):
        sc = make_scan(scan_seed(a.seed, i), a.profile)
        cl = cleanup(sc.vertices, sc.faces)
        order = names[i % len(names):] + names[:i % len(names)]
        for k in order:
            t0 = time.process_time()
            try:
                lm = find_landmarks(cl.vertices, cl.faces, ref, V[k])
                e = float(np.median(np.linalg.norm(lm.landmarks - sc.truth["landmarks"],
                                                   axis=1)[17:]))
            except ScanError:
                e = float("nan")
            cpu[k].append(time.process_time() - t0)
            err[k].append(e)
        print(f"{i + 1}/{a.n}", file=sys.stderr, flush=True)
    doc = dict(profile=a.profile, seed=a.seed, n=a.n, variants={
        k: dict(cpu_median_s=float(np.median(cpu[k])), cpu_mean_s=float(np.mean(cpu[k])),
                cpu_p95_s=float(np.percentile(cpu[k], 95)),
                ratio_to_v11=float(np.sum(cpu[k]) / np.sum(cpu["v11"])),
                failed=int(np.isnan(err[k]).sum()),
                inner51_median_mm=float(np.nanmedian(err[k]))) for k in names})
    print(f"{'variant':12s}{'CPU median s':>14s}{'CPU mean s':>12s}{'total / v11':>13s}"
          f"{'failed':>8s}{'inner-51 mm':>13s}")
    for k, v in doc["variants"].items():
        print(f"{k:12s}{v['cpu_median_s']:14.3f}{v['cpu_mean_s']:12.3f}{v['ratio_to_v11']:13.2f}"
              f"{v['failed']:8d}{v['inner51_median_mm']:13.2f}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
