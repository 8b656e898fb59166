"""Precision and recall of the per-scan verdicts (failed / flagged) on a database of
``realistic`` synthetic scans plus injected bad ones (issue 7):

- ``bad_nonface``: a mesh that is not a face (a bumpy ellipsoid);
- ``bad_missing90``: a realistic scan with 90% of the face removed;
- ``bad_metres``: a realistic scan written in metres, declared as mm;
- ``bad_truncated``: a realistic scan's PLY cut short;
- ``bad_double``: a realistic scan holding a second copy of the face 40 mm away.

The database is built through ``mfm build`` (the real pipeline: registration, QC
flags, model with χ² QC, report), then the verdict of every scan is compared with
what was injected. The truth is used here only to make the injected scans.

    python benchmarks/qc_flags.py [--n 40] [--workers 2] [--out /tmp/mfm-qc-bench]

Prints a table per injected scan, the false positives, and precision/recall as JSON;
writes a screenshot of the report (headless Chromium) when it is installed.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

# run as a script, this folder comes first on sys.path and its pipeline.py would shadow
# the package
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

# reason codes that count as "the right reason" for each injected defect
EXPECTED = {
    "bad_nonface": {"not_a_face", "landmark_residual", "registration_residual", "low_coverage",
                    "scale", "too_little_data"},
    "bad_missing90": {"low_coverage", "too_little_data"},
    "bad_metres": {"units", "scale"},
    "bad_truncated": {"truncated", "unreadable"},
    "bad_double": {"double_surface"},
}
CHROMIUM = "/usr/bin/chromium"


def _write_ply(path, v, f):
    from pipeline.io import write_ply

    write_ply(path, np.asarray(v, np.float64), np.asarray(f, np.int64))


def _compact(v, f, keep):
    """Keep vertices ``keep`` (bool) and the faces among them."""
    remap = -np.ones(len(v), np.int64)
    remap[keep] = np.arange(keep.sum())
    f = remap[f]
    return v[keep], f[(f >= 0).all(1)]


def inject(scans_dir, seed=1000):
    """Write the five injected bad scans into ``scans_dir``."""
    import trimesh
    from scipy.spatial import cKDTree

    from data_synth import make_scan
    from pipeline.reference import load_reference

    rng = np.random.default_rng(seed)
    ref = load_reference()

    # a non-face: a bumpy ellipsoid of head size (~20k vertices)
    s = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    v = s.vertices * [80.0, 110.0, 90.0]
    v = v * (1 + 0.05 * np.sin(5 * s.vertices[:, [0]]) * np.cos(4 * s.vertices[:, [1]]))
    _write_ply(os.path.join(scans_dir, "bad_nonface.ply"), v + [30.0, -20.0, 400.0], s.faces)

    # 90% of the face missing (the face hits outside a patch around the chin removed)
    sc = make_scan(seed + 1, "realistic")
    truth = sc.truth["reference_vertices"]
    d, nearest = cKDTree(truth).query(sc.vertices)
    on_face = d < 3.0
    chin = truth[ref.landmarks[8]]
    keep_ref = np.argsort(np.linalg.norm(truth - chin, axis=1))[: int(0.1 * len(truth))]
    in_patch = np.isin(nearest, keep_ref)
    v, f = _compact(sc.vertices, sc.faces, ~on_face | in_patch)
    _write_ply(os.path.join(scans_dir, "bad_missing90.ply"), v, f)

    # metres declared as mm
    sc = make_scan(seed + 2, "realistic")
    _write_ply(os.path.join(scans_dir, "bad_metres.ply"), sc.vertices / 1000.0, sc.faces)

    # a truncated file
    sc = make_scan(seed + 3, "realistic")
    p = os.path.join(scans_dir, "bad_truncated.ply")
    _write_ply(p, sc.vertices, sc.faces)
    size = os.path.getsize(p)
    with open(p, "r+b") as fh:
        fh.truncate(int(size * 0.4))

    # two copies of the face 40 mm apart (misaligned views: mostly along the view, some sideways)
    sc = make_scan(seed + 4, "realistic")
    view = sc.vertices.mean(0) - sc.truth["viewpoint"]
    view /= np.linalg.norm(view)
    side = np.cross(view, rng.normal(size=3))
    side /= np.linalg.norm(side)
    off = view + 0.5 * side
    off = 40.0 * off / np.linalg.norm(off)
    v = np.vstack([sc.vertices, sc.vertices + off])
    f = np.vstack([sc.faces, sc.faces + len(sc.vertices)])
    _write_ply(os.path.join(scans_dir, "bad_double.ply"), v, f)
    return sorted(EXPECTED)


def write_catalog(out, workers):
    """A catalog for the benchmark database (repository defaults for everything else)."""
    import yaml

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(here, "catalog.yaml")) as fh:
        cat = yaml.safe_load(fh)
    cat["database"] = {"scans": os.path.join(out, "db", "scans"), "units": "mm"}
    cat["store"] = os.path.join(out, "store.zarr")
    cat["scheduler"] = {"kind": "distributed", "workers": workers}
    cat.setdefault("quality", {})["report"] = os.path.join(out, "report.html")
    path = os.path.join(out, "catalog.yaml")
    with open(path, "w") as fh:
        yaml.safe_dump(cat, fh, sort_keys=False)
    return path


def screenshot(html, png):
    """A 1400×3000 screenshot of the report by headless Chromium (None if absent)."""
    if not os.path.exists(CHROMIUM):
        return None
    prof = os.path.join(os.path.dirname(png), "chromium-profile")
    subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                    "--no-first-run", "--disable-background-networking",
                    "--disable-component-update", "--disable-sync", f"--user-data-dir={prof}",
                    f"--screenshot={png}", "--window-size=1400,3000", "--hide-scrollbars",
                    f"file://{os.path.abspath(html)}"], capture_output=True, timeout=180,
                   check=True)
    return png


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=40, help="good realistic scans")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="/tmp/mfm-qc-bench")
    ap.add_argument("--reuse", action="store_true",
                    help="keep an existing database/store in --out (resume the build)")
    a = ap.parse_args(argv)

    from data_synth import write_database
    from pipeline.catalog import load_catalog
    from pipeline.status import scan_table
    from pipeline.store import open_store

    os.makedirs(a.out, exist_ok=True)
    scans_dir = os.path.join(a.out, "db", "scans")
    t0 = time.perf_counter()
    if not (a.reuse and os.path.isdir(scans_dir)):
        write_database(os.path.join(a.out, "db"), a.n, seed=a.seed, profile="realistic",
                       progress=False, workers=a.workers)
        injected = inject(scans_dir)
    else:
        injected = sorted(EXPECTED)
    t_synth = time.perf_counter() - t0
    cat_path = write_catalog(a.out, a.workers)
    t0 = time.perf_counter()
    mfm = os.path.join(os.path.dirname(sys.executable), "mfm")
    proc = subprocess.run([mfm, "build", cat_path, "--quiet"], capture_output=True, text=True)
    t_build = time.perf_counter() - t0
    print(proc.stderr.strip().splitlines()[-3:] if proc.stderr else "", file=sys.stderr)
    if proc.returncode not in (0, 1):
        print(proc.stdout, proc.stderr, file=sys.stderr)
        raise SystemExit(f"mfm build failed with status {proc.returncode}")

    cat = load_catalog(cat_path)
    root = open_store(cat["store"], mode="r")
    table = scan_table(root, cat)
    registered = table.scan_id[table.status.isin(["ok", "flagged"])]
    steps = [["report", cat_path]]   # QC of scans that failed after cleanup, then the report
    if any("quality" not in root[f"scans/{s}"].attrs for s in registered):
        print("note: mfm build did not run pipeline.report.apply_quality_flags; running "
              "`mfm report` then `mfm build` again", file=sys.stderr)
        steps.append(["build", cat_path, "--quiet"])
    for args in steps:
        p = subprocess.run([mfm] + args, capture_output=True, text=True)
        if p.returncode not in (0, 1):
            raise SystemExit(f"mfm {args[0]} failed: {p.stderr.strip()[-500:]}")
    t_build = time.perf_counter() - t0
    import pandas as pd

    report = pd.read_parquet(os.path.splitext(cat["quality"]["report"])[0] + ".parquet")
    verdict = {r.scan_id: (r.status, str(r.reasons or "")) for r in report.itertuples()}
    pred = {s for s, (st, _) in verdict.items() if st in ("failed", "flagged")}
    inj = set(injected)
    tp, fp, fn = len(pred & inj), len(pred - inj), len(inj - pred)
    right = {}
    print(f"{'scan':16s} {'status':8s} {'right reason':12s} reasons")
    for s in injected:
        st, why = verdict.get(s, ("absent", ""))
        codes = set()
        for part in why.split(";"):     # "stage: reason" or a QC code or "model_outlier: ..."
            bits = [b.strip() for b in part.split(":")]
            codes |= {bits[0], bits[-1].split()[0] if bits[-1] else ""}
        right[s] = st in ("failed", "flagged") and bool(codes & EXPECTED[s])
        print(f"{s:16s} {st:8s} {str(right[s]):12s} {why}")
    for s in sorted(pred - inj):
        print(f"{s:16s} {verdict[s][0]:8s} {'(good scan)':12s} {verdict[s][1]}")
    good = report[~report.scan_id.isin(inj)]
    reg = good[good.status.isin(["ok", "flagged"])]
    from dataclasses import asdict

    from pipeline.report import outlier_threshold, thresholds

    th = dict(asdict(thresholds(cat)), outlier_p=outlier_threshold(cat))
    margins = {}   # QC signals of the registered good scans beside their bounds
    for col, bound, side in (("supported", "min_coverage", "min"),
                             ("fit_coverage", "min_fit_coverage", "min"),
                             ("landmark_median", "max_landmark_median", "max"),
                             ("registration_residual", "max_registration_residual", "max"),
                             ("double_surface", "max_double_surface", "max"),
                             ("scale", "min_scale", "min"), ("scale", "max_scale", "max"),
                             ("outlier_p", "outlier_p", "min")):
        v = reg[col].dropna()
        if len(v):
            margins[f"{col} ({side})"] = {"good": round(float(getattr(v, side)()), 4),
                                          "bound": th.get(bound)}
    res = {
        "good_scans": a.n,
        "good_flagged_by_qc": int((good.status == "flagged").sum()),
        "good_failed_by_pipeline": int((good.status == "failed").sum()), "injected": len(inj), "flagged_or_failed": len(pred),
        "true_positive": tp, "false_positive": fp, "false_negative": fn,
        "precision": tp / (tp + fp) if tp + fp else float("nan"),
        "recall": tp / (tp + fn) if tp + fn else float("nan"),
        "right_reason": sum(right.values()),
        "status_counts": report.status.value_counts().to_dict(),
        "synth_seconds": round(t_synth, 1), "build_seconds": round(t_build, 1),
        "report": cat["quality"].get("report"),
        "good_scan_signals_vs_bounds": margins,
    }
    if res["report"] and os.path.exists(res["report"]):
        res["screenshot"] = screenshot(res["report"], os.path.join(a.out, "report.png"))
    print(json.dumps(res, indent=1))
    ok = tp == len(inj) and fp == 0 and all(right.values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
