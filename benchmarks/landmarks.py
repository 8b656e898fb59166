"""Benchmark of the landmark stage alone (three-stage ICP, DESIGN.md §2.2) against synthetic truth.

Makes ``mfm synth`` scans (``data_synth.make_scan``), cleans them (``stages.registration.cleanup``),
runs ``stages.registration.landmarks.find_landmarks`` and prints a table and a JSON summary:
landmark error ‖q_i − q_i^true‖ (mm; median, mean, p95 over scans × landmarks) for
the inner 51 (indices 17–67) and the jawline 17 (0–16) apart, the medians per group
(jaw, brows, nose, eyes, mouth: ``stages.template.calibrate.GROUPS``), the same after the
global stages only (T_a·T_r·p_i), the share of scans whose inner-51 median is
≤ 1.5 / 3 mm, failures with their reasons, and seconds per scan (wall and CPU).

Run on one core::

    OMP_NUM_THREADS=1 python benchmarks/landmarks.py --realistic 20 --hard 10

Seeds start at 1000 (realistic) and 2000 (hard) unless given; no test uses them.
``--db DB/realistic`` measures the scans of a database written by
``data_synth.write_database`` instead (e.g. the registration benchmark's
``/tmp/mfm-bench-registration/realistic``, read through ``pipeline.io.read_mesh``
like ``mfm register``). ``--baseline`` also runs landmarks v9's local stage
(``local_normal_weight`` 0, ``blend_sigma`` 7) on the same cleaned scans in the
same run, for an A/B comparison.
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


def _scans(profile, seeds, db):
    """(seed or scan id, vertices, faces, truth landmarks (68, 3)) per scan."""
    if db:
        import glob as _glob

        from data_synth.database import load_truth
        from pipeline.io import read_mesh

        files = sorted(_glob.glob(os.path.join(db, "scans", "*.ply")))[:len(seeds)]
        for path in files:
            sid = os.path.splitext(os.path.basename(path))[0]
            v, f = read_mesh(path)
            yield sid, v, f, load_truth(os.path.join(db, "truth", sid + ".npz"))["landmarks"]
        return
    from data_synth import make_scan

    for seed in seeds:
        sc = make_scan(seed, profile)
        yield seed, sc.vertices, sc.faces, sc.truth["landmarks"]


def run(profile, seeds, params, db=None):
    from pipeline.reference import load_reference
    from stages.geometry import icp
    from stages.template.calibrate import GROUPS
    from stages.registration.cleanup import cleanup
    from stages.errors import ScanError
    from stages.registration.landmarks import find_landmarks

    ref = load_reference()
    errs, glob, wall, cpu, fails, per_scan = [], [], [], [], [], []
    for seed, sv, sf, truth in _scans(profile, seeds, db):
        try:
            cl = cleanup(sv, sf)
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
        "groups": {g: stats(E[:, list(r)]) for g, r in GROUPS.items()},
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
    ap.add_argument("--db", help="measure the first --realistic scans of this database "
                                 "folder (scans/, truth/) instead of make_scan seeds")
    ap.add_argument("--baseline", action="store_true",
                    help="also run landmarks v9's local stage on the same scans (A/B)")
    ap.add_argument("--json", help="also write the summary to this file")
    args = ap.parse_args(argv)
    import dataclasses

    from stages.registration.landmarks import VERSION, LandmarkParams

    configs = [(f"v{VERSION}", LandmarkParams())]
    if args.baseline:
        configs.append(("v9", dataclasses.replace(LandmarkParams(), local_normal_weight=0.0,
                                                   blend_sigma=7.0)))
    out = {"version": VERSION, "results": []}
    for prof, n, s0 in (("realistic", args.realistic, args.seed_realistic),
                        ("hard", 0 if args.db else args.hard, args.seed_hard)):
        if n > 0:
            for name, params in configs:
                r = run(prof, range(s0, s0 + n), params, args.db if prof == "realistic" else None)
                r["config"] = name
                out["results"].append(r)
    hdr = (f"{'profile':9s} {'cfg':>4s} {'ok/n':>6s} {'inner51 med':>11s} {'mean':>6s} {'p95':>6s} "
           f"{'global med':>10s} {'jaw17 med':>9s} {'p95':>6s} {'<=1.5':>6s} {'<=3':>4s} "
           f"{'s/scan cpu':>10s} {'wall':>6s}")
    print(hdr)
    for r in out["results"]:
        i, j = r["inner51"], r["jaw17"]
        f = lambda x: f"{x:.2f}" if x is not None else "-"
        print(f"{r['profile']:9s} {r['config']:>4s} {r['n_ok']:>3d}/{r['n_scans']:<2d} {f(i['median']):>11s} "
              f"{f(i['mean']):>6s} {f(i['p95']):>6s} {f(r['inner51_global_only']['median']):>10s} "
              f"{f(j['median']):>9s} {f(j['p95']):>6s} {r['scans_inner_median_le_1.5']:>6d} "
              f"{r['scans_inner_median_le_3']:>4d} {f(r['seconds_cpu']['median']):>10s} "
              f"{f(r['seconds_wall']['median']):>6s}")
        print("    group medians (p95): " + ", ".join(
            f"{g} {f(x['median'])} ({f(x['p95'])})" for g, x in r["groups"].items()))
        for fl in r["failures"]:
            print(f"  failed: seed {fl['seed']} {fl['stage']} [{fl['reason']}] {fl.get('message', '')}")
    summary = {k: v for k, v in out.items()}
    print(json.dumps(summary, default=float))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(summary, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
