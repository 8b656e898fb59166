"""Expressions benchmark (issue 28): the bars on a synthetic subjects x expressions database.

Input: a database of ``mfm synth DB --subjects N --expressions neutral,smile,open,brows,closed``
built by ``mfm build`` with ``database: metadata: DB/metadata.csv`` (the store holds every
scan's registration, the identity model of the neutral scans and the expression model).
The subjects are split: the first ``1 - holdout`` (by id) train, the rest are held out.
Everything below is computed from the store's registrations with the stages' functions;
the truth (DB/truth/<id>.npz) is used for the figures only (DESIGN.md §4).

Figures (JSON in benchmarks/results/expressions.json):

- registration (all subjects): inner-51 landmark error (the landmark stage's 68 points vs
  the truth; median over scans x landmarks) per expression and the ratio expressive /
  neutral (bar <= 1.3); failures with reasons; *registered silently wrong*: scans that
  registered with a vertex-wise median correspondence error above 10 mm (not "placed
  right", §4; bar 0), and those with an inner-51 median above 3 mm beside it; QC flags of
  declared expression scans (bar: no model_outlier flag).
- identity model (train subjects, the model builder on arrays): built from (a) the neutral
  scans (what ``mfm build`` does with metadata), (b) every scan as if no metadata (c) the
  neutral scans plus every expression scan with its expression removed (the joint fit's
  neutral face); generalisation to the held-out subjects' neutral scans: G (mean per-vertex
  error of the projection fit, after similarity alignment) and the surface RMS of the
  reconstruction against the true surface; ratios to (a) (bar within 5%).
- neutralisation (held-out expression scans), per identity model (``--identity-models``:
  the 5x5 descriptor model and the application model, global 50 capped at n - 1 as
  ``mfm build`` makes it by default): the surface fit of identity + expression
  (``fit_scan_expression``, landmark start) vs the identity-only surface fit (``fit_scan``)
  of the same scan with the SAME identity model; surface RMS of the neutral face (identity
  part) against the true neutral surface; ratio joint / identity-only per scan, its median
  and the ratio of the pooled RMS (bar <= 0.6); the identity model's floor (its fit of the
  subject's neutral scan) and the bound floor / identity-only (what an exact removal of the
  expression would reach); the RMS over the vertices the scan measures beside it.
- transfer (held-out subjects): each label's mean offset (expression model of the train
  subjects) added to the subject's registered neutral face (``apply_offset``) vs the
  unchanged neutral face, surface RMS over the neutral registration's valid vertices
  against the subject's true expression surface (mapped into that scan's frame by the
  truth poses); ratio (bar <= 0.5 for smile).

Run::

    mfm synth /tmp/mfm-bench-expr/db --subjects 40 --expressions neutral,smile,open,brows,closed --seed 28
    mfm build catalog.yaml       # database.metadata: the DB's metadata.csv
    python benchmarks/expressions.py --store STORE --db DB --metadata META.csv
"""
import argparse
import csv
import json
import os
import sys
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

NEUTRAL = "neutral"


def _load(store, db, meta):
    from data_synth.database import load_truth
    from pipeline.store import open_store, read_stage, scan_attrs

    root = open_store(store, mode="r")
    rows = list(csv.DictReader(open(meta)))
    out = {}
    for r in rows:
        sid = r["scan_id"]
        a = scan_attrs(root, sid)
        rec = dict(subject=r["subject"], label=r["expression"], flags=a.get("flags") or [],
                   failure=a.get("failure"), truth=load_truth(os.path.join(db, "truth",
                                                                            sid + ".npz")))
        if not rec["failure"]:
            try:
                res, _ = read_stage(root, sid, "resample", names=["registered", "valid"])
                lm, _ = read_stage(root, sid, "landmarks", names=["landmarks"])
                cl, _ = read_stage(root, sid, "cleanup", names=["vertices", "faces"])
            except Exception as exc:       # not registered (a stage missing)
                rec["failure"] = {"reason": f"not in the store: {exc}"}
            else:
                rec.update(registered=np.asarray(res["registered"], float),
                           valid=np.asarray(res["valid"], bool),
                           landmarks=np.asarray(lm["landmarks"], float),
                           cleaned=(np.asarray(cl["vertices"], float),
                                    np.asarray(cl["faces"], np.int64)))
        out[sid] = rec
    return out


def _stats(x):
    x = np.asarray(x, float)
    if not len(x):
        return None
    return {"median": float(np.median(x)), "mean": float(x.mean()),
            "p95": float(np.percentile(x, 95)), "n": int(len(x))}


def registration_figures(scans):
    per, fails, silent, over3, flags = {}, [], [], [], {}
    for sid, r in sorted(scans.items()):
        lab = r["label"]
        if r["failure"]:
            fails.append(dict(scan=sid, label=lab, reason=r["failure"].get("reason"),
                              message=str(r["failure"].get("message", ""))[:160]))
            continue
        t = r["truth"]
        le = np.linalg.norm(r["landmarks"] - t["landmarks"], axis=1)[17:]
        per.setdefault(lab, []).append(le)
        m = r["valid"]
        vmed = float(np.median(np.linalg.norm(r["registered"] - t["reference_vertices"],
                                              axis=1)[m])) if m.any() else np.inf
        if vmed > 10.0:
            silent.append(dict(scan=sid, label=lab, vertex_median_mm=vmed))
        if np.median(le) > 3.0:
            over3.append(dict(scan=sid, label=lab, inner51_median_mm=float(np.median(le)),
                              vertex_median_mm=vmed))
        for f in r["flags"]:
            flags.setdefault(lab, []).append(f"{sid}: {f}")
    base = float(np.median(np.concatenate(per[NEUTRAL]))) if NEUTRAL in per else None
    by_label = {lab: dict(inner51=_stats(np.concatenate(v)), scans=len(v),
                          ratio_to_neutral=(float(np.median(np.concatenate(v))) / base
                                            if base else None))
                for lab, v in sorted(per.items())}
    expressive = [e for lab, v in per.items() if lab != NEUTRAL for e in v]
    ratio = float(np.median(np.concatenate(expressive))) / base if expressive and base else None
    model_flags = {lab: [f for f in v if "model_outlier" in f] for lab, v in flags.items()}
    return dict(by_label=by_label, expressive_vs_neutral_inner51_median_ratio=ratio,
                bar_ratio=1.3, failures=fails, registered_silently_wrong=silent,
                registered_inner51_median_over_3mm=over3, flags=flags,
                expression_scans_model_outlier_flags=sum(len(v) for lab, v in
                                                         model_flags.items() if lab != NEUTRAL))


def _surface_rms(out_vertices, faces, truth_surface, mask=None):
    """(RMS mm of the output vertices to the true surface, RMS over ``mask`` or None)."""
    from data_synth.face import N_REF, load_ict
    from stages.geometry.surface import surface_error

    e = surface_error(out_vertices, faces, truth_surface, load_ict()["faces"], n_face=N_REF,
                      mask=mask, reverse=False)
    return e["rms_mm"], (e["missing_rms_mm"] if mask is not None else None)


def identity_figures(scans, train, held, ref, regions, expr, model_a, log):
    from pipeline import modelbuild as mb
    from stages import applications as A

    def ok(s):
        return not scans[s]["failure"]

    params = {"chunk": 64, "qc": False}
    tr_neutral = [s for s in train if scans[s]["label"] == NEUTRAL and ok(s)]
    tr_all = [s for s in train if ok(s)]
    stack = lambda ids: (np.stack([scans[s]["registered"] for s in ids]),  # noqa: E731
                         np.stack([scans[s]["valid"] for s in ids]))
    Fn, Vn = stack(tr_neutral)
    models = {"a_neutral_only": mb.build_from_arrays(Fn, Vn, regions, ref, params)["model"]}
    F, Vd = stack(tr_all)
    models["b_all_scans_no_metadata"] = mb.build_from_arrays(F, Vd, regions, ref, params)["model"]
    # (c) neutral scans + expression scans with their expression removed (joint fit's neutral)
    extra = []
    for s in tr_all:
        if scans[s]["label"] == NEUTRAL:
            continue
        f = A.fit_expression(model_a, expr, scans[s]["registered"], scans[s]["valid"])
        extra.append(_neutralised(scans[s], f))
    Fc = np.concatenate([Fn, np.stack(extra)]) if extra else Fn
    Vc = np.concatenate([Vn, np.stack([scans[s]["valid"] for s in tr_all
                                       if scans[s]["label"] != NEUTRAL])]) if extra else Vn
    models["c_neutral_plus_neutralised"] = mb.build_from_arrays(Fc, Vc, regions, ref,
                                                                params)["model"]
    out = {}
    test = [s for s in held if scans[s]["label"] == NEUTRAL and ok(s)]
    for name, m in models.items():
        g, srf = [], []
        for s in test:
            r = scans[s]
            f = A.fit(m, r["registered"], r["valid"])
            g.append(float(np.nanmean(f.residual)))
            srf.append(_surface_rms(f.reconstruction, m.faces, r["truth"]["surface_vertices"])[0])
        out[name] = dict(G_mean_vertex_mm=float(np.mean(g)), surface_rms_mm=float(np.mean(srf)),
                         n_test=len(test), n_train=int(m.n_train))
        log(f"identity {name}: G {out[name]['G_mean_vertex_mm']:.3f} mm, surface RMS "
            f"{out[name]['surface_rms_mm']:.3f} mm ({m.n_train} faces)")
    a = out["a_neutral_only"]
    for name, v in out.items():
        v["G_ratio_to_neutral_only"] = v["G_mean_vertex_mm"] / a["G_mean_vertex_mm"]
        v["surface_ratio_to_neutral_only"] = v["surface_rms_mm"] / a["surface_rms_mm"]
    return dict(models=out, bar_within=0.05,
                note="a = what mfm build does with metadata (the identity model from the "
                     "neutral scans), so its ratio is 1 by construction; b = every scan without "
                     "metadata; c = neutral scans plus the expression scans neutralised by the "
                     "joint fit")


def _neutralised(rec, f):
    """The registered expression face with the fitted expression removed (scan frame)."""
    s, R, _ = f.pose                 # model frame -> scan frame
    return rec["registered"] - s * f.offset @ R.T


def _rms_of(values):
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else None


def _neutralise_one(scans, held, model, prior_cov, expr, log, name):
    """The neutralisation figures of one identity model (``model`` with ``prior_cov``):
    identity-only and joint surface fits of the held-out expression scans, the identity
    fit of each subject's neutral scan (the floor), per scan and summarised."""
    from pipeline.appcli import start_pose
    from stages import applications as A

    mb_ = A.model_basis(model)
    jb, _ = A.joint_basis(model, expr, mb_)
    floor = {}
    for s in held:          # the identity model's own fit of the subject's neutral scan
        r = scans[s]
        if r["label"] != NEUTRAL or r["failure"]:
            continue
        v, f = r["cleaned"]

        class _Reg:
            registered, valid = r["registered"], r["valid"]
        fit = A.fit_scan(model, v, f, start_pose(_Reg, mb_), basis=mb_, prior_cov=prior_cov)
        floor[r["subject"]] = _surface_rms(fit.face, model.faces,
                                           r["truth"]["surface_vertices"])[0]
    rows = []
    for s in held:
        r = scans[s]
        if r["label"] == NEUTRAL or r["failure"]:
            continue
        t0 = time.process_time()
        v, f = r["cleaned"]

        class _Reg:     # the store's registration as the landmark start
            registered, valid = r["registered"], r["valid"]
        ident = A.fit_scan(model, v, f, start_pose(_Reg, mb_), basis=mb_, prior_cov=prior_cov)
        joint = A.fit_scan_expression(model, expr, v, f, start_pose(_Reg, jb), basis=mb_,
                                      prior_cov=prior_cov)
        tn = r["truth"]["neutral_surface_vertices"]
        seen = joint.fit.measured            # the face the scan measures (the joint fit's inliers)
        e_i, e_i_seen = _surface_rms(ident.face, model.faces, tn, seen)
        e_j, e_j_seen = _surface_rms(joint.neutral, model.faces, tn, seen)
        fl = floor.get(r["subject"])
        # how much the expression changes the surface: the true expression face against the
        # true neutral surface (the most an identity-only fit can lose to it, in quadrature)
        d_x = _surface_rms(r["truth"]["reference_vertices"], model.faces, tn)[0]
        rows.append(dict(scan=s, label=r["label"], identity_only_rms_mm=e_i, joint_rms_mm=e_j,
                         ratio=e_j / e_i, floor_rms_mm=fl, true_expression_surface_rms_mm=d_x,
                         bound_ratio=None if fl is None else fl / e_i,
                         measured_share=float(seen.mean()),
                         identity_only_measured_rms_mm=e_i_seen, joint_measured_rms_mm=e_j_seen,
                         offset_rms_mm=float(np.sqrt(np.mean(np.sum(joint.offset ** 2, 1)))),
                         cpu_s=time.process_time() - t0))
        log(f"neutralise [{name}] {s}: identity-only {e_i:.3f} mm, joint {e_j:.3f} mm "
            f"(ratio {e_j / e_i:.3f}; floor {fl if fl is None else round(fl, 3)})")
    by = {}
    for row in rows:
        by.setdefault(row["label"], []).append(row)

    def summary(v):
        bounds = [x["bound_ratio"] for x in v if x["bound_ratio"] is not None]
        return dict(median_ratio=float(np.median([x["ratio"] for x in v])),
                    median_bound_ratio=float(np.median(bounds)) if bounds else None,
                    median_true_expression_surface_rms_mm=float(np.median(
                        [x["true_expression_surface_rms_mm"] for x in v])),
                    identity_only_rms_mm=_rms_of([x["identity_only_rms_mm"] for x in v]),
                    joint_rms_mm=_rms_of([x["joint_rms_mm"] for x in v]),
                    identity_only_measured_rms_mm=_rms_of([x["identity_only_measured_rms_mm"]
                                                           for x in v]),
                    joint_measured_rms_mm=_rms_of([x["joint_measured_rms_mm"] for x in v]),
                    n=len(v))
    out = summary(rows)
    out.update(by_label={lab: summary(v) for lab, v in sorted(by.items())},
               pooled_ratio=float(out["joint_rms_mm"] / out["identity_only_rms_mm"]),
               identity_model=dict(regions=int(model.n_regions), components=int(model.n_components),
                                   n_train=int(model.n_train)),
               floor_identity_fit_of_neutral_scan_rms_mm=_rms_of(list(floor.values())),
               per_scan=rows)
    log(f"neutralisation [{name}]: median ratio {out['median_ratio']:.3f} (bound "
        f"{out['median_bound_ratio']}), pooled {out['pooled_ratio']:.3f}, floor "
        f"{out['floor_identity_fit_of_neutral_scan_rms_mm']:.3f} mm")
    return out


def neutralisation_figures(scans, held, identity_models, expr, log):
    """:func:`_neutralise_one` for each identity model ``{name: (model, prior_cov)}``: the
    ratio compares the joint fit with the identity-only fit of the SAME identity model."""
    models = {name: _neutralise_one(scans, held, m, cov, expr, log, name)
              for name, (m, cov) in identity_models.items()}
    return dict(
        bar_ratio=0.6, models=models,
        note="per identity model (5x5 = the c x K descriptor model mfm build makes; global_N "
             "= the application model, catalog model.application default global 50 capped at "
             "n - 1 training faces): ratio = surface RMS of the joint fit's neutral face "
             "(identity part) / the identity-only fit's face, both against the true neutral "
             "surface, over the whole face (6706 vertices). floor = the same identity model's "
             "fit of the subject's own neutral scan; bound_ratio = floor / identity-only: the "
             "ratio a joint fit would reach if it removed the expression exactly and fitted "
             "the identity as well as on the neutral scan (noisy: another scan of the subject, other "
             "defects). true_expression_surface_rms_mm: the true expression face against the "
             "true neutral surface, what the expression changes on the surface: with floor f "
             "and change d the identity-only fit is at most sqrt(f^2 + d^2), so a joint ratio "
             "<= 0.6 needs f <= 0.75 d. *_measured_rms_mm: over the "
             "vertices the joint fit measures on the scan (the rest is the model's "
             "extrapolation); offset_rms_mm: RMS of the fitted expression offset E e")


def transfer_figures(scans, held_subjects, expr, model, log):
    from stages import applications as A

    faces = model.faces
    rows = []
    by_subj = {}
    for s, r in scans.items():
        by_subj.setdefault(r["subject"], {})[r["label"]] = s
    for subj in held_subjects:
        d = by_subj.get(subj, {})
        n = d.get(NEUTRAL)
        if n is None or scans[n]["failure"]:
            continue
        rn = scans[n]
        for lab in expr.labels:
            x = d.get(lab)
            if x is None:
                continue
            rx = scans[x]
            # neutral-scan frame -> the expression scan's frame, by the truth poses (figures only)
            M = rx["truth"]["pose"] @ np.linalg.inv(rn["truth"]["pose"])
            move = lambda p: p @ M[:3, :3].T + M[:3, 3]  # noqa: E731
            got = A.apply_offset(rn["registered"], expr.label_offset(lab), model.mean_face(),
                                 rn["valid"].astype(float))
            # over the neutral registration's valid vertices (its fills are not a measured face)
            off = ~rn["valid"]
            got[off] = np.nan
            base = np.where(off[:, None], np.nan, rn["registered"])
            e_t = _surface_rms(move(got), faces, rx["truth"]["surface_vertices"])[0]
            e_0 = _surface_rms(move(base), faces, rx["truth"]["surface_vertices"])[0]
            rows.append(dict(subject=subj, label=lab, transferred_rms_mm=e_t,
                             unchanged_rms_mm=e_0, ratio=e_t / e_0,
                             intensity=float(rx["truth"].get("intensity", np.nan))))
    by = {}
    for row in rows:
        by.setdefault(row["label"], []).append(row)
    summary = {lab: dict(median_ratio=float(np.median([x["ratio"] for x in v])),
                         pooled_ratio=float(np.sqrt(np.mean([x["transferred_rms_mm"] ** 2 for x in v]))
                                            / np.sqrt(np.mean([x["unchanged_rms_mm"] ** 2
                                                               for x in v]))),
                         n=len(v)) for lab, v in sorted(by.items())}
    for lab, v in summary.items():
        log(f"transfer {lab}: median ratio {v['median_ratio']:.3f}, pooled {v['pooled_ratio']:.3f}")
    return dict(by_label=summary, bar_ratio_smile=0.5, per_pair=rows)


def application_model(res, train_neutral, scans, regions, ref):
    """The application model of the train subjects' neutral scans as ``mfm build`` makes it
    (``reduce_application`` with the catalog default ``model.application``: global, 50
    components capped at n - 1), beside the descriptor build ``res``. Returns (model,
    prior_cov)."""
    from pipeline.modelbuild import ArrayFaces
    from pipeline.modelbuild._application import reduce_application
    from pipeline.modelbuild._params import application_params

    p = dict(res["params"])
    used = [train_neutral[i] for i in res["used"]]          # without the build's QC outliers
    F = np.stack([scans[s]["registered"] for s in used])
    V = np.stack([scans[s]["valid"] for s in used])
    return reduce_application(ArrayFaces(F, V), list(range(len(F))), res["target"], res["model"],
                              float(p["beta"]), application_params({}, int(p["rank"])), regions,
                              ref.faces, int(p["rank"]))


def _write(path, doc):
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(doc, fh, indent=1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--db", required=True)
    ap.add_argument("--metadata", required=True)
    ap.add_argument("--holdout", type=float, default=1 / 3)
    ap.add_argument("--max-neutralise", type=int, default=None,
                    help="At most this many held-out expression scans surface-fitted.")
    ap.add_argument("--parts", default="identity,transfer,neutralisation",
                    help="Which parts after the registration figures (comma-separated).")
    ap.add_argument("--identity-models", default="5x5,application",
                    help="Identity models of the neutralisation (comma-separated): 5x5 (the "
                         "descriptor model) and/or application (global, the catalog default "
                         "model.application).")
    ap.add_argument("--out", default=os.path.join(_HERE, "results", "expressions.json"))
    a = ap.parse_args(argv)

    from pipeline import modelbuild as mb
    from pipeline.reference import store_reference
    from stages.model import expression as EX
    from stages.template.regions import regions_from_reference

    t0 = time.perf_counter()
    log = lambda m: print(m, flush=True)  # noqa: E731
    scans = _load(a.store, a.db, a.metadata)
    subjects = sorted({r["subject"] for r in scans.values()})
    n_held = max(1, int(round(a.holdout * len(subjects))))
    train_s, held_s = subjects[:-n_held], subjects[-n_held:]
    train = sorted(s for s, r in scans.items() if r["subject"] in train_s)
    held = sorted(s for s, r in scans.items() if r["subject"] in held_s)
    labels = sorted({r["label"] for r in scans.values()})
    log(f"{len(scans)} scans, {len(subjects)} subjects ({len(train_s)} train, {len(held_s)} "
        f"held out), labels {', '.join(labels)}")
    ref = store_reference(a.store)
    regions = regions_from_reference(ref)
    reg = registration_figures(scans)
    log(f"registration: expressive / neutral inner-51 median {reg['expressive_vs_neutral_inner51_median_ratio']:.3f}; "
        f"{len(reg['failures'])} failed, {len(reg['registered_silently_wrong'])} silently wrong")
    # the train subjects' identity model (a) and expression model (as mfm build makes them)
    ok = lambda s: not scans[s]["failure"]  # noqa: E731
    tr_n = [s for s in train if scans[s]["label"] == NEUTRAL and ok(s)]
    res_a = mb.build_from_arrays(np.stack([scans[s]["registered"] for s in tr_n]),
                                 np.stack([scans[s]["valid"] for s in tr_n]), regions, ref,
                                 {"chunk": 64})
    model, prior_cov = res_a["model"], res_a.get("prior_cov")
    stable = EX.stable_candidates(regions)
    D, Vv, L = [], [], []
    neutral_of = {scans[s]["subject"]: s for s in tr_n}
    for s in train:
        r = scans[s]
        if r["label"] == NEUTRAL or not ok(s) or r["subject"] not in neutral_of:
            continue
        n = scans[neutral_of[r["subject"]]]
        d, v = EX.expression_offset(n["registered"], n["valid"], r["registered"], r["valid"],
                                    ref.vertices, stable)
        D.append(d)
        Vv.append(v)
        L.append(r["label"])
    expr = EX.build_from_offsets(np.stack(D), np.stack(Vv), L, sorted(set(L)), stable, 10)
    log(f"expression model: {len(D)} offsets, labels {expr.labels}, variances "
        f"{np.round(expr.variances[:5], 1).tolist()}")
    parts = set(a.parts.split(","))
    ident = (identity_figures(scans, train, held, ref, regions, expr, model, log)
             if "identity" in parts else None)
    trans = transfer_figures(scans, held_s, expr, model, log) if "transfer" in parts else None
    doc = dict(part=True, registration=reg, identity=ident, transfer=trans)
    _write(a.out, doc)
    held_fit = held
    if a.max_neutralise:       # round robin over the labels, the first subjects first
        by = {}
        for s in held:
            if scans[s]["label"] != NEUTRAL:
                by.setdefault(scans[s]["label"], []).append(s)
        ex = [v[i] for i in range(max(map(len, by.values()))) for v in by.values()
              if i < len(v)][:a.max_neutralise]
        subj = {scans[s]["subject"] for s in ex}
        held_fit = sorted(set(ex) | {s for s in held if scans[s]["label"] == NEUTRAL
                                     and scans[s]["subject"] in subj})
    neut = None
    if "neutralisation" in parts:
        idm = {}
        for name in a.identity_models.split(","):
            if name == "5x5":
                idm[f"{model.n_components}x{model.n_regions}"] = (model, prior_cov)
            elif name == "application":
                app, app_cov = application_model(res_a, tr_n, scans, regions, ref)
                idm[f"global_{app.n_components}"] = (app, app_cov)
            else:
                raise SystemExit(f"--identity-models: unknown {name!r} (5x5, application)")
        neut = neutralisation_figures(scans, held_fit, idm, expr, log)
    doc = dict(
        database=dict(db=a.db, store=a.store, scans=len(scans), subjects=len(subjects),
                      labels=labels, train_subjects=len(train_s), held_out_subjects=len(held_s),
                      note="the bar's size is 40 subjects x 4 expressions; this run: "
                           f"{len(subjects)} subjects x {len(labels)} labels (neutral + "
                           f"{len(labels) - 1} expressions); neutralisation on "
                           f"{sum(scans[s]['label'] != NEUTRAL for s in held_fit)} held-out "
                           "expression scans"),
        registration=reg, identity=ident, neutralisation=neut, transfer=trans,
        expression_model=dict(offsets=len(D), components=expr.n_components,
                              variances_mm2=expr.variances.tolist(), labels=list(expr.labels),
                              note="variances_mm2: the mean square of each coefficient e_j, "
                                   "the coefficient of an orthonormal component of the whole "
                                   "(3V,) offset: per vertex sigma_j / sqrt(V) (V = "
                                   f"{expr.n_vertices}), e.g. the first "
                                   f"{np.sqrt(expr.variances[0] / expr.n_vertices):.2f} mm"),
        seconds=time.perf_counter() - t0)
    _write(a.out, doc)
    log(f"-> {a.out} ({doc['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
