"""Seconds per scan of the cleanup stage on data_synth scans (not a test).

    python benchmarks/cleanup_speed.py [--profile realistic] [--n 5] [--repeat 5]

Prints one JSON line per scan and a summary (median over scans of the median
over repeats) of wall-clock and CPU seconds (CPU time is the fairer figure on
a shared machine), plus what was removed.
"""
import argparse
import json
import time

import numpy as np

from data_synth.database import make_scan
from stages.cleanup import cleanup


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--seed", type=int, default=7000)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    per_scan, per_cpu = [], []
    for k in range(a.n):
        s = make_scan(a.seed + k, a.profile)
        cleanup(s.vertices, s.faces)                    # warm-up (imports, caches)
        times, cpu = [], []
        for _ in range(a.repeat):
            t, c = time.perf_counter(), time.process_time()
            r = cleanup(s.vertices, s.faces)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        per_scan.append(float(np.median(times)))
        per_cpu.append(float(np.median(cpu)))
        print(json.dumps(dict(seed=a.seed + k, n_vertices=len(s.vertices), seconds=round(per_scan[-1], 4),
                              cpu_seconds=round(per_cpu[-1], 4),
                              min_seconds=round(min(times), 4), removed=r.removed, n_holes=r.n_holes)))
    print(json.dumps(dict(profile=a.profile, scans=a.n, median_seconds=round(float(np.median(per_scan)), 4),
                          median_cpu_seconds=round(float(np.median(per_cpu)), 4),
                          max_seconds=round(max(per_scan), 4))))


if __name__ == "__main__":
    main()
