"""Benchmark of `mfm build` (registration part): N synthetic scans built with 1
and with 2 worker processes (speed-up), a no-op rebuild, a change of one
parameter of the last stage (only that stage may rerun), peak memory per worker.

    python benchmarks/build_bench.py [--n 200] [--profile realistic] [--out DIR] [--json FILE]

Prints a table (and writes JSON with --json). The database is written once into
DIR/db (data_synth) and reused; the stores are rebuilt from scratch every run.
"""
import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from collections import Counter

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def peak_rss_mb():
    """Peak resident memory of this process, MB (Linux ru_maxrss is in kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def write_catalog(out, store, t_max=None):
    path = os.path.join(out, f"{os.path.basename(store)}.yaml")
    stages = "stages: {}\n" if t_max is None else f"stages: {{resample: {{t_max: {t_max}}}}}\n"
    with open(path, "w") as fh:
        fh.write(f"database: {{scans: 'db/scans/*.ply'}}\nstore: '{store}'\n" + stages)
    return path


def run_build(cat_path, workers):
    """One build with a fresh local cluster of ``workers`` processes (startup not timed)."""
    from pipeline.build import build
    from pipeline.catalog import load_catalog
    from pipeline.scheduler import Runner

    cat = load_catalog(cat_path)
    with Runner("distributed", workers, echo=lambda m: None) as runner:
        cpu0 = runner.client.run(time.process_time)          # workers up
        t0 = time.perf_counter()
        res = build(cat, client=runner.client, echo=lambda m: None, progress=False,
                    model=False, no_report=True)
        seconds = time.perf_counter() - t0
        cpu1 = runner.client.run(time.process_time)
        rss = runner.client.run(peak_rss_mb)
    # CPU the workers got: with 2 workers on 2 free cores this approaches 2 x wall
    worker_cpu = sum(cpu1[w] - cpu0[w] for w in cpu1)
    per_stage = Counter()
    for r in res.tasks.values():
        if r["status"] == "done":
            per_stage[r["stage"]] += r["seconds"]
    return dict(seconds=seconds, worker_cpu_seconds=worker_cpu,
                cores_used=worker_cpu / seconds, ok=len(res.ok), failed=len(res.failed) + len(res.rejected),
                executed=dict(res.executed), stage_seconds=dict(per_stage),
                peak_worker_mb=max(rss.values()), failures=Counter(res.failed.values()))


def noop_copies(out, store, k):
    """No-op rebuild of ``k`` copies of every scan of ``store`` (same bytes, new ids)."""
    import glob

    from pipeline.build import build
    from pipeline.catalog import load_catalog

    rep = os.path.join(out, "copies")
    shutil.rmtree(rep, ignore_errors=True)
    os.makedirs(os.path.join(rep, "db", "scans"))
    rstore = os.path.join(rep, "store.zarr")
    shutil.copytree(store, rstore, ignore=shutil.ignore_patterns("scans"))
    os.makedirs(os.path.join(rstore, "scans"))
    shutil.copy(os.path.join(store, "scans", "zarr.json"), os.path.join(rstore, "scans"))
    for f in sorted(glob.glob(os.path.join(out, "db", "scans", "*.ply"))):
        sid = os.path.basename(f)[:-4]
        for i in range(k):
            shutil.copy(f, os.path.join(rep, "db", "scans", f"{sid}-c{i}.ply"))
            shutil.copytree(os.path.join(store, "scans", sid),
                            os.path.join(rstore, "scans", f"{sid}-c{i}"))
    with open(os.path.join(out, os.path.basename(store) + ".yaml")) as fh:
        stages = fh.read().split("stages:", 1)[1]
    cat_path = os.path.join(rep, "catalog.yaml")
    with open(cat_path, "w") as fh:
        fh.write(f"database: {{scans: 'db/scans/*.ply'}}\nstore: store.zarr\nstages:{stages}")
    cat = load_catalog(cat_path)
    t0, c0 = time.perf_counter(), time.process_time()
    res = build(cat, echo=lambda m: None, progress=False, model=False, no_report=True)
    return dict(n=len(res.ok) + len(res.failed), seconds=time.perf_counter() - t0,
                cpu_seconds=time.process_time() - c0, ok=len(res.ok), failed=len(res.failed),
                ran=sum(res.executed.values()))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--out", default="/tmp/mfm-bench-pipeline")
    ap.add_argument("--json", default=None)
    ap.add_argument("--noop-copies", type=int, default=0, metavar="K",
                    help="also time a no-op rebuild of K copies of every built scan (files "
                         "and store entries copied under new ids: the same content, so the "
                         "same fingerprints), e.g. --n 40 --noop-copies 5 for 200 scans")
    args = ap.parse_args(argv)
    if args.n < 1:
        ap.error("--n must be >= 1")

    from data_synth import write_database
    from pipeline.build import build
    from pipeline.catalog import load_catalog

    out = os.path.abspath(args.out)
    db = os.path.join(out, "db")
    stamp = os.path.join(db, f".complete-{args.n}-{args.profile}")
    rows, fig = [], {"n": args.n, "profile": args.profile, "cores": os.cpu_count()}
    if not os.path.exists(stamp):
        shutil.rmtree(db, ignore_errors=True)
        t0 = time.perf_counter()
        write_database(db, args.n, seed=0, profile=args.profile, progress=False, workers=2)
        open(stamp, "w").close()
        fig["synth_seconds"] = time.perf_counter() - t0
    for w in (1, 2):
        store = os.path.join(out, f"store-w{w}.zarr")
        shutil.rmtree(store, ignore_errors=True)
        r = run_build(write_catalog(out, store), w)
        fig[f"build_w{w}"] = r
        rows.append((f"build, {w} worker(s)", r["seconds"], r["ok"], r["failed"],
                     sum(r["executed"].values()), r["peak_worker_mb"]))
        print(f"# {w} worker(s): {r['seconds']:.1f} s, worker CPU {r['worker_cpu_seconds']:.1f} s "
              f"({r['cores_used']:.2f} cores used), ok {r['ok']}, failed {r['failed']} "
              f"{dict(r['failures'])}, stage seconds {r['stage_seconds']}", flush=True)
    fig["speedup"] = fig["build_w1"]["seconds"] / fig["build_w2"]["seconds"]

    # no-op rebuild as `mfm build` runs it (default scheduler; nothing to do -> no cluster)
    store = os.path.join(out, "store-w2.zarr")
    cat = load_catalog(write_catalog(out, store))
    t0, c0 = time.perf_counter(), time.process_time()
    res = build(cat, echo=lambda m: None, progress=False, model=False, no_report=True)
    noop, noop_cpu = time.perf_counter() - t0, time.process_time() - c0
    fig["noop"] = dict(seconds=noop, cpu_seconds=noop_cpu, executed=dict(res.executed),
                       skipped=dict(res.skipped))
    rows.append(("no-op rebuild", noop, len(res.ok), len(res.failed),
                 sum(res.executed.values()), peak_rss_mb()))

    if args.noop_copies > 0:
        fig["noop_copies"] = noop_copies(out, store, args.noop_copies)
        c = fig["noop_copies"]
        rows.append((f"no-op rebuild, {c['n']} scans (copies)", c["seconds"], c["ok"],
                     c["failed"], c["ran"], float("nan")))

    # one parameter of the last stage changed: only resample may rerun
    r = run_build(write_catalog(out, store, t_max=9.0), 2)
    fig["param_change"] = r
    rows.append(("resample.t_max changed, 2 workers", r["seconds"], r["ok"], r["failed"],
                 sum(r["executed"].values()), r["peak_worker_mb"]))
    only_last = set(r["executed"]) <= {"resample"}

    fig["loadavg"] = os.getloadavg()
    # the whole `mfm build` command (QC flags + model after registration; no report):
    # first run builds the model, the second is a complete no-op
    cli_cat = write_catalog(out, store, t_max=9.0)
    for name in ("mfm build --no-report (QC + model)", "mfm build --no-report (no-op)"):
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "pipeline.cli", "build", cli_cat,
                            "--no-report", "-q"], capture_output=True, text=True)
        sec = time.perf_counter() - t0
        summary = (p.stdout.strip().splitlines() or ["?"])[-1]
        fig[name] = dict(seconds=sec, returncode=p.returncode, summary=summary)
        rows.append((name, sec, -1, -1, -1, float("nan")))
        print(f"# {name}: {sec:.1f} s, exit {p.returncode}: {summary}", flush=True)

    print(f"\nmfm build benchmark: {args.n} {args.profile} scans, {fig['cores']} cores, "
          f"load average {fig['loadavg'][0]:.1f} (other users of the machine)")
    print(f"{'run':38s} {'seconds':>9s} {'ok':>5s} {'failed':>6s} {'tasks run':>9s} "
          f"{'peak MB/worker':>14s}")
    for name, s, ok, failed, ran, mb in rows:
        cells = [str(x) if x >= 0 else "-" for x in (ok, failed, ran)]
        print(f"{name:38s} {s:9.1f} {cells[0]:>5s} {cells[1]:>6s} {cells[2]:>9s} "
              f"{mb:14.0f}")
    print(f"speed-up 2 vs 1 worker: {fig['speedup']:.2f}x; throughput (2 workers) "
          f"{args.n / fig['build_w2']['seconds']:.2f} scans/s; cores the workers got: "
          f"{fig['build_w1']['cores_used']:.2f} (1 worker), {fig['build_w2']['cores_used']:.2f} "
          f"(2 workers)")
    print(f"no-op rebuild: {noop:.2f} s wall, {noop_cpu:.2f} s CPU (target <= 5 s for 200 "
          f"scans; {1000 * noop / args.n:.1f} ms per scan)")
    if "noop_copies" in fig:
        c = fig["noop_copies"]
        print(f"no-op rebuild of {c['n']} scans (copies): {c['seconds']:.2f} s wall, "
              f"{c['cpu_seconds']:.2f} s CPU, {c['ran']} tasks run")
    print(f"parameter change of the last stage: stages run {r['executed']} "
          f"({'only resample' if only_last else 'NOT only resample'})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(fig, fh, indent=1, default=dict)
    return 0


if __name__ == "__main__":
    sys.exit(main())
