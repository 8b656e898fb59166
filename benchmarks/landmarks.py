"""Benchmark of the landmark stage alone (three-stage ICP, DESIGN.md §2.2) against synthetic truth.

Makes ``mfm synth`` scans (``data_synth.make_scan``), cleans them (``stages.cleanup``),
runs ``stages.landmarks.find_landmarks`` and prints a table and a JSON summary:
landmark error ‖q_i − q_i^true‖ (mm; median, mean, p95 over scans × landmarks) for
the inner 51 (indices 17–67) and the jawline 17 (0–16) apart, the same after the
global stages only (T_a·T_r·p_i), the share of scans whose inner-51 median is
≤ 1.5 / 3 mm, failures with their reasons, and seconds per scan (wall and CPU).

Run on one core::

    OMP_NUM_THREADS=1 python benchmarks/landmarks.py --realistic 20 --hard 10

Seeds start at 1000 (realistic) and 2000 (hard) unless given; no test uses them.
"""
import argparse
import json
import os
import sys
import time

import numpy as np

# run as a script, this folder comes first on sys.path and its pipeline.py would shadow
# the package
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]


def run(profile, seeds, params):
    from data_synth import make_scan
    from pipeline.reference import load_reference
    from stages import icp
    from stages.cleanup import cleanup
    from stages.errors import ScanError
    from stages.landmarks import find_landmarks

    ref = load_reference()
    errs, glob, wall, cpu, fails, per_scan = [], [], [], [], [], []
    for seed in seeds:
        sc = make_scan(seed, profile)
        try:
            cl = cleanup(sc.vertices, sc.faces)
        except ScanError as e:
            fails.append({"seed": seed, "stage": e.stage, "reason": e.reason})
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            r = find_landmarks(cl.vertices, cl.faces, ref, params)
        except ScanError as e:
            fails.append({"seed": seed, "stage": e.stage, "reason": e.reason,
                          "message": e.message})
            continue
        finally:
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        truth = sc.truth["landmarks"]
        e = np.linalg.norm(r.landmarks - truth, axis=1)
        g = np.linalg.norm(icp.apply_transform(r.affine @ r.rigid, ref.landmark_points) - truth,
                           axis=1)
        errs.append(e)
        glob.append(g)
        per_scan.append({"seed": seed, "inner_median": float(np.median(e[17:])),
                         "jaw_median": float(np.median(e[:17])), "rms": r.rms,
                         "inlier_fraction": r.inlier_fraction, "scale": r.scale})
    E = np.array(errs).reshape(-1, 68)
    G = np.array(glob).reshape(-1, 68)

    def stats(a):
        a = np.asarray(a).ravel()
        if not len(a):
            return {"median": None, "mean": None, "p95": None}
        return {"median": float(np.median(a)), "mean": float(a.mean()),
                "p95": float(np.percentile(a, 95))}

    med = np.median(E[:, 17:], axis=1) if len(E) else np.zeros(0)
    return {
        "profile": profile, "n_scans": len(seeds), "n_ok": len(errs),
        "inner51": stats(E[:, 17:]), "jaw17": stats(E[:, :17]),
        "inner51_global_only": stats(G[:, 17:]),
        "scans_inner_median_le_1.5": int((med <= 1.5).sum()),
        "scans_inner_median_le_3": int((med <= 3.0).sum()),
        "failures": fails,
        "seconds_wall": stats(wall), "seconds_cpu": stats(cpu),
        "per_scan": per_scan,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realistic", type=int, default=20, help="number of realistic scans")
    ap.add_argument("--hard", type=int, default=10, help="number of hard scans")
    ap.add_argument("--seed-realistic", type=int, default=1000)
    ap.add_argument("--seed-hard", type=int, default=2000)
    ap.add_argument("--json", help="also write the summary to this file")
    args = ap.parse_args(argv)
    from stages.landmarks import VERSION, LandmarkParams

    params = LandmarkParams()
    out = {"version": VERSION, "results": []}
    for prof, n, s0 in (("realistic", args.realistic, args.seed_realistic),
                        ("hard", args.hard, args.seed_hard)):
        if n > 0:
            out["results"].append(run(prof, range(s0, s0 + n), params))
    hdr = (f"{'profile':9s} {'ok/n':>6s} {'inner51 med':>11s} {'mean':>6s} {'p95':>6s} "
           f"{'global med':>10s} {'jaw17 med':>9s} {'p95':>6s} {'<=1.5':>6s} {'<=3':>4s} "
           f"{'s/scan cpu':>10s} {'wall':>6s}")
    print(hdr)
    for r in out["results"]:
        i, j = r["inner51"], r["jaw17"]
        f = lambda x: f"{x:.2f}" if x is not None else "-"
        print(f"{r['profile']:9s} {r['n_ok']:>3d}/{r['n_scans']:<2d} {f(i['median']):>11s} "
              f"{f(i['mean']):>6s} {f(i['p95']):>6s} {f(r['inner51_global_only']['median']):>10s} "
              f"{f(j['median']):>9s} {f(j['p95']):>6s} {r['scans_inner_median_le_1.5']:>6d} "
              f"{r['scans_inner_median_le_3']:>4d} {f(r['seconds_cpu']['median']):>10s} "
              f"{f(r['seconds_wall']['median']):>6s}")
        for fl in r["failures"]:
            print(f"  failed: seed {fl['seed']} {fl['stage']} [{fl['reason']}] {fl.get('message', '')}")
    summary = {k: v for k, v in out.items()}
    print(json.dumps(summary, default=float))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(summary, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
