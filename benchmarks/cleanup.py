"""Cleanup stage on data_synth scans: speed and accuracy against the truth (not a test).

    python benchmarks/cleanup.py [--profile realistic] [--n 5] [--seed 7000] [--repeat 5]

Per scan (one JSON line) and summarised (last line):
- ``seconds`` / ``cpu_seconds``: median over repeats of wall-clock / CPU time
  (CPU time is the fairer figure on a shared machine);
- ``fragments_left``: fragment vertices kept (truth ``vertex_kind`` 2);
- ``spikes_fixed``: fraction of spike vertices farther than 1.5 mm from the true
  surface that end within 1.5 mm of it;
- ``surface_moved``: surface vertices the spike step moved, and the largest move
  measured as distance to the true surface (mm);
- ``boundary_kept``: the cleaned mesh's boundary edges equal those of the kept
  input faces (holes left open);
- ``removed``: the stage's own counts.
"""
import argparse
import json
import os
import sys
import time

# run as a script, this folder comes first on sys.path: keep its scripts from shadowing
# installed modules (benchmarks/build_bench.py was named pipeline.py and shadowed ``pipeline``)
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]

import numpy as np  # noqa: E402

from data_synth.database import make_scan  # noqa: E402
from data_synth.defects import FRAGMENT, SPIKE, SURFACE, surface_distance  # noqa: E402
from stages.registration.cleanup import boundary_stats, cleanup  # noqa: E402


def evaluate(s, r):
    kind = s.truth["vertex_kind"]
    ids = r.kept_vertex_ids
    surf = s.faces[(kind[s.faces] == SURFACE).all(1)]
    spike = kind[ids] == SPIKE
    d0 = surface_distance(s.vertices[ids[spike]], s.vertices, surf)
    d1 = surface_distance(r.vertices[spike], s.vertices, surf)
    far = d0 > 1.5
    moved = (np.linalg.norm(r.vertices - s.vertices[ids], axis=1) > 0) & (kind[ids] == SURFACE)
    dm = surface_distance(r.vertices[moved], s.vertices, surf) if moved.any() else np.zeros(1)
    kept = np.zeros(len(kind), bool)
    kept[ids] = True
    sub = s.faces[kept[s.faces].all(1)]
    return dict(fragments=int((kind == FRAGMENT).sum()),
                fragments_left=int((kind[ids] == FRAGMENT).sum()),
                spikes_far=int(far.sum()),
                spikes_fixed=round(float(np.mean(d1[far] <= 1.5)) if far.any() else 1.0, 4),
                surface_moved=int(moved.sum()), surface_moved_max_mm=round(float(dm.max()), 3),
                boundary_kept=bool(boundary_stats(s.vertices, sub)["boundary_edges"] == r.boundary_edges),
                n_holes=r.n_holes)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--seed", type=int, default=7000)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    rows = []
    for k in range(a.n):
        s = make_scan(a.seed + k, a.profile)
        cleanup(s.vertices, s.faces)                    # warm-up (imports, caches)
        wall, cpu = [], []
        for _ in range(a.repeat):
            t, c = time.perf_counter(), time.process_time()
            r = cleanup(s.vertices, s.faces)
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        row = dict(seed=a.seed + k, n_vertices=len(s.vertices),
                   seconds=round(float(np.median(wall)), 4), cpu_seconds=round(float(np.median(cpu)), 4),
                   **evaluate(s, r), removed=r.removed)
        rows.append(row)
        print(json.dumps(row))
    print(json.dumps(dict(
        profile=a.profile, scans=a.n,
        median_seconds=round(float(np.median([r["seconds"] for r in rows])), 4),
        median_cpu_seconds=round(float(np.median([r["cpu_seconds"] for r in rows])), 4),
        fragments_left=int(sum(r["fragments_left"] for r in rows)),
        fragments=int(sum(r["fragments"] for r in rows)),
        spikes_fixed_min=min(r["spikes_fixed"] for r in rows),
        spikes_fixed_mean=round(float(np.mean([r["spikes_fixed"] for r in rows])), 4),
        surface_moved_max_mm=max(r["surface_moved_max_mm"] for r in rows),
        boundary_kept=all(r["boundary_kept"] for r in rows))))


if __name__ == "__main__":
    main()
