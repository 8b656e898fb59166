"""Registration of expressive scans (issue 28 item 2), without a store: each scan of a
``mfm synth DB --subjects N --expressions neutral,smile,open,brows,closed`` database is
registered with ``stages.registration.register.register`` (default parameters, the
built-in reference) and measured as ``benchmarks/expressions.py`` measures a build's
store (its :func:`registration_figures`: inner-51 median per label, ratio to the same
subjects' neutral scans, failures, registered silently wrong). Beside it, the inner-51
median per landmark group (brows, nose, eyes, mouth outer / inner, mouth corners) per
label, to see where an expression's error lies.

    OMP_NUM_THREADS=1 nice -n 10 python benchmarks/expressions_registration.py \
        --db /tmp/mfm-bench-expr/db [--subjects 10] [--labels neutral,smile]
        [--prior on|off] [--cache DIR] [--json OUT]

``--prior off`` registers with ``LandmarkParams(expression_iterations=0)`` (no expression
prior: the landmark stage as for a user template without blendshapes). The truth
(DB/truth/<id>.npz) is used for the figures only. Per-scan results are cached in
``CACHE/<key>/<scan id>.npz`` (key: stage versions + parameters).
"""
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

#: Multi-PIE 68 landmark groups (0-based index ranges); the inner 51 are 17..67
GROUPS = {"brows": range(17, 27), "nose": range(27, 36), "eyes": range(36, 48),
          "mouth_outer": [49, 50, 51, 52, 53, 55, 56, 57, 58, 59],
          "mouth_corners": [48, 54, 60, 64], "mouth_inner": [61, 62, 63, 65, 66, 67]}


def _params(prior):
    from stages.registration.landmarks import LandmarkParams
    from stages.registration.register import RegistrationParams

    if prior == "on":
        return RegistrationParams()
    return RegistrationParams(landmarks=LandmarkParams(expression_iterations=0))


def _key(params):
    from stages.registration import cleanup, landmarks, resample, warp

    text = json.dumps([[m.VERSION for m in (cleanup, landmarks, warp, resample)],
                       params.to_dict()], sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=6).hexdigest()


def register_one(db, row, ref, params, cache):
    """Register one scan of the database (cached): dict with landmarks, registered,
    valid, failure, cpu_s."""
    from pipeline.io import read_mesh
    from stages.errors import ScanError
    from stages.registration.register import register

    path = os.path.join(cache, row["scan_id"] + ".npz")
    if os.path.exists(path):
        with np.load(path, allow_pickle=False) as d:
            out = {k: d[k] for k in d.files}
        out["failure"] = json.loads(str(out["failure"]))
        return out
    v, f = read_mesh(os.path.join(db, row["file"]), units="mm")
    t0 = time.process_time()
    try:
        reg = register(v, f, ref, params)
        out = dict(landmarks=reg.landmarks, registered=reg.registered, valid=reg.valid,
                   failure=None)
    except ScanError as e:
        out = dict(failure=dict(stage=e.stage, reason=e.reason, message=e.message))
    out["cpu_s"] = time.process_time() - t0
    tmp = f"{path}.{os.getpid()}.npz"
    np.savez(tmp, **{k: (json.dumps(v) if k == "failure" else v) for k, v in out.items()})
    os.replace(tmp, path)
    return out


def group_figures(scans):
    """Median inner-51 error (mm) per label and landmark group, and per landmark."""
    per = {}
    for r in scans.values():
        if r["failure"]:
            continue
        e = np.linalg.norm(r["landmarks"] - r["truth"]["landmarks"], axis=1)
        per.setdefault(r["label"], []).append(e)
    out = {}
    for lab, es in sorted(per.items()):
        E = np.stack(es)
        out[lab] = {g: float(np.median(E[:, list(ix)])) for g, ix in GROUPS.items()}
        out[lab]["per_landmark_median"] = [round(float(x), 2) for x in np.median(E, axis=0)]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", default="/tmp/mfm-bench-expr/db")
    ap.add_argument("--subjects", type=int, default=40, help="first N subjects (by id)")
    ap.add_argument("--labels", default="neutral,smile,open,brows,closed")
    ap.add_argument("--prior", choices=("on", "off"), default="on")
    ap.add_argument("--cache", default="/tmp/mfm-bench-expr-registration")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    from data_synth.database import load_truth
    from expressions import registration_figures
    from pipeline.reference import load_reference

    params = _params(a.prior)
    cache = os.path.join(a.cache, _key(params))
    os.makedirs(cache, exist_ok=True)
    ref = load_reference()
    rows = list(csv.DictReader(open(os.path.join(a.db, "manifest.csv"))))
    subjects = sorted({r["subject"] for r in rows})[:a.subjects]
    labels = a.labels.split(",")
    rows = [r for r in rows if r["subject"] in subjects and r["expression"] in labels]
    scans, cpu = {}, []
    for i, r in enumerate(rows):
        out = register_one(a.db, r, ref, params, cache)
        cpu.append(float(out["cpu_s"]))
        rec = dict(subject=r["subject"], label=r["expression"], flags=[],
                   failure=out["failure"],
                   truth=load_truth(os.path.join(a.db, r["truth"])))
        if not out["failure"]:
            rec.update(landmarks=out["landmarks"], registered=out["registered"],
                       valid=out["valid"].astype(bool))
            e = np.median(np.linalg.norm(rec["landmarks"] - rec["truth"]["landmarks"],
                                         axis=1)[17:])
            msg = f"inner-51 median {e:.2f} mm"
        else:
            msg = f"failed {out['failure']['reason']}"
        print(f"[{i + 1}/{len(rows)}] {r['scan_id']}: {msg} ({out['cpu_s']:.1f} s)",
              file=sys.stderr, flush=True)
        scans[r["scan_id"]] = rec
    fig = registration_figures(scans)
    fig.pop("flags", None)
    fig.pop("expression_scans_model_outlier_flags", None)
    summary = dict(db=a.db, subjects=len(subjects), labels=labels, prior=a.prior,
                   scans=len(rows), cpu_s_median=float(np.median(cpu)),
                   registration=fig, groups=group_figures(scans))
    text = json.dumps(summary, indent=1)
    if a.json:
        with open(a.json, "w") as fh:
            fh.write(text + "\n")
    print(f"{'label':8s} {'scans':>5s} {'inner51':>8s} {'ratio':>6s}  " +
          " ".join(f"{g:>13s}" for g in GROUPS))
    for lab, v in fig["by_label"].items():
        g = summary["groups"][lab]
        print(f"{lab:8s} {v['scans']:5d} {v['inner51']['median']:8.2f} "
              f"{v['ratio_to_neutral'] or 0:6.2f}  " + " ".join(f"{g[k]:13.2f}" for k in GROUPS))
    print(f"expressive / neutral: {fig['expressive_vs_neutral_inner51_median_ratio']}; "
          f"failures {len(fig['failures'])}; silently wrong "
          f"{len(fig['registered_silently_wrong'])}; CPU median {summary['cpu_s_median']:.1f} s")


if __name__ == "__main__":
    main()
