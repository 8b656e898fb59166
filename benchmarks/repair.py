"""Repair and fit of held-out defective scans, judged on the surface (issue 13; DESIGN.md §4).

Usage::

    python benchmarks/repair.py [--train 120] [--n 8] [--test-seed 1000] [--profiles partial,half,lower,upper,corrupt]
                                [--fit-profiles realistic] [--cache /tmp/mfm-bench-repair]
                                [--workers 2] [--samples 5000] [--oracle] [--out benchmarks/out]
                                [--true-pose 0|1|2] [--sizes 5x10,g50,...] [--control] [--descriptor]
                                [--store STORE] [--json PATH]

Model: ``mfm build`` (``pipeline.build``, catalog defaults: 5 regions × 5 components) of
``--train`` realistic synthetic scans (``mfm synth --seed 5``), built once and cached in
``--cache``/model-<hash of the stage versions, registration and model parameters, n>.
Held-out scans: ``--n`` scans of each defect profile (``data_synth`` ``partial``, ``half``,
``lower``, ``upper``, ``corrupt``; database seed 1000, so no identity of the training set)
go through ``mfm repair SCAN --model STORE --out OUT.ply``, and ``--n`` full ``realistic``
scans through ``mfm fit SCAN --model STORE --out DIR`` (DIR/reconstruction.ply), called
in-process the way the CLI runs them (:func:`run_repair`, :func:`run_fit`: the thin
adapters to update when the commands change). The commands fit the store's application
model (``model/application``, catalog ``model: application:``, default global 50) when
it holds one; ``--descriptor`` also runs them with ``--descriptor-only`` (the 5×5 model
alone, the default before issue 30: ``cmd5``).

Per profile (DESIGN.md §4; ``stages.geometry.surface.surface_error`` against the true surface the
scanner saw, posed ICT vertices [0, 11248), the reverse figure on its face part [0, 6706)):

- ``placed``: share of the scans whose output's vertex-wise median error is ≤ 10 mm
  (a failed scan is not placed);
- surface RMS of the output (output vertex → true surface), median over scans, on the
  whole face and on the part the scan does not measure correctly (``~truth.measured``),
  its p95, the reverse figure (true face → output surface) and the vertex-wise median;
- the two naive fills, both given the truth's correspondence on the measured part: the
  model's mean face similarity-aligned (Umeyama) onto the true positions of the measured
  reference vertices (the mean "with the true pose"), and the reference warped by a TPS
  (``stages.registration.warp``) fitted on ≤ 300 measured vertices' true positions;
- ``ratio`` = median over the completed scans of (surface RMS of the output / surface RMS
  of the aligned mean), and the same against the TPS fill;
- CPU seconds per scan of the command (reading the store and the scan included);
- with ``--oracle``, the model's floors (:func:`oracle_fills`): the ratio of the model
  fitted to the true positions of the measured reference vertices, and of all of them;
- failures with their one-line reason;
- the same fit at the *true* pose (:func:`true_pose_output`; ``--true-pose 1``, the
  default: held there, parameters only; 2: also only started there): ``r_true``, its
  placed count and the **pose penalty** ``pen`` = ratio / r_true (DESIGN.md §4), per scan
  (worst ``pen_mx``) and of the medians;
- ``--sizes``: larger models built from the store's own training faces (the store keeps
  the catalog's 5 components; :func:`size_models`) compared in process on the same scans
  (:func:`size_outputs`): ``SIZE`` as the application model, ``5x5@SIZE`` (the 5×5 model
  placed, its pose refined by ``SIZE``: ``fit_scan(pose_model=...)``), ``true SIZE`` held
  at the true pose, and the 5×5 model with a prior that knows its error (``5x5+err``,
  ``5x5+nu``, ``5x5dw=X``); a second table per profile and model.

- ``--control`` (issue 30 item 4): the descriptor and application models built by the
  same code from the TRUE reference vertices of the same training scans
  (:func:`truth_models`), and every model (mfm's and the truth's) held at the true pose
  on the same scans: per profile the ratio of each, and mfm / truth (the loss in the
  built model); a third table.

Example (issue 30)::

    python benchmarks/repair.py --n 8 --sizes 5x10,g50
    python benchmarks/repair.py --n 8 --control --descriptor --oracle

Prints a table and one JSON line; writes OUT/repair.json (and ``--json`` if given).
"""
import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

# this folder comes first on sys.path: keep its scripts from shadowing the packages
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

TRAIN_SEED = 5
TEST_SEED = 1000
PLACED_MM = 10.0          # vertex-wise median error of a reconstruction "placed right"
TPS_POINTS = 300
REPAIR_PROFILES = ("partial", "half", "lower", "upper", "corrupt")
MFM = str(Path(sys.executable).with_name("mfm"))


# ---------------------------------------------------------------- the commands (adapters)

def run_repair(scan, store, work, *extra):
    """``mfm repair SCAN --model STORE --out WORK/<stem>.ply [extra]`` in this process; the
    repaired face (V, 3) mm in the scan frame. Raises the command's MfmError."""
    from pipeline.cmd_repair import command
    from pipeline.io import read_mesh

    out = os.path.join(work, Path(scan).stem + "".join(extra) + ".ply")
    command.main([os.fspath(scan), "--model", store, "--out", out, *extra],
                 standalone_mode=False)
    return read_mesh(out)[0]


def run_fit(scan, store, work, *extra):
    """``mfm fit SCAN --model STORE --out WORK/<stem>_fit [extra]`` in this process; the
    reconstruction (V, 3) mm in the scan frame. Raises the command's MfmError."""
    from pipeline.cmd_fit import command
    from pipeline.io import read_mesh

    out = os.path.join(work, Path(scan).stem + "".join(extra) + "_fit")
    command.main([os.fspath(scan), "--model", store, "--out", out, *extra],
                 standalone_mode=False)
    return read_mesh(os.path.join(out, "reconstruction.ply"))[0]


COMMANDS = {"repair": run_repair, "fit": run_fit}


_MODELS = {}


def store_models(store, control=None):
    """The models of a run, loaded once per process: ``5x5`` (the store's descriptor),
    ``app`` (its application model, when stored) and, with ``control`` (the pickle of
    :func:`truth_models`), ``truth 5x5`` / ``truth app``: {name: (model, basis, prior)}."""
    key = (store, control)
    if key not in _MODELS:
        import pickle

        from pipeline.appcli import joint_prior
        from pipeline.appmodel import load_application
        from pipeline.modelbuild import load_model
        from stages.applications import model_basis

        model = load_model(store)
        out = {"5x5": (model, model_basis(model), joint_prior(store, model))}
        app = load_application(store, model)
        if app is not None:
            out["app"] = (app.model, app.basis, app.prior_cov)
        if control:
            with open(control, "rb") as fh:
                for name, (m, cov) in pickle.load(fh).items():
                    out[f"truth {name}"] = (m, model_basis(m), cov)
        _MODELS[key] = out
    return _MODELS[key]


def true_pose_output(kind, scan, models, truth_ref, fixed=True):
    """The command's surface fit at the *true* pose (an oracle, not a method): the scan
    read and cleaned as the command does (``mfm repair``: the partial-scan cleanup),
    :func:`stages.applications.fit_scan` of ``models`` = (model, basis, prior_cov) at the
    similarity that takes the model mean onto the true positions of all reference vertices
    (model -> scan; the model frame is the one the training faces were Procrustes-aligned
    to), held there (``fixed``: only the parameters are fitted,
    ``SurfaceFitParams.fix_pose``) or only started there, no pose search, and for
    ``repair`` the measured part kept as the command keeps it. The pose penalty of a
    profile is its ratio with the command's own pose / the held one's. Returns (V, 3) mm
    in the scan frame."""
    from pipeline.appcli import partial_registration_params
    from pipeline.io import read_mesh
    from stages.applications import SurfaceFitParams, fit_scan, keep_measured
    from stages.geometry.procrustes import similarity_procrustes
    from stages.registration.cleanup import cleanup
    from stages.registration.register import RegistrationParams

    model, mb, cov = models
    params = partial_registration_params() if kind == "repair" else RegistrationParams()
    v, f = read_mesh(scan)
    cl = cleanup(v, f, params.cleanup)
    pose = similarity_procrustes(mb.mean, truth_ref)
    res = fit_scan(model, cl.vertices, cl.faces, (pose, None), basis=mb, prior_cov=cov,
                   search="never", params=SurfaceFitParams(fix_pose=fixed))
    if kind == "fit":
        return res.face
    return keep_measured(res.face, res.measured, res.surface.foot, 8.0, max_points=1000)


# ---------------------------------------------------------------- the control (item 4)

def truth_models(store, cache):
    """The control of issue 30 item 4: the descriptor and application models built by the
    same code (``pipeline.modelbuild.build_from_arrays``, the store's model parameters, QC
    off: the same scans the store's model used) from the TRUE reference vertices of the
    same training scans (their truth npz beside the store: ``train/truth/<id>.npz``), so
    the registration (its error along and across the surface, its holes and their fills)
    is the only difference. Pickled once per store in ``cache``; returns its path:
    {``5x5``: (model, prior_cov), ``app``: (model, prior_cov)}."""
    import pickle

    from data_synth import load_truth
    from pipeline.modelbuild import ArrayFaces, build_from_arrays, model_info
    from pipeline.modelbuild._application import application_info, reduce_application
    from pipeline.modelbuild._params import ApplicationModelParams
    from pipeline.reference import store_reference
    from pipeline.store import open_store
    from stages.template.regions import regions_from_reference

    root = open_store(store, mode="r")
    a = application_info(root)
    key = hashlib.blake2b(f"{os.path.abspath(store)}|truth|{(a or {}).get('fingerprint')}"
                          .encode(), digest_size=6).hexdigest()
    path = os.path.join(cache, f"truth-{key}.pkl")
    if os.path.exists(path):
        return path
    info = model_info(root)
    ids = list(info["scans_used"])
    folder = os.path.join(os.path.dirname(os.path.abspath(store)), "train", "truth")
    X = np.stack([load_truth(os.path.join(folder, f"{sid}.npz"))["reference_vertices"]
                  for sid in ids]).astype(np.float64)
    ref = store_reference(store)
    regions = regions_from_reference(ref)
    params = dict(info["params"], qc=False)
    res = build_from_arrays(X, None, regions, ref, params)
    out = {"5x5": (res["model"], res["prior_cov"])}
    if a is not None:
        p = ApplicationModelParams(kind=a["kind"], components=int(a["components"]),
                                   role=a.get("role", "application"),
                                   resurface=bool(a.get("resurface", False)))
        out["app"] = reduce_application(ArrayFaces(X), list(range(len(X))), res["target"],
                                        res["model"], float(params["beta"]), p, regions,
                                        ref.faces, int(params["rank"]))
    os.makedirs(cache, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(out, fh)
    return path


# ---------------------------------------------------------------- model sizes (--sizes)

def size_models(store, sizes, cache):
    """Larger models of the store's own training faces for ``--sizes`` (the store keeps
    only the catalog's c components per region; the incremental PCA's rank is 64): the
    training faces aligned and filled as the builder does
    (``pipeline.modelbuild.load_training_faces``), then ``stages.model.pca.fit_model``
    (``RxC``: C components per region) or ``pca.global_model`` (``gN``: one region, N
    components), rank 64, each with its joint prior (the covariance of the training
    faces' projections). Pickled once per store and sizes in ``cache``; returns its path."""
    import pickle

    from pipeline.modelbuild import load_model, load_training_faces, model_info
    from pipeline.store import open_store
    from stages.applications import parameter_covariance
    from stages.model import pca

    key = hashlib.blake2b(f"{os.path.abspath(store)}|{sizes}|2".encode(), digest_size=6).hexdigest()
    path = os.path.join(cache, f"sizes-{key}.pkl")
    if os.path.exists(path):
        return path
    model = load_model(store)
    root = open_store(store, mode="r")
    info = model_info(root)
    faces, valid = load_training_faces(root, list(info["scans_used"]), model=model,
                                       beta=float((info.get("params") or {}).get("beta", 1.0)))
    # the catalog model's own error (priors that know it, 5x5+err / 5x5+nu): the residual
    # variance per vertex, and the data weight from the discarded components' variances
    from stages.applications._basis import effective_measurements, residual_variance

    full = pca.fit_model(faces, model.region_names, model.vertex_ids, model.weights,
                         model.faces, 64, 64)
    c = model.n_components
    out = {"_base": dict(error_var=residual_variance(model, faces, valid),
                         nu=effective_measurements([v[c:] for v in full.variances])
                         / model.n_vertices)}
    for name in [x for x in sizes if not x.startswith("5x5")]:
        if name.startswith("g"):
            m = pca.global_model(faces, model.faces, int(name[1:]), 64)
        else:
            c = int(name.split("x")[1])
            m = pca.fit_model(faces, model.region_names, model.vertex_ids, model.weights,
                              model.faces, c, 64)
        W = np.stack([pca.project(m, f) for f in faces])
        out[name] = (m, parameter_covariance(W))
    for name in [x for x in sizes if x.startswith("5x5")]:
        out[name] = {"dw": float(name.split("dw=")[1])} if "dw=" in name else {}
    os.makedirs(cache, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(out, fh)
    return path


def size_outputs(kind, scan, store, sizes_path, truth_ref):
    """Per model size: the command's fit in this process (registration as the command
    does it, once) with ``SIZE`` as the application model, with the 5×5 model placed and
    its pose refined by ``SIZE`` (``5x5@SIZE``: ``fit_scan(pose_model=...)``), and
    ``SIZE`` held at the true pose (``true SIZE``). Returns {name: ((V, 3) mm, CPU s)}."""
    import pickle

    from pipeline.appcli import (joint_prior, partial_registration_params, prepare_scan,
                                 start_pose)
    from pipeline.modelbuild import load_model
    from pipeline.reference import store_reference
    from stages.applications import SurfaceFitParams, fit_scan, keep_measured, model_basis
    from stages.geometry.procrustes import similarity_procrustes

    with open(sizes_path, "rb") as fh:
        sizes = pickle.load(fh)
    model = load_model(store)
    mb, cov = model_basis(model), joint_prior(store, model)
    t0 = time.process_time()
    sc = prepare_scan(scan, "mm", partial_registration_params() if kind == "repair" else None,
                      reference=store_reference(store))
    reg_s = time.process_time() - t0

    def output(res):
        if kind == "fit":
            return res.face
        return keep_measured(res.face, res.measured, res.surface.foot, 8.0, max_points=1000)

    out = {}
    base = sizes.pop("_base", {})
    for name in [n for n in sizes if n.startswith("5x5")]:
        # the catalog model with a prior that knows its error: +err the residual variance
        # per vertex in the data term, +nu the data weight n_eff / V, dw=X a given weight
        opt = sizes.pop(name)
        P = SurfaceFitParams(data_weight=opt.get("dw", base["nu"] if "+nu" in name else
                                                 SurfaceFitParams.data_weight))
        t0 = time.process_time()
        res = fit_scan(model, sc["vertices"], sc["faces"], start_pose(sc["registration"], mb),
                       basis=mb, prior_cov=cov, params=P,
                       model_error=base["error_var"] if "+err" in name else None)
        out[name] = (output(res), time.process_time() - t0 + reg_s)
    for name, (big, big_cov) in sizes.items():
        bb = model_basis(big)
        for label, args in ((name, dict(basis=bb, prior_cov=big_cov)),
                            (f"5x5@{name}", dict(basis=mb, prior_cov=cov,
                                                 pose_model=(bb, big_cov)))):
            t0 = time.process_time()
            m = big if label == name else model
            res = fit_scan(m, sc["vertices"], sc["faces"],
                           start_pose(sc["registration"], args["basis"]), **args)
            out[label] = (output(res), time.process_time() - t0 + reg_s)
        t0 = time.process_time()
        res = fit_scan(big, sc["vertices"], sc["faces"],
                       (similarity_procrustes(bb.mean, truth_ref), None), basis=bb,
                       prior_cov=big_cov, search="never", params=SurfaceFitParams(fix_pose=True))
        out[f"true {name}"] = (output(res), time.process_time() - t0)
    return out


# ---------------------------------------------------------------- data and model (cached)

def model_key(n_train):
    """Short hash of what the model depends on: stage versions, registration and model
    parameters, the number of training scans."""
    from pipeline.modelbuild import ModelParams
    from stages.registration import cleanup, landmarks, resample, warp
    from stages.registration.register import RegistrationParams

    text = json.dumps([[m.VERSION for m in (cleanup, landmarks, warp, resample)],
                       RegistrationParams().to_dict(), str(ModelParams()), n_train, TRAIN_SEED],
                      sort_keys=True, default=str)
    return hashlib.blake2b(text.encode(), digest_size=6).hexdigest()


def ensure_model(cache, n_train, workers):
    """The store of ``mfm build`` of ``n_train`` realistic scans (built when missing)."""
    from data_synth import write_database

    folder = os.path.join(cache, f"model-{model_key(n_train)}")
    store = os.path.join(folder, "store.zarr")
    stamp = os.path.join(folder, ".complete")
    if os.path.exists(stamp):
        return store, None
    os.makedirs(folder, exist_ok=True)
    t0 = time.perf_counter()
    db = os.path.join(folder, "train")
    if not os.path.exists(os.path.join(db, "manifest.csv")):
        write_database(db, n_train, seed=TRAIN_SEED, profile="realistic", progress=False,
                       workers=workers)
    cat = os.path.join(folder, "catalog.yaml")
    with open(cat, "w") as fh:
        fh.write(f"database: {{scans: '{db}/scans/*.ply', truth: '{db}/truth'}}\n"
                 f"store: '{store}'\n")
    r = subprocess.run([MFM, "build", cat, "--no-report", "-q", "--workers", str(workers)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"mfm build failed ({r.returncode}): {r.stderr.strip()[-2000:]}")
    open(stamp, "w").close()
    return store, time.perf_counter() - t0


def ensure_scans(cache, profile, n, seed=TEST_SEED):
    """``n`` held-out scans of ``profile`` (database ``seed``, default TEST_SEED): folder."""
    from data_synth import write_database

    folder = os.path.join(cache, f"test-{profile}-{seed}-{n}")
    if not os.path.exists(os.path.join(folder, "manifest.csv")):
        write_database(folder, n, seed=seed, profile=profile, progress=False)
    return folder


# ---------------------------------------------------------------- evaluation of one scan

def naive_fills(mean_face, ref_vertices, truth_ref, measured, seed):
    """(aligned mean, TPS fill), (V, 3) mm in the scan frame, from the true positions
    of the measured reference vertices."""
    from stages.geometry.procrustes import apply_similarity, similarity_procrustes
    from stages.registration.warp import apply_tps, fit_tps

    ids = np.flatnonzero(measured)
    mean = apply_similarity(mean_face, *similarity_procrustes(mean_face[ids], truth_ref[ids]))
    rng = np.random.default_rng(seed)
    sub = ids[rng.choice(len(ids), min(TPS_POINTS, len(ids)), replace=False)]
    tps = apply_tps(fit_tps(ref_vertices[sub], truth_ref[sub], 0.0), ref_vertices)
    return mean, tps


def oracle_fills(models, truth_ref, measured):
    """The model's floors on a scan, from the truth (not a method: what no fit of this
    model can beat): the joint-prior fit (``stages.applications.repair``, pose and
    parameters, β by cross-validation) of ``models`` = (model, basis, prior_cov) to the
    *true* positions of the measured reference vertices (``measured``: the best use of
    what the scan holds, with the true correspondence), and to all of them (``full``: the
    model's own limit). (V, 3) mm each."""
    from stages.applications import repair

    model, mb, cov = models
    out = {}
    for name, valid in (("measured", measured), ("full", np.ones(len(measured), bool))):
        out[name] = repair(model, truth_ref, valid, keep_measured=False, prior_cov=cov,
                           basis=mb, cv_pose="fixed").vertices
    return out


def one_scan(job):
    """Run the command on one scan and measure its output and the naive fills."""
    (kind, scan, truth_path, store, work, samples, index, a_reverse_fills, oracle, true_pose,
     sizes_path, control, descriptor) = job
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    from data_synth import load_truth
    from pipeline.reference import load_reference
    from stages.errors import MfmError
    from stages.geometry.surface import surface_error

    ref = load_reference()
    t = load_truth(truth_path)
    measured = t["measured"]
    row = {"scan": Path(scan).stem, "measured": float(measured.mean())}
    figure = dict(mask=~measured, n_face=len(ref.vertices),
                  true_reference=t["reference_vertices"], n_samples=samples, seed=index)
    sv, sf = t["surface_vertices"], t["surface_faces"]
    models = store_models(store, control)
    model = models["5x5"][0]
    cmd_models = models.get("app", models["5x5"])        # what the command fits
    mean_face = model.mean_face() if callable(model.mean_face) else model.mean_face
    if measured.sum() >= 4:
        mean, tps = naive_fills(np.asarray(mean_face, np.float64), ref.vertices,
                                t["reference_vertices"], measured, index)
        row["mean"] = surface_error(mean, ref.faces, sv, sf, reverse=a_reverse_fills, **figure)
        row["tps"] = surface_error(tps, ref.faces, sv, sf, reverse=a_reverse_fills, **figure)
        if oracle:
            for name, face in oracle_fills(cmd_models, t["reference_vertices"],
                                           measured).items():
                row[f"floor_{name}"] = surface_error(face, ref.faces, sv, sf, reverse=False,
                                                     **figure)
    for key, fixed in (("true", True), ("true_start", False))[:true_pose]:
        t0 = time.process_time()
        try:
            face = true_pose_output(kind, scan, cmd_models, t["reference_vertices"], fixed)
            row[f"{key}_cpu_s"] = time.process_time() - t0
            row[key] = surface_error(face, ref.faces, sv, sf, reverse=False, **figure)
        except MfmError as exc:
            row[f"{key}_error"] = f"{type(exc).__name__}: {exc}"
    # the control (--control): every model held at the true pose, mfm's and the truth's
    for name in [n for n in models if control]:
        try:
            face = true_pose_output(kind, scan, models[name], t["reference_vertices"], True)
            row[f"ctl {name}"] = surface_error(face, ref.faces, sv, sf, reverse=False, **figure)
        except MfmError as exc:
            row[f"ctl {name} error"] = f"{type(exc).__name__}: {exc}"
    if descriptor:       # the command with the descriptor model alone (today's default)
        t0 = time.process_time()
        try:
            out5 = COMMANDS[kind](scan, store, work, "--descriptor-only")
            row["cmd5"] = dict(surface_error(out5, ref.faces, sv, sf, reverse=False, **figure),
                               cpu_s=time.process_time() - t0)
        except MfmError as exc:
            row["cmd5_error"] = f"{type(exc).__name__}: {exc}"
    if sizes_path:
        try:
            for name, (face, cpu) in size_outputs(kind, scan, store, sizes_path,
                                                  t["reference_vertices"]).items():
                row[f"size {name}"] = dict(surface_error(face, ref.faces, sv, sf, reverse=False,
                                                         **figure), cpu_s=cpu)
        except MfmError as exc:
            row["size_error"] = f"{type(exc).__name__}: {exc}"
    t0 = time.process_time()
    try:
        out = COMMANDS[kind](scan, store, work)
    except MfmError as exc:
        row["error"] = f"{type(exc).__name__}: {exc}"
        return row
    except Exception as exc:       # a crash is a failure too, with its reason
        row["error"] = f"crash {type(exc).__name__}: {exc}"
        return row
    row["cpu_s"] = time.process_time() - t0
    doc = os.path.join(work, Path(scan).stem + (".json" if kind == "repair" else "_fit/params.json"))
    if os.path.exists(doc):
        with open(doc) as fh:
            d = json.load(fh)
        row["chosen"] = d["chosen"]["name"]
        row["hypotheses"] = d["hypotheses_tried"]
    if out.shape != ref.vertices.shape:
        row["error"] = f"output has {len(out)} vertices, the reference {len(ref.vertices)}"
        return row
    row["out"] = surface_error(out, ref.faces, sv, sf, **figure)
    return row


# ---------------------------------------------------------------- summary

def _med(rows, key, fig):
    v = [r[key][fig] for r in rows if key in r and r[key].get(fig) is not None]
    return float(np.median(v)) if v else None


def summarise(kind, profile, rows):
    done = [r for r in rows if "out" in r]
    placed = [r for r in done if r["out"]["vertex_median_mm"] <= PLACED_MM]
    s = {"command": kind, "profile": profile, "n": len(rows), "completed": len(done),
         "placed": len(placed), "placed_share": len(placed) / max(1, len(rows)),
         "failures": [f"{r['scan']}: {r['error']}" for r in rows if "error" in r],
         "misplaced": [f"{r['scan']}: vertex median {r['out']['vertex_median_mm']:.1f} mm"
                       for r in done if r["out"]["vertex_median_mm"] > PLACED_MM],
         "measured_share_median": float(np.median([r["measured"] for r in rows]))}
    for key in ("out", "mean", "tps"):
        s[key] = {fig: _med(done, key, fig) for fig in
                  ("rms_mm", "missing_rms_mm", "p95_mm", "reverse_rms_mm",
                   "reverse_missing_rms_mm", "vertex_median_mm")}
    for key in ("floor_measured", "floor_full"):          # ratios of the floors themselves
        q = [r[key]["rms_mm"] / r["mean"]["rms_mm"] for r in rows
             if key in r and "mean" in r and r["mean"]["rms_mm"]]
        s[f"ratio_{key}"] = float(np.median(q)) if q else None
    for base in ("mean", "tps"):
        q = [r["out"]["rms_mm"] / r[base]["rms_mm"] for r in done
             if base in r and r[base]["rms_mm"]]
        qm = [r["out"]["missing_rms_mm"] / r[base]["missing_rms_mm"] for r in done
              if base in r and r[base].get("missing_rms_mm") and
              r["out"].get("missing_rms_mm") is not None]
        s[f"ratio_{base}"] = float(np.median(q)) if q else None
        s[f"ratio_{base}_missing"] = float(np.median(qm)) if qm else None
        qp = [r["out"]["rms_mm"] / r[base]["rms_mm"] for r in placed
              if base in r and r[base]["rms_mm"]]
        s[f"ratio_{base}_placed"] = float(np.median(qp)) if qp else None
    # the same fit started from the true pose (--true-pose): its ratio, placed-right count
    # and the pose penalty (ratio with the command's pose / ratio with the true pose)
    tru = [r for r in rows if "true" in r]
    if tru:
        s["true_completed"] = len(tru)
        s["true_placed"] = sum(r["true"]["vertex_median_mm"] <= PLACED_MM for r in tru)
        q = [r["true"]["rms_mm"] / r["mean"]["rms_mm"] for r in tru if r["mean"]["rms_mm"]]
        s["ratio_true"] = float(np.median(q)) if q else None
        s["pose_penalty"] = (s["ratio_mean"] / s["ratio_true"]
                             if s["ratio_mean"] and s["ratio_true"] else None)
        pp = [r["out"]["rms_mm"] / r["true"]["rms_mm"] for r in done if "true" in r]
        s["pose_penalty_scan_median"] = float(np.median(pp)) if pp else None
        s["pose_penalty_scan_max"] = float(np.max(pp)) if pp else None
        s["true_failures"] = [f"{r['scan']}: {r['true_error']}" for r in rows
                              if "true_error" in r]
    q = [r["true_start"]["rms_mm"] / r["mean"]["rms_mm"] for r in rows
         if "true_start" in r and r["mean"]["rms_mm"]]
    s["ratio_true_start"] = float(np.median(q)) if q else None
    # model sizes (--sizes): ratio, placed, CPU per variant; the pose penalty against the
    # same size held at the true pose ('true SIZE'; 5x5@SIZE against the 5x5 one, r_true)
    names = sorted({k[5:] for r in rows for k in r if k.startswith("size ")})
    s["sizes"] = {}
    for name in names:
        have = [r for r in rows if f"size {name}" in r and r["mean"]["rms_mm"]]
        q = [r[f"size {name}"]["rms_mm"] / r["mean"]["rms_mm"] for r in have]
        s["sizes"][name] = dict(
            n=len(have), ratio=float(np.median(q)) if q else None,
            placed=sum(r[f"size {name}"]["vertex_median_mm"] <= PLACED_MM for r in have),
            cpu_s=float(np.median([r[f"size {name}"]["cpu_s"] for r in have])) if have else None)
    for name, d in s["sizes"].items():
        if name.startswith("true "):
            continue
        base = {"ratio": s.get("ratio_true")} if "@" in name or name.startswith("5x5") \
            else s["sizes"].get(f"true {name}")
        d["pose_penalty"] = (d["ratio"] / base["ratio"] if base and base.get("ratio")
                             and d["ratio"] else None)
    cpu = [r["cpu_s"] for r in done]
    s["cpu_s_per_scan"] = float(np.median(cpu)) if cpu else None
    # the control (--control): each model held at the true pose, mfm's vs the truth's
    names = sorted({k[4:] for r in rows for k in r if k.startswith("ctl ")
                    and not k.endswith(" error")})
    s["control"] = {}
    for name in names:
        q = [r[f"ctl {name}"]["rms_mm"] / r["mean"]["rms_mm"] for r in rows
             if f"ctl {name}" in r and r["mean"]["rms_mm"]]
        s["control"][name] = float(np.median(q)) if q else None
    c5 = [r for r in rows if "cmd5" in r and r["mean"]["rms_mm"]]
    if c5:          # --descriptor: the command with the descriptor model alone
        s["ratio_cmd5"] = float(np.median([r["cmd5"]["rms_mm"] / r["mean"]["rms_mm"]
                                           for r in c5]))
        s["cmd5_placed"] = sum(r["cmd5"]["vertex_median_mm"] <= PLACED_MM for r in c5)
        s["cmd5_cpu_s"] = float(np.median([r["cmd5"]["cpu_s"] for r in c5]))
    return s


def _f(x, w=7, p=2):
    return f"{'-':>{w}}" if x is None else f"{x:>{w}.{p}f}"


def print_table(summaries):
    print(f"{'command':<8}{'profile':<10}{'n':>3}{'fail':>5}{'placed':>7}{'meas':>6}"
          f"{'RMS':>7}{'miss':>7}{'p95':>7}{'rev':>7}{'vtx':>7} |{'mean':>7}{'miss':>7}"
          f"{'rev':>7} |{'TPS':>7}{'miss':>7} |{'ratio':>7}{'r_miss':>7}{'r_TPS':>7}{'s/scan':>7}"
          f"{'floor':>7}{'f_full':>7} |{'r_true':>7}{'t_plc':>6}{'pen':>6}{'pen_mx':>7}{'r_tst':>7}")
    for s in summaries:
        o, m, t = s["out"], s["mean"], s["tps"]
        print(f"{s['command']:<8}{s['profile']:<10}{s['n']:>3}{len(s['failures']):>5}"
              f"{100 * s['placed_share']:>6.0f}%{s['measured_share_median']:>6.2f}"
              f"{_f(o['rms_mm'])}{_f(o['missing_rms_mm'])}{_f(o['p95_mm'])}"
              f"{_f(o['reverse_rms_mm'])}{_f(o['vertex_median_mm'])} |{_f(m['rms_mm'])}"
              f"{_f(m['missing_rms_mm'])}{_f(m['reverse_rms_mm'])} |{_f(t['rms_mm'])}"
              f"{_f(t['missing_rms_mm'])} |{_f(s['ratio_mean'])}{_f(s['ratio_mean_missing'])}"
              f"{_f(s['ratio_tps'])}{_f(s['cpu_s_per_scan'], p=1)}"
              f"{_f(s.get('ratio_floor_measured'))}{_f(s.get('ratio_floor_full'))} |"
              f"{_f(s.get('ratio_true'))}"
              f"{(str(s['true_placed']) + '/' + str(s['n'])) if 'true_placed' in s else '-':>6}"
              f"{_f(s.get('pose_penalty'), 6)}{_f(s.get('pose_penalty_scan_max'))}"
              f"{_f(s.get('ratio_true_start'))}")
    print("RMS/miss/p95: output vertex -> true surface, whole face / part not measured "
          "correctly / p95 (mm, median over scans); rev: true face -> output surface; vtx: "
          "vertex-wise median; mean: model mean aligned on the true measured part; TPS: "
          "reference warped on it; ratio = median(output RMS / mean RMS); r_miss on the "
          f"unmeasured part; placed: vertex-wise median <= {PLACED_MM:g} mm; s/scan: CPU s "
          "of the command; floor / f_full (--oracle): ratio of the model fitted to the true "
          "positions of the measured / of all reference vertices (what no fit of this model "
          "can beat); r_true / t_plc: ratio and placed-right count of the same fit held at "
          "the true pose (parameters only, no search); pen = ratio / r_true (the pose penalty), pen_mx "
          "its worst scan; r_tst: started from the true pose, pose refined (--true-pose 2)")
    for s in summaries:
        for f in s["failures"] + s["misplaced"] + s.get("true_failures", []):
            print(f"  {s['command']} {s['profile']}: {f}")


def print_sizes(summaries):
    names = []
    for s in summaries:
        names += [n for n in s.get("sizes", {}) if n not in names]
    if not names:
        return
    print(f"\n{'profile':<10}{'model':<10}{'ratio':>7}{'r_true':>7}{'pen':>6}{'placed':>8}"
          f"{'s/scan':>7}")
    for s in summaries:
        print(f"{s['profile']:<10}{'5x5 cmd':<10}{_f(s['ratio_mean'])}{_f(s.get('ratio_true'))}"
              f"{_f(s.get('pose_penalty'), 6)}{s['placed']:>5}/{s['n']:<2}"
              f"{_f(s['cpu_s_per_scan'], p=1)}")
        for n in names:
            if n.startswith("true ") or n not in s["sizes"]:
                continue
            d, t = s["sizes"][n], s["sizes"].get(f"true {n}", {})
            rt = s.get("ratio_true") if "@" in n or n.startswith("5x5") else t.get("ratio")
            print(f"{'':<10}{n:<10}{_f(d['ratio'])}{_f(rt)}{_f(d.get('pose_penalty'), 6)}"
                  f"{d['placed']:>5}/{d['n']:<2}{_f(d['cpu_s'], p=1)}")
    print("model: 5x5 cmd = the command (catalog model); SIZE = that model (from the store's "
          "training faces) as the application model, in process; 5x5@SIZE = the 5x5 model "
          "placed, its pose refined by SIZE (fit_scan pose_model); 5x5+err / +nu / dw=X: the 5x5 "
          "model with its residual variance per vertex in the data term / the data weight "
          "n_eff/V / data weight X; r_true: the same model "
          "held at the true pose (5x5@SIZE: the 5x5 one); pen = ratio / r_true; s/scan: CPU "
          "s per scan (registration included)")


def print_control(summaries):
    if not any(s.get("control") or "ratio_cmd5" in s for s in summaries):
        return
    print(f"\n{'profile':<10}{'ratio':>7}{'cmd5':>7}{'app':>7}{'app_T':>7}{'a/T':>6}"
          f"{'5x5':>7}{'5x5_T':>7}{'5/T':>6}{'floor':>7}{'f_full':>7}")
    for s in summaries:
        c = s.get("control", {})

        def rel(a, b):
            return a / b if a and b else None
        print(f"{s['profile']:<10}{_f(s['ratio_mean'])}{_f(s.get('ratio_cmd5'))}"
              f"{_f(c.get('app'))}{_f(c.get('truth app'))}"
              f"{_f(rel(c.get('app'), c.get('truth app')), 6)}{_f(c.get('5x5'))}"
              f"{_f(c.get('truth 5x5'))}{_f(rel(c.get('5x5'), c.get('truth 5x5')), 6)}"
              f"{_f(s.get('ratio_floor_measured'))}{_f(s.get('ratio_floor_full'))}")
    print("ratio: the command (the store's application model); cmd5: the command with "
          "--descriptor-only (--descriptor); app / 5x5: mfm's application / descriptor "
          "model held at the true pose; _T: the same model built from the TRUE reference "
          "vertices of the same training scans (--control); a/T, 5/T: mfm / truth (the loss "
          "in the built model); floor / f_full (--oracle): the command's model fitted to "
          "the true positions of the measured / all reference vertices")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=int, default=120)
    ap.add_argument("--n", type=int, default=8, help="held-out scans per profile")
    ap.add_argument("--test-seed", type=int, default=TEST_SEED,
                    help="database seed of the held-out scans (77: a second, harder set)")
    ap.add_argument("--profiles", default=",".join(REPAIR_PROFILES),
                    help="defect profiles repaired with `mfm repair` (comma-separated; '' none)")
    ap.add_argument("--fit-profiles", default="realistic",
                    help="profiles fitted with `mfm fit` (comma-separated; '' none)")
    ap.add_argument("--cache", default="/tmp/mfm-bench-repair")
    ap.add_argument("--workers", type=int, default=2, help="processes (build and scans)")
    ap.add_argument("--samples", type=int, default=3000,
                    help="points sampled on the true face for the reverse figure")
    ap.add_argument("--reverse-fills", action="store_true",
                    help="also the reverse figure of the naive fills (slower)")
    ap.add_argument("--oracle", action="store_true",
                    help="also the model's floors from the truth (fit to the true positions "
                         "of the measured / all reference vertices)")
    ap.add_argument("--true-pose", type=int, default=1, choices=(0, 1, 2),
                    help="the same fit at the true pose: 0 not, 1 held there (the pose "
                         "penalty), 2 also only started there (r_tst)")
    ap.add_argument("--sizes", default="",
                    help="larger models built from the store's training faces, compared "
                         "in process (comma-separated RxC or gN, e.g. 5x10,g50), and the "
                         "catalog model with a prior that knows its error (5x5+err, 5x5+nu, "
                         "5x5+err+nu) or a given data weight (5x5dw=0.02)")
    ap.add_argument("--control", action="store_true",
                    help="also the models built from the TRUE reference vertices of the same "
                         "training scans, every model held at the true pose (issue 30 item 4)")
    ap.add_argument("--descriptor", action="store_true",
                    help="also the command with --descriptor-only (the descriptor model alone)")
    ap.add_argument("--store", default=None,
                    help="use this built store as the model instead of building one")
    ap.add_argument("--model-only", action="store_true", help="build the model and stop")
    ap.add_argument("--out", default=os.path.join(_HERE, "out"))
    ap.add_argument("--json", default=None, help="also write the JSON here")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    store, build_s = (a.store, None) if a.store else ensure_model(a.cache, a.train, a.workers)
    report = {"train": a.train, "n": a.n, "store": store, "build_seconds": build_s}
    if a.model_only:
        print(json.dumps(report))
        return 0
    import tempfile

    jobs, keys = [], []
    plan = [("repair", p) for p in a.profiles.split(",") if p.strip()] + \
           [("fit", p) for p in a.fit_profiles.split(",") if p.strip()]
    work = tempfile.mkdtemp(prefix="mfm-bench-repair-")
    sizes = [x.strip() for x in a.sizes.split(",") if x.strip()]
    sizes_path = size_models(store, sizes, a.cache) if sizes else None
    control = truth_models(store, a.cache) if a.control else None
    for kind, profile in plan:
        folder = ensure_scans(a.cache, profile, a.n, a.test_seed)
        import pandas as pd

        man = pd.read_csv(os.path.join(folder, "manifest.csv"))
        for i, r in man.iterrows():
            jobs.append((kind, os.path.join(folder, r.file), os.path.join(folder, r.truth),
                         store, work, a.samples, int(i), a.reverse_fills, a.oracle,
                         a.true_pose, sizes_path, control, a.descriptor))
            keys.append((kind, profile))
    t0 = time.perf_counter()
    if a.workers > 1:
        with ProcessPoolExecutor(a.workers) as ex:
            rows = list(ex.map(one_scan, jobs))
    else:
        rows = [one_scan(j) for j in jobs]
    report["seconds"] = time.perf_counter() - t0
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    summaries = [summarise(kind, profile, [r for r, k in zip(rows, keys) if k == (kind, profile)])
                 for kind, profile in plan]
    report["profiles"] = summaries
    report["scans"] = [{"command": k[0], "profile": k[1], **r} for r, k in zip(rows, keys)]
    print(f"model: mfm build of {a.train} realistic scans ({store}); {a.n} held-out scans per "
          f"profile; {report['seconds']:.0f} s")
    print_table(summaries)
    print_sizes(summaries)
    print_control(summaries)
    doc = json.dumps(report, default=float)
    for path in [os.path.join(a.out, "repair.json")] + ([a.json] if a.json else []):
        with open(path, "w") as fh:
            fh.write(doc)
    print(json.dumps({k: v for k, v in report.items() if k != "scans"}, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
