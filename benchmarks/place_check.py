"""The resample stage's place check (issue 29 items 3-4): which registrations on the wrong
part of a head it fails, and which right ones it loses.

    OMP_NUM_THREADS=1 python benchmarks/place_check.py --sets beyond-extreme:29:24 realistic:3:20
        [--expr-db DB --expr-scans s0000_open s0000_smile ...] [--workers 2] [--json FILE]

Each set ``PROFILE:SEED:N`` is scans ``0 .. N-1`` of ``mfm synth --profile PROFILE --seed
SEED``; ``--expr-db`` adds scans of an ``mfm synth --expressions`` database (their truth
files). Every scan is cleaned and its landmarks found with the default parameters; the
warp and the resampling then run with both of the resample stage's checks switched off,
and the script records what each check measures:

- ``median_t``: the ``poor_fit`` figure (median |t| of the ray hits, limit ``max_residual``);
- ``bend``, ``squash``: the place check's two symptoms
  (:func:`stages.registration.resample.placement`; limits ``max_bend``, ``min_patch_scale``);
- ``error``: the inner-51 landmark error against the synthetic truth (median, mm;
  evaluation only, never seen by the method).

A scan is *wrong* when its error exceeds 30 mm (the reference on another part of the
head), *off* between 5 and 30 mm, *right* below 5 mm. The summary counts, per class, the
scans each check fails with the default limits, and the wrong ones that pass both.
"""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from multiprocessing import Pool  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

WRONG_MM, OFF_MM = 30.0, 5.0


def _load(item):
    """(vertices, faces, true landmarks) of a set member or an expression-database scan."""
    kind, a, b = item
    if kind == "expr":
        from pipeline.io import read_mesh

        v, f = read_mesh(os.path.join(a, "scans", f"{b}.ply"))[:2]
        return v, f, np.load(os.path.join(a, "truth", f"{b}.npz"))["landmarks"]
    from data_synth import make_scan
    from data_synth.database import scan_seed

    seed, index = b
    s = make_scan(scan_seed(seed, index), a)
    return s.vertices, s.faces, s.truth["landmarks"]


def _name(item):
    kind, a, b = item
    return b if kind == "expr" else f"{a}-{b[0]}-{b[1]:04d}"


def measure(item):
    """The checks' figures for one scan (a dict; ``failed`` when an earlier stage failed)."""
    from pipeline.reference import load_reference
    from stages.errors import ScanError
    from stages.registration.cleanup import cleanup
    from stages.registration.landmarks import find_landmarks
    from stages.registration.register import RegistrationParams
    from stages.registration.resample import placement, resample
    from stages.registration.warp import warp

    ref = load_reference()
    P = RegistrationParams()
    v, f, truth = _load(item)
    row = {"scan": _name(item)}
    t0 = time.process_time()
    try:
        cl = cleanup(v, f, P.cleanup)
        lm = find_landmarks(cl.vertices, cl.faces, ref, P.landmarks)
        wr = warp(cl.vertices, lm.landmarks, ref.landmark_points, P.warp,
                  confidence=lm.confidence)
        off = dataclasses.replace(P.resample, max_residual=0.0, max_bend=0.0)
        rs = resample(wr.vertices, cl.faces, cl.vertices, ref, off, fill=wr.to_scan)
    except ScanError as e:
        row["failed"] = f"{e.stage}/{e.reason}"
        return row
    found = rs.triangle >= 0
    corners = np.asarray(cl.faces)[rs.triangle[found]]
    bary = rs.barycentric[found]
    bend, squash = placement(np.einsum("ij,ijk->ik", bary, np.asarray(cl.vertices)[corners]),
                             np.einsum("ij,ijk->ik", bary, wr.vertices[corners]), lm.local)
    hits = rs.kind == 1
    err = np.linalg.norm(np.asarray(lm.landmarks) - truth, axis=1)[17:]
    row.update(error=float(np.median(err)), median_t=float(np.median(np.abs(rs.distance[hits]))),
               bend=bend, squash=squash, cpu_s=time.process_time() - t0)
    return row


def classify(row, params):
    """(class, which check fails it: 'poor_fit', 'wrong_place' or '') with the given limits."""
    cls = "wrong" if row["error"] > WRONG_MM else "off" if row["error"] > OFF_MM else "right"
    if params.max_residual > 0 and row["median_t"] > params.max_residual:
        return cls, "poor_fit"
    if params.max_bend > 0 and row["bend"] > params.max_bend and row["squash"] < params.min_patch_scale:
        return cls, "wrong_place"
    return cls, ""


def summarize(rows):
    from stages.registration.resample import ResampleParams

    p = ResampleParams()
    out = {"limits": {"max_residual": p.max_residual, "max_bend": p.max_bend,
                      "min_patch_scale": p.min_patch_scale},
           "scans": len(rows), "failed_before_resample": [r for r in rows if "failed" in r]}
    done = [r for r in rows if "failed" not in r]
    table = {c: {"scans": 0, "poor_fit": 0, "wrong_place": 0, "passed": 0}
             for c in ("wrong", "off", "right")}
    for r in done:
        cls, check = classify(r, p)
        r["class"], r["check"] = cls, check
        table[cls]["scans"] += 1
        table[cls][check or "passed"] += 1
    out["by_class"] = table
    out["wrong_passing"] = [r for r in done if r["class"] == "wrong" and not r["check"]]
    out["wrong_caught_only_by_place"] = [r["scan"] for r in done
                                         if r["class"] == "wrong" and r["check"] == "wrong_place"]
    out["right_lost_to_place"] = [r for r in done
                                  if r["class"] == "right" and r["check"] == "wrong_place"]
    right = [r for r in done if r["class"] == "right"]
    if right:
        b = np.array([r["bend"] for r in right])
        s = np.array([r["squash"] for r in right])
        out["right_bend_mm"] = {"median": float(np.median(b)), "p95": float(np.percentile(b, 95)),
                                "max": float(b.max())}
        out["right_squash"] = {"min": float(s.min()), "p5": float(np.percentile(s, 5)),
                               "median": float(np.median(s))}
    out["rows"] = rows
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="*", default=["beyond-extreme:29:24", "realistic:3:20"],
                    help="PROFILE:SEED:N sets of mfm synth scans")
    ap.add_argument("--expr-db", default=None, help="an mfm synth --expressions database")
    ap.add_argument("--expr-scans", nargs="*", default=[], help="scan ids of --expr-db")
    ap.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    ap.add_argument("--json", default=None, help="also write the JSON summary here")
    a = ap.parse_args(argv)
    items = []
    for spec in a.sets:
        profile, seed, n = spec.split(":")
        items += [("synth", profile, (int(seed), i)) for i in range(int(n))]
    items += [("expr", a.expr_db, s) for s in a.expr_scans]
    rows = []
    with Pool(a.workers) as pool:
        for k, row in enumerate(pool.imap(measure, items), 1):
            rows.append(row)
            print(f"[{k}/{len(items)}] {row['scan']}: "
                  + (row["failed"] if "failed" in row else
                     f"error {row['error']:.1f} mm, median |t| {row['median_t']:.2f}, "
                     f"bend {row['bend']:.1f} mm, squash {row['squash']:.2f}"), flush=True)
    s = summarize(rows)
    from stages.registration import landmarks, resample

    s["sets"], s["expr_scans"] = a.sets, len(a.expr_scans)
    s["versions"] = {"landmarks": landmarks.VERSION, "resample": resample.VERSION}
    print(json.dumps({k: v for k, v in s.items() if k != "rows"}, indent=1))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(s, fh, indent=1)


if __name__ == "__main__":
    main()
