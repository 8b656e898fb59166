"""Registration benchmark (issue 3): accuracy and speed of cleanup -> landmarks ->
warp -> resample against the exact truth of synthetic scans, beside the peer
``trimesh.registration.nricp_amberg``.

    OMP_NUM_THREADS=1 python benchmarks/registration.py [--realistic 50] [--hard 20]
        [--db /tmp/mfm-bench-registration] [--out OUT] [--peer 4] [--json FILE]

Writes the scans once with ``data_synth.write_database`` (realistic seed 1000,
hard seed 1001: no test uses them) to ``DB/<profile>/{scans,truth}``, reads each
scan back through ``pipeline.io.read_mesh`` and runs ``stages.registration.register.register``
(single process, one BLAS thread). Figures (DESIGN.md §4):

- landmark error ||q_i − q_i^true|| (mm): inner 51 (17–67) and jawline (0–16);
  median, mean, p95 over scans × landmarks;
- correspondence error over valid ∧ covered vertices (mm): median, mean, p95;
- coverage = |valid ∧ covered| / |covered| per scan (median, min); beside it the
  price of the rim rules: the share of *uncovered* vertices marked valid (placed
  at a hole's rim) with their error, and the error of the filled vertices;
- failures with stage and reason; on ``hard``, scans that registered with an
  inner-51 median above 3 mm (silent bad results);
- seconds per stage and for the four stages (median, p90), wall clock and CPU
  time of this process (the one-core cost; the machine may be shared).

Beside the default configuration the same cleaned scans and landmarks are
resampled with the paper's pure method (rays only: no rim/back-face rules, no
residual check) and with ``method=refined``, so the effect of each is measured.
A diagnostic row (evaluation only) feeds our warp + resample the *true*
landmarks: the gap to the default row is the landmark stage's share of the
correspondence error.
The peer runs on the first ``--peer`` realistic scans (it takes tens of seconds
per scan) from our rigid start T_r (reference → cleaned scan).

``--out OUT`` also writes ``OUT/<profile>/<scan_id>/registration.npz`` and
``OUT/<profile>/<scan_id>.seconds`` so that
``python /work/shared/tools/score_registration.py DB/realistic OUT/realistic``
scores the same run independently.
"""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import glob  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from pipeline.io import read_mesh  # noqa: E402
from pipeline.reference import load_reference  # noqa: E402
from stages.errors import ScanError  # noqa: E402
from stages.registration.register import STAGES, RegistrationParams, register  # noqa: E402
from stages.registration.resample import resample  # noqa: E402
from stages.registration.warp import warp  # noqa: E402

PROFILE_SEEDS = {"realistic": 1000, "hard": 1001}


def ensure_database(db, profile, n):
    """DB/<profile> with at least n scans (written once; reused when present)."""
    from data_synth.database import write_database

    out = os.path.join(db, profile)
    have = sorted(glob.glob(os.path.join(out, "scans", "*.ply")))
    if len(have) < n:
        write_database(out, n, seed=PROFILE_SEEDS[profile], profile=profile, progress=True)
        have = sorted(glob.glob(os.path.join(out, "scans", "*.ply")))
    return out, have[:n]


def stats(x):
    x = np.asarray(x, float)
    if x.size == 0:
        return dict(median=float("nan"), mean=float("nan"), p95=float("nan"))
    return dict(median=float(np.median(x)), mean=float(x.mean()), p95=float(np.percentile(x, 95)))


def score(registered, valid, landmarks, truth):
    """Per-scan errors: (inner-51 errors, jaw errors, correspondence errors, coverage)."""
    cov = truth["covered"].astype(bool)
    m = cov & valid
    corr = np.linalg.norm(registered - truth["reference_vertices"], axis=1)[m]
    coverage = m.sum() / max(cov.sum(), 1)
    if landmarks is None:
        return None, None, corr, coverage
    le = np.linalg.norm(landmarks - truth["landmarks"], axis=1)
    return le[17:], le[:17], corr, coverage


def uncovered_valid(registered, valid, truth):
    """The price of rim rules: (valid vertices whose true point is *not* on the scan
    (k,), errors of those (k,) mm, errors of the filled (invalid) vertices (j,) mm,
    number of uncovered vertices)."""
    cov = truth["covered"].astype(bool)
    e = np.linalg.norm(registered - truth["reference_vertices"], axis=1)
    return e[valid & ~cov], e[~valid], int((~cov).sum())


def variant_params(params):
    """The configurations compared on the same cleaned scans and landmarks."""
    rs = params.resample
    return {
        "default": params,
        "paper (rays only)": dataclasses.replace(
            params, resample=dataclasses.replace(rs, method="paper", border_distance=0.0,
                                                 backface_distance=0.0, max_residual=0.0)),
        "refined": dataclasses.replace(params, resample=dataclasses.replace(rs, method="refined")),
        # evaluation only, never the method: our warp + resample fed the TRUE landmarks, to
        # separate the landmark stage's share of the correspondence error from the rest
        "diag: true landmarks": params,
    }


def run_peer(reg, ref, truth):
    """nricp_amberg: reference (moved by our T_r) -> cleaned scan. Returns (seconds, corr, coverage)."""
    import trimesh
    from trimesh.registration import nricp_amberg

    R = reg.rigid
    src = trimesh.Trimesh(ref.vertices @ R[:3, :3].T + R[:3, 3], ref.faces, process=False)
    tgt = trimesh.Trimesh(reg.cleaned_vertices, reg.cleaned_faces, process=False)
    t0 = time.perf_counter()
    out = nricp_amberg(src, tgt, distance_threshold=10.0)
    dt = time.perf_counter() - t0
    _, _, corr, coverage = score(np.asarray(out), np.ones(len(out), bool), None, truth)
    return dt, corr, coverage


def _peers():
    """benchmarks/peers.py (this folder is not an import path: see the top)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("mfm_bench_peers", os.path.join(HERE, "peers.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def group_stats(errors):
    """{group: median/mean/p95} of (k, 68) landmark errors, groups of stages.template.calibrate."""
    from stages.template.calibrate import GROUPS

    e = np.asarray(errors, float)
    return {g: stats(e[:, list(r)].ravel()) for g, r in GROUPS.items()} | {
        "inner51": stats(e[:, 17:].ravel())}


def run_meshmonk_peer(reg, ref, truth):
    """MeshMonk from the 5 true start landmarks: (68,) landmark errors, corr, coverage, s."""
    registered, dt = _peers().run_meshmonk(ref, reg.cleaned_vertices, reg.cleaned_faces,
                                           truth["landmarks"])
    le = np.linalg.norm(registered[ref.landmarks] - truth["landmarks"], axis=1)
    _, _, corr, cov = score(registered, np.ones(len(registered), bool), None, truth)
    return le, corr, cov, dt


def bench_profile(profile, files, db, ref, params, out_dir, n_peer, n_meshmonk=0):
    from data_synth.database import load_truth

    variants = variant_params(params)
    acc = {v: dict(lm51=[], jaw=[], corr=[], cov=[], lm51_scan=[], unc_valid=[], unc_n=[],
                   fill=[]) for v in variants}
    secs = {s: [] for s in STAGES}
    cpus = {s: [] for s in STAGES}
    total, cpu_total, wall, failures, silent, peer = [], [], [], [], [], dict(corr=[], cov=[], sec=[], ours=[])
    mm = dict(lm=[], corr=[], cov=[], sec=[], ours_lm=[], ours_corr=[])
    for i, path in enumerate(files):
        sid = os.path.splitext(os.path.basename(path))[0]
        truth = load_truth(os.path.join(db, "truth", sid + ".npz"))
        t0 = time.perf_counter()
        try:
            v, f = read_mesh(path)
            reg = register(v, f, ref, params)
        except ScanError as exc:
            e = exc.with_scan(sid)
            failures.append(dict(scan=sid, stage=e.stage, reason=e.reason, message=e.message))
            print(f"  {profile} {i + 1}/{len(files)} {sid}: FAILED {e}", file=sys.stderr, flush=True)
            continue
        w = time.perf_counter() - t0
        wall.append(w)
        for s in STAGES:
            secs[s].append(reg.timings[s])
            cpus[s].append(reg.cpu_seconds[s])
        total.append(sum(reg.timings.values()))
        cpu_total.append(sum(reg.cpu_seconds.values()))
        if out_dir:
            d = os.path.join(out_dir, profile, sid)
            os.makedirs(d, exist_ok=True)
            np.savez_compressed(os.path.join(d, "registration.npz"), **reg.arrays())
            with open(os.path.join(out_dir, profile, sid + ".seconds"), "w") as fh:
                fh.write(f"{w:.4f}\n")
        lm51, jaw, _, _ = score(reg.registered, reg.valid, reg.landmarks, truth)
        for name, p in variants.items():
            if name == "default":
                reg_v, val_v = reg.registered, reg.valid
            else:
                q = truth["landmarks"] if name.startswith("diag") else reg.landmarks
                try:
                    wr = warp(reg.cleaned_vertices, q, ref.landmark_points, p.warp,
                              confidence=reg.landmark_confidence)
                    rs = resample(wr.vertices, reg.cleaned_faces, reg.cleaned_vertices, ref,
                                  p.resample, fill=wr.to_scan(ref.vertices))
                    reg_v, val_v = rs.registered, rs.valid
                except ScanError:
                    continue
            _, _, corr, cov = score(reg_v, val_v, None, truth)
            a = acc[name]
            uv, fe, nu = uncovered_valid(reg_v, val_v, truth)
            a["unc_valid"].append(uv)
            a["unc_n"].append(nu)
            a["fill"].append(fe)
            diag = name.startswith("diag")
            a["lm51"].append(np.zeros_like(lm51) if diag else lm51)
            a["jaw"].append(np.zeros_like(jaw) if diag else jaw)
            a["corr"].append(corr)
            a["cov"].append(cov)
            a["lm51_scan"].append(0.0 if diag else float(np.median(lm51)))
        if np.median(lm51) > 3.0:
            silent.append(dict(scan=sid, lm51_median=float(np.median(lm51))))
        if profile == "realistic" and len(peer["sec"]) < n_peer:
            dt, corr, cov = run_peer(reg, ref, truth)
            peer["sec"].append(dt)
            peer["corr"].append(corr)
            peer["cov"].append(cov)
            peer["ours"].append(acc["default"]["corr"][-1])
        if profile == "realistic" and len(mm["sec"]) < n_meshmonk:
            le, corr, cov, dt = run_meshmonk_peer(reg, ref, truth)
            mm["lm"].append(le)
            mm["corr"].append(corr)
            mm["cov"].append(cov)
            mm["sec"].append(dt)
            mm["ours_lm"].append(np.linalg.norm(reg.landmarks - truth["landmarks"], axis=1))
            mm["ours_corr"].append(acc["default"]["corr"][-1])
        print(f"  {profile} {i + 1}/{len(files)} {sid}: lm51 med {np.median(lm51):.2f} "
              f"corr med {np.median(acc['default']['corr'][-1]):.2f} "
              f"cov {acc['default']['cov'][-1]:.3f} {total[-1]:.2f}s", file=sys.stderr, flush=True)

    res = dict(n=len(files), registered=len(total), failures=failures,
               silent_bad_lm51_over_3mm=silent,
               good_fraction=float(sum(1 for x in acc["default"]["lm51_scan"] if x <= 3.0)
                                   / max(len(files), 1)),
               seconds={s: dict(median=float(np.median(secs[s])) if secs[s] else float("nan"),
                                cpu_median=float(np.median(cpus[s])) if cpus[s] else float("nan"))
                        for s in STAGES})
    res["seconds"]["four_stages"] = dict(
        median=float(np.median(total)) if total else float("nan"),
        p90=float(np.percentile(total, 90)) if total else float("nan"),
        cpu_median=float(np.median(cpu_total)) if cpu_total else float("nan"),
        cpu_p90=float(np.percentile(cpu_total, 90)) if cpu_total else float("nan"))
    res["seconds"]["wall_with_read"] = dict(median=float(np.median(wall)) if wall else float("nan"))
    res["methods"] = {}
    for name, a in acc.items():
        if not a["corr"]:
            continue
        res["methods"][name] = dict(
            landmarks_inner51=stats(np.concatenate(a["lm51"])),
            landmarks_jaw=stats(np.concatenate(a["jaw"])),
            correspondence=stats(np.concatenate(a["corr"])),
            coverage=dict(median=float(np.median(a["cov"])), min=float(np.min(a["cov"]))),
            # valid vertices whose true point is not on the scan (a rim rule placed them
            # at the rim of a hole): their share of the uncovered vertices and error,
            # beside the error of the filled (invalid) vertices
            valid_uncovered=dict(
                share=float(sum(len(x) for x in a["unc_valid"]) / max(sum(a["unc_n"]), 1)),
                error=stats(np.concatenate(a["unc_valid"]))),
            filled_error=stats(np.concatenate(a["fill"])),
            scans=len(a["corr"]))
    if peer["sec"]:
        res["peer_nricp_amberg"] = dict(
            scans=len(peer["sec"]), seconds_median=float(np.median(peer["sec"])),
            correspondence=stats(np.concatenate(peer["corr"])),
            coverage=dict(median=float(np.median(peer["cov"]))),
            ours_on_same_scans=stats(np.concatenate(peer["ours"])))
    if mm["sec"]:
        res["peer_meshmonk"] = dict(
            scans=len(mm["sec"]), start="similarity on the 5 true landmarks 39, 42, 30, 48, 54",
            cpu_seconds_median=float(np.median(mm["sec"])),
            landmarks=group_stats(mm["lm"]), correspondence=stats(np.concatenate(mm["corr"])),
            coverage=dict(median=float(np.median(mm["cov"]))),
            ours_on_same_scans=dict(landmarks=group_stats(mm["ours_lm"]),
                                    correspondence=stats(np.concatenate(mm["ours_corr"]))))
    return res


def table(results):
    lines = []
    hdr = (f"{'profile':10s} {'method':20s} {'scans':>5s} {'lm51 med/mean/p95':>19s} "
           f"{'jaw med/p95':>12s} {'corr med/mean/p95':>19s} {'cov med/min':>12s} "
           f"{'valid&~cov share/med':>20s} {'fill med':>8s}")
    lines += [hdr, "-" * len(hdr)]
    for prof, r in results.items():
        for name, m in r["methods"].items():
            L, J, C, V = (m["landmarks_inner51"], m["landmarks_jaw"], m["correspondence"],
                          m["coverage"])
            lines.append(f"{prof:10s} {name:20s} {m['scans']:5d} "
                         f"{L['median']:5.2f}/{L['mean']:5.2f}/{L['p95']:5.2f} "
                         f"{J['median']:5.2f}/{J['p95']:5.2f} "
                         f"{C['median']:5.2f}/{C['mean']:5.2f}/{C['p95']:5.2f} "
                         f"{V['median']:5.3f}/{V['min']:5.3f} "
                         f"{m['valid_uncovered']['share']:13.3f}/{m['valid_uncovered']['error']['median']:5.2f} "
                         f"{m['filled_error']['median']:8.2f}")
        if "peer_nricp_amberg" in r:
            p = r["peer_nricp_amberg"]
            C, O = p["correspondence"], p["ours_on_same_scans"]
            lines.append(f"{prof:10s} {'peer nricp_amberg':20s} {p['scans']:5d} {'-':>19s} {'-':>12s} "
                         f"{C['median']:5.2f}/{C['mean']:5.2f}/{C['p95']:5.2f} "
                         f"{p['coverage']['median']:5.3f}/  -    ({p['seconds_median']:.1f} s/scan; "
                         f"ours on the same scans {O['median']:.2f}/{O['mean']:.2f}/{O['p95']:.2f})")
        if "peer_meshmonk" in r:
            p = r["peer_meshmonk"]
            for who, d in (("peer meshmonk", p), ("ours, same scans", p["ours_on_same_scans"])):
                L = d["landmarks"]
                lines.append(f"{prof:10s} {who:20s} {p['scans']:5d} landmark medians: "
                             + ", ".join(f"{g} {L[g]['median']:.2f}" for g in L)
                             + f"; corr {d['correspondence']['median']:.2f}/"
                             f"{d['correspondence']['p95']:.2f}")
            lines.append(f"{prof:10s} {'':20s}       (meshmonk {p['cpu_seconds_median']:.1f} CPU s/scan, "
                         f"started from the 5 true landmarks)")
    lines.append("")
    for prof, r in results.items():
        s = r["seconds"]
        lines.append(f"{prof}: wall seconds per scan (median) " + ", ".join(
            f"{k} {s[k]['median']:.3f}" for k in STAGES)
            + f"; four stages {s['four_stages']['median']:.3f} (p90 {s['four_stages']['p90']:.3f})"
            + f"; with reading {s['wall_with_read']['median']:.3f}")
        lines.append(f"{prof}: CPU seconds per scan (median, one thread) " + ", ".join(
            f"{k} {s[k]['cpu_median']:.3f}" for k in STAGES)
            + f"; four stages {s['four_stages']['cpu_median']:.3f} "
            f"(p90 {s['four_stages']['cpu_p90']:.3f})")
        lines.append(f"{prof}: {r['registered']}/{r['n']} registered, {len(r['failures'])} failed, "
                     f"{len(r['silent_bad_lm51_over_3mm'])} registered with inner-51 median > 3 mm; "
                     f"good (inner-51 median <= 3 mm) {100 * r['good_fraction']:.0f}%")
        for f in r["failures"]:
            lines.append(f"    failed {f['scan']}: {f['stage']} [{f['reason']}] {f['message']}")
        for f in r["silent_bad_lm51_over_3mm"]:
            lines.append(f"    bad    {f['scan']}: inner-51 median {f['lm51_median']:.2f} mm")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--realistic", type=int, default=50, help="realistic scans (default 50)")
    ap.add_argument("--hard", type=int, default=20, help="hard scans (default 20)")
    ap.add_argument("--db", default="/tmp/mfm-bench-registration",
                    help="database folder (written once, reused)")
    ap.add_argument("--out", default=None,
                    help="also write OUT/<profile>/<id>/registration.npz and <id>.seconds")
    ap.add_argument("--peer", type=int, default=4,
                    help="realistic scans on which to run nricp_amberg (default 4; 0 = off)")
    ap.add_argument("--meshmonk", type=int, default=0,
                    help="realistic scans on which to run the MeshMonk peer (pip install "
                         "'.[bench]'; ~13 CPU s per scan; default 0 = off)")
    ap.add_argument("--json", default=None, help="also write the JSON summary here")
    a = ap.parse_args(argv)
    ref = load_reference()
    params = RegistrationParams()
    results = {}
    for profile, n in (("realistic", a.realistic), ("hard", a.hard)):
        if n <= 0:
            continue
        db, files = ensure_database(a.db, profile, n)
        results[profile] = bench_profile(profile, files, db, ref, params, a.out, a.peer,
                                         a.meshmonk)
    summary = dict(params=params.to_dict(), results=results)
    text = json.dumps(summary, indent=1)
    print(text)
    if a.json:
        with open(a.json, "w") as fh:
            fh.write(text + "\n")
    print()
    print(table(results))


if __name__ == "__main__":
    main()
