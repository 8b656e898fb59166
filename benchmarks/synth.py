"""Time `mfm synth`: writing N synthetic scans (default 100 realistic).

Usage::

    python benchmarks/synth.py [--n 100] [--profile realistic] [--workers 1] [--out DIR]

Runs the real command (`mfm synth OUT --n N ...`) in a subprocess, end to end
(start-up, scanning, defects, coverage, PLY + truth writing), and prints a table
and one JSON line: total seconds, seconds per scan, points and triangles per
scan, bytes written, peak resident memory of the command, and its CPU
seconds (user + system, all processes), which do not depend on the machine's load. Target (issue 2):
100 realistic scans in under 60 s on this 2-core machine.
"""
import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default=None, help="database folder (default: a temporary one, removed)")
    a = ap.parse_args(argv)

    import pandas as pd

    mfm = str(Path(sys.executable).with_name("mfm"))
    tmp = None if a.out else tempfile.mkdtemp(prefix="mfm-bench-synth-")
    out = a.out or os.path.join(tmp, "db")
    cmd = [mfm, "synth", out, "--n", str(a.n), "--seed", str(a.seed), "--profile", a.profile,
           "--workers", str(a.workers), "--no-progress"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode:
        sys.exit(f"benchmark failed: {' '.join(cmd)}\n{r.stderr.strip()}")
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    peak_mb, cpu = ru.ru_maxrss / 1024, ru.ru_utime + ru.ru_stime
    m = pd.read_csv(os.path.join(out, "manifest.csv"))
    size = sum(f.stat().st_size for f in Path(out).rglob("*") if f.is_file())
    res = dict(benchmark="synth", n=int(len(m)), profile=a.profile, workers=a.workers,
               total_s=round(wall, 2), s_per_scan=round(wall / len(m), 3),
               scans_per_s=round(len(m) / wall, 2), cpu_s=round(cpu, 2),
               cpu_s_per_scan=round(cpu / len(m), 3),
               points_per_scan=int(m.n_vertices.mean()), points_min=int(m.n_vertices.min()),
               points_max=int(m.n_vertices.max()), triangles_per_scan=int(m.n_faces.mean()),
               mb_written=round(size / 2 ** 20, 1), peak_rss_mb=round(peak_mb, 1),
               cpus=os.cpu_count(), load_avg_1min=round(os.getloadavg()[0], 2),
               target_s=60.0)
    w = max(len(k) for k in res)
    print(f"mfm synth benchmark ({' '.join(cmd[1:])})")
    for k, v in res.items():
        print(f"  {k:<{w}}  {v}")
    print(json.dumps(res))
    if tmp:
        shutil.rmtree(tmp, ignore_errors=True)
    return res


if __name__ == "__main__":
    main()
