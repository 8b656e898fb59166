"""Nearest-vertex queries: scipy's cKDTree against pykdtree (stages.geometry.nearest.KDTree).

    OMP_NUM_THREADS=1 python benchmarks/nearest.py [--json FILE]

On a synthetic realistic scan (about 35,000 vertices), times the query patterns of
the registration: the start search (48 poses x 200 points, 40 mm bound, every 3rd
vertex, exact and eps = 0.5), the local stage (10,200 patch points, 10 mm bound)
and a small ICP step (800 points, 20 mm bound), plus building the tree. Prints a
table and JSON (milliseconds per call, median of repeats, CPU time of this
process) and checks that both trees return the same nearest vertices.
"""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from data_synth import make_scan  # noqa: E402
from stages.geometry.nearest import KDTree  # noqa: E402


def _ms(fn, repeats):
    out = []
    for _ in range(repeats):
        t = time.process_time()
        fn()
        out.append(time.process_time() - t)
    return 1e3 * float(np.median(out))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", default=None, help="also write the JSON summary here")
    ap.add_argument("--repeats", type=int, default=15)
    a = ap.parse_args(argv)
    scan = make_scan(4242, "realistic")
    v = np.asarray(scan.vertices, dtype=np.float64)
    rng = np.random.default_rng(0)
    coarse = np.ascontiguousarray(v[::3])
    cases = {
        "start search (9600 pts, 40 mm)": (
            coarse, np.repeat(v[rng.choice(len(v), 200)], 48, 0) + rng.normal(0, 8, (9600, 3)),
            40.0),
        "local patches (10200 pts, 10 mm)": (
            v, v[rng.choice(len(v), 10200)] + rng.normal(0, 1.5, (10200, 3)), 10.0),
        "ICP step (800 pts, 20 mm)": (v, v[rng.choice(len(v), 800)] + rng.normal(0, 2, (800, 3)),
                                      20.0),
    }
    rows = {"build (35k vertices)": dict(
        ckdtree=_ms(lambda: cKDTree(v), a.repeats), pykdtree=_ms(lambda: KDTree(v), a.repeats))}
    for name, (pts, q, ub) in cases.items():
        ct, pt = cKDTree(pts), KDTree(pts)
        same = bool(np.array_equal(ct.query(q, distance_upper_bound=ub)[1],
                                   pt.query(q, distance_upper_bound=ub)[1]))
        rows[name] = dict(
            ckdtree=_ms(lambda: ct.query(q, distance_upper_bound=ub), a.repeats),
            pykdtree=_ms(lambda: pt.query(q, distance_upper_bound=ub), a.repeats),
            pykdtree_eps05=_ms(lambda: pt.query(q, distance_upper_bound=ub, eps=0.5), a.repeats),
            same_neighbours=same)
    print(json.dumps(rows, indent=1))
    print(f"\n{'ms per call':36s} {'cKDTree':>8s} {'pykdtree':>9s} {'eps 0.5':>8s}  ratio  same")
    for name, r in rows.items():
        eps = f"{r['pykdtree_eps05']:8.2f}" if "pykdtree_eps05" in r else " " * 8
        same = {True: "yes", False: "NO"}.get(r.get("same_neighbours"), "")
        print(f"{name:36s} {r['ckdtree']:8.2f} {r['pykdtree']:9.2f} {eps} "
              f"{r['ckdtree'] / r['pykdtree']:6.2f}  {same}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
