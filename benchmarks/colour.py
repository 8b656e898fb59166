"""Colour benchmark (issue 27, DESIGN.md §4 "Colour error"): the colour stage against the
synthetic albedo, per-vertex (PLY) and textured (OBJ + MTL + PNG) scans, and the
colour space of the colour model.

Part 1, the colour stage: N synthetic scans (``data_synth``, ``--profile``), written
with per-vertex colours and as textured meshes (same geometry), each registered
(``stages.registration.register``) from its own file, then coloured
(:mod:`stages.registration.colour`) through the map-back. ΔE = CIEDE2000 between the
sRGB colour of each coloured vertex and the true albedo of that reference vertex
(``reference_colour``); median / p95 over all coloured vertices, and the share of
valid vertices coloured. Beside it: the same by resample kind (ray hit / rim /
thin sheet), and the *floor*: the colour read at the true place of each reference
vertex on the scan (closest point of the scan surface to the true vertex), which
isolates reading error from correspondence error.

Exposure / white balance: the same scans re-synthesised with per-scan exposure
(gain 2**U(-0.5, 0.5)) and white balance (±8%) and with baked shading, coloured
with each normalisation (none / gain / white_balance) on the same registration.

Cost: CPU seconds of reading the colour (read_colour) + the stage vs the four
registration stages.

Part 3 (``--model-n N``): the colour model from N registered coloured scans, 10 held out.

Part 4 (``--build-n N``): a real build of N per-vertex + N textured scans: the colour
task's seconds against the registration's, and the store's growth.

Part 5 (``--fitrep TRAIN FIT REPAIR``): the colour of ``mfm fit`` on FIT held-out full
scans and of ``mfm repair`` on REPAIR held-out partial scans (the real commands, in
process), against the true albedo, over the mean colour's error (:func:`fitrep_part`).

Part 2, the colour space: regional PCA (the shape model's regions, 5 components)
of the true albedo of ``--train`` identities in linear RGB, CIELAB and sRGB;
generalisation = median ΔE of reconstructing ``--test`` held-out identities,
beside the mean colour's.

    python benchmarks/colour.py --n 10 --model-n 40 --build-n 6 --fitrep 40 10 12 \
        --out benchmarks/results/colour.json
"""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import data_synth  # noqa: E402
from data_synth import albedo as A  # noqa: E402
from pipeline.io import read_colour, read_mesh  # noqa: E402
from pipeline.reference import load_reference  # noqa: E402
from stages.errors import ScanError  # noqa: E402
from stages.model import colour as MC  # noqa: E402
from stages.model import pca  # noqa: E402
from stages.registration import colour as RC  # noqa: E402
from stages.registration.register import register  # noqa: E402
from stages.template.regions import regions_from_reference  # noqa: E402


def true_place(vertices, faces, points):
    """Closest scan-surface point of each true reference vertex: (face (V,), bary (V, 3))."""
    import igl
    import trimesh

    _, fi, cp = igl.point_mesh_squared_distance(np.ascontiguousarray(points, np.float64),
                                                np.ascontiguousarray(vertices, np.float64),
                                                np.ascontiguousarray(faces, np.int64))
    fi = np.asarray(fi).ravel().astype(np.int64)
    bary = trimesh.triangles.points_to_barycentric(vertices[faces[fi]], np.asarray(cp))
    return fi, np.clip(bary, 0, 1) / np.clip(bary, 0, 1).sum(1, keepdims=True)


def source_kwargs(src):
    return (dict(vertex_colours=src.colours) if src.kind == "vertex"
            else dict(uv=src.uv, image=src.image))


def score(res, truth, extra=None):
    de = MC.delta_e(res.colour[res.valid], truth[res.valid])
    out = dict(de=de)
    if extra is not None:
        out.update(extra)
    return out


def pool(items, valid_counts):
    de = np.concatenate([i["de"] for i in items]) if items else np.zeros(0)
    coloured = sum(len(i["de"]) for i in items)
    s = MC.error_summary(de)
    s["coloured_share_of_valid"] = coloured / max(sum(valid_counts), 1)
    return s


def stage_part(n, profile, seed, workdir):
    ref = load_reference()
    kinds = {"vertex": data_synth.ColourSpec("vertex"),
             "texture": data_synth.ColourSpec("texture")}
    variants = {"exposure": data_synth.ColourSpec("vertex", exposure=0.5, white_balance=0.08),
                "shading": data_synth.ColourSpec("vertex", shading=True)}
    for name, spec in {**kinds, **variants}.items():
        data_synth.write_database(os.path.join(workdir, name), n, seed=seed, profile=profile,
                                  progress=False, colour=spec)
    man = __import__("pandas").read_csv(os.path.join(workdir, "vertex", "manifest.csv"))
    acc = {k: [] for k in ("vertex", "texture", "vertex_floor", "texture_floor")}
    by_kind = {k: {1: [], 2: [], 3: []} for k in kinds}
    norm = {f"{v}/{m}": [] for v in ("plain", "exposure", "shading")
            for m in RC.NORMALISE}
    valid_counts = {k: [] for k in kinds}
    cost = dict(register_cpu=[], read_colour_cpu=[], stage_cpu=[])
    failures = []
    for k in kinds:
        for _, row in man.iterrows():
            sid = row.scan_id
            path = os.path.join(workdir, k, "scans", sid + (".ply" if k == "vertex" else ".obj"))
            truth = np.load(os.path.join(workdir, k, "truth", sid + ".npz"))
            tc = truth["reference_colour"]
            v, f = read_mesh(path)
            t0 = time.process_time()
            try:
                reg = register(v, f, ref)
            except ScanError as exc:
                failures.append(dict(scan=sid, kind=k, error=str(exc)))
                continue
            t1 = time.process_time()
            src = read_colour(path, n_vertices=len(v))
            kept = _kept(reg, v, f)
            t2 = time.process_time()
            corners, bary, matched = RC.map_back(reg.valid, reg.triangle, reg.barycentric,
                                                 reg.cleaned_faces, kept, v, f,
                                                 match=src.kind == "texture")
            res = RC.colour(reg.valid, corners, bary, matched, reg.kind, **source_kwargs(src))
            t3 = time.process_time()
            cost["register_cpu"].append(t1 - t0)
            cost["read_colour_cpu"].append(t2 - t1)
            cost["stage_cpu"].append(t3 - t2)
            valid_counts[k].append(int(reg.valid.sum()))
            acc[k].append(score(res, tc))
            for kk in (1, 2, 3):
                m = res.valid & (reg.kind == kk)
                by_kind[k][kk].append(dict(de=MC.delta_e(res.colour[m], tc[m])))
            # floor: the colour at the true place on the scan
            fi, fb = true_place(v, f, truth["reference_vertices"])
            fc = f[fi]
            tv = reg.valid.copy()
            floor = RC.colour(tv, fc, fb, None, None, **source_kwargs(src))
            acc[k + "_floor"].append(score(floor, tc))
            if k == "vertex":
                for var in ("plain", "exposure", "shading"):
                    vp = path if var == "plain" else os.path.join(workdir, var, "scans",
                                                                  sid + ".ply")
                    vs = read_colour(vp, n_vertices=len(v))
                    for m in RC.NORMALISE:
                        r = RC.colour(reg.valid, corners, bary, matched, reg.kind,
                                      params=RC.ColourParams(normalise=m), **source_kwargs(vs))
                        norm[f"{var}/{m}"].append(score(r, tc))
            print(f"{k} {sid}: coloured {res.valid.sum()}/{reg.valid.sum()}, median dE "
                  f"{np.median(acc[k][-1]['de']):.2f}, p95 {np.percentile(acc[k][-1]['de'], 95):.2f}"
                  f" (floor {np.median(acc[k + '_floor'][-1]['de']):.2f}); cpu reg {t1 - t0:.2f} "
                  f"read {t2 - t1:.3f} stage {t3 - t2:.3f}", flush=True)
    out = dict(n=n, profile=profile, seed=seed, failures=failures)
    for k in kinds:
        out[k] = pool(acc[k], valid_counts[k])
        out[k + "_floor"] = MC.error_summary(np.concatenate([i["de"] for i in acc[k + "_floor"]]))
        out[k + "_by_resample_kind"] = {
            name: MC.error_summary(np.concatenate([i["de"] for i in by_kind[k][kk]]))
            for kk, name in ((1, "ray_hit"), (2, "rim"), (3, "thin_sheet"))}
    out["normalisation_on_vertex_scans"] = {
        key: MC.error_summary(np.concatenate([i["de"] for i in items]))
        for key, items in norm.items() if items}
    out["cost_cpu_seconds_median"] = {k: float(np.median(v)) for k, v in cost.items() if v}
    if cost["register_cpu"]:
        out["cost_cpu_seconds_median"]["colour_share_of_registration"] = float(np.median(
            (np.array(cost["read_colour_cpu"]) + np.array(cost["stage_cpu"]))
            / np.array(cost["register_cpu"])))
    return out


def _kept(reg, v, f):
    """Cleanup's kept_vertex_ids (register() does not return them; cleanup is
    deterministic, so run it again: the same cleaned mesh)."""
    from stages.registration.cleanup import CleanupParams, cleanup

    cl = cleanup(v, f, CleanupParams())
    assert np.array_equal(cl.faces, reg.cleaned_faces)
    return cl.kept_vertex_ids


def space_part(train, test, seed, n_components=5):
    ref = load_reference()
    reg = regions_from_reference(ref)
    V = ref.n_vertices
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, 2**31, train + test)
    cols = np.stack([np.clip(MC.linear_to_srgb(A.albedo_linear(A.draw_traits(
        A.colour_rng(int(s)))))[:V], 0, 1) for s in seeds])
    out = {}
    for space in MC.SPACES:
        X = MC.to_space(cols, space)
        model = pca.fit_model(X[:train], np.asarray(reg.names), reg.vertex_ids, reg.weights,
                              ref.faces, n_components=n_components)
        de, de_mean = [], []
        mean = MC.from_space(model.mean_face(), space)
        for x, c in zip(X[train:], cols[train:]):
            rec = MC.from_space(pca.reconstruct(model, pca.project(model, x)), space)
            de.append(MC.delta_e(rec, c))
            de_mean.append(MC.delta_e(mean, c))
        out[space] = dict(generalisation=MC.error_summary(np.concatenate(de)),
                          mean_colour=MC.error_summary(np.concatenate(de_mean)))
        print(f"space {space}: held-out median dE {out[space]['generalisation']['median']:.2f} "
              f"p95 {out[space]['generalisation']['p95']:.2f} (mean colour "
              f"{out[space]['mean_colour']['median']:.2f})", flush=True)
    return dict(train=train, test=test, n_components=n_components, spaces=out)


def model_part(n, profile, seed, workdir, n_test=10, n_components=5):
    """The colour model from registered, coloured scans (vertex PLYs): the build's own
    reduction (``pipeline.modelbuild._colour.reduce_colour``, CIELAB, missing colour
    filled) on n - n_test scans; held-out generalisation = median ΔE between the model's
    fit to a held-out scan's coloured vertices (``project_partial``) and the true albedo
    on all its vertices, beside the mean colour's (DESIGN.md §4)."""
    from pipeline.modelbuild._colour import ArrayColours, ColourModelParams, reduce_colour

    ref = load_reference()
    reg_ = regions_from_reference(ref)
    data_synth.write_database(os.path.join(workdir, "model"), n, seed=seed + 1, profile=profile,
                              progress=False, colour="vertex")
    man = __import__("pandas").read_csv(os.path.join(workdir, "model", "manifest.csv"))
    cols, valid, truth = [], [], []
    for _, row in man.iterrows():
        path = os.path.join(workdir, "model", row.file)
        v, f = read_mesh(path)
        try:
            reg = register(v, f, ref)
        except ScanError:
            continue
        src = read_colour(path)
        c, b, m = RC.map_back(reg.valid, reg.triangle, reg.barycentric, reg.cleaned_faces,
                              _kept(reg, v, f), v, f, match=False)
        res = RC.colour(reg.valid, c, b, m, reg.kind, vertex_colours=src.colours)
        cols.append(res.colour)
        valid.append(res.valid)
        truth.append(np.load(os.path.join(workdir, "model", row.truth))["reference_colour"])
    cols, valid, truth = np.stack(cols), np.stack(valid), np.stack(truth)
    k = len(cols) - n_test
    out = dict(n_scans=len(cols), train=k, test=n_test, components=n_components)
    for space in ("lab", "linear"):
        params = ColourModelParams(space=space, components=n_components)
        res = reduce_colour(ArrayColours(cols[:k], valid[:k], space), list(range(k)), reg_,
                            ref.faces, params)
        model = res["model"]
        mean = MC.from_space(model.mean_face(), space)
        de, dm = [], []
        for x, ok, t in zip(MC.to_space(cols[k:], space), valid[k:], truth[k:]):
            rec = MC.from_space(pca.reconstruct(model, pca.project_partial(model, x, ok, 1.0)),
                                space)
            de.append(MC.delta_e(rec, t))
            dm.append(MC.delta_e(mean, t))
        out[space] = dict(generalisation=MC.error_summary(np.concatenate(de)),
                          mean_colour=MC.error_summary(np.concatenate(dm)))
        print(f"model {space}: held-out median dE {out[space]['generalisation']['median']:.2f}"
              f" (mean colour {out[space]['mean_colour']['median']:.2f})", flush=True)
    return out


def _du(path):
    total = 0
    for dirpath, _, files in os.walk(path):
        total += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files)
    return total


def build_part(n, profile, seed, workdir, scheduler="synchronous"):
    """Cost in a real build (``pipeline.build.build``, synchronous, model on): n per-vertex
    + n textured scans; per scan the colour task's seconds against the four registration
    stages' (the stage attrs' ``seconds``, wall), and the store's bytes of the colour
    groups (scans/*/colour + colour_model/) against the rest."""
    import shutil

    import zarr

    from pipeline.build import build
    from pipeline.catalog import load_catalog

    folder = os.path.join(workdir, "build")
    scans = os.path.join(folder, "scans")
    os.makedirs(scans)
    for kind, s in (("vertex", seed + 2), ("texture", seed + 3)):
        d = os.path.join(workdir, "b_" + kind)
        data_synth.write_database(d, n, seed=s, profile=profile, progress=False, colour=kind)
        for f in os.listdir(os.path.join(d, "scans")):
            shutil.copy(os.path.join(d, "scans", f), scans)
    store = os.path.join(folder, "s.zarr")
    cat = os.path.join(folder, "catalog.yaml")
    sched = ("{kind: synchronous}" if scheduler == "synchronous"
             else f"{{kind: {scheduler}, workers: 2}}")
    with open(cat, "w") as fh:
        fh.write(f"database: {{scans: '{scans}'}}\nstore: '{store}'\nscheduler: {sched}\n")
    res = build(load_catalog(cat), echo=lambda m: None, progress=False, no_report=True)
    root = zarr.open_group(store, mode="r")
    share = {"vertex": [], "texture": []}
    apart = {"vertex": [], "texture": []}        # the colour task in another process than cleanup
    for sid in res.ok:
        a = root[f"scans/{sid}"]
        attrs = {st: a[st].attrs.asdict() for st in a.group_keys()}
        secs = {st: v.get("seconds", np.nan) for st, v in attrs.items()}
        if "colour" not in secs:
            continue
        kind = attrs["colour"].get("source")
        reg = sum(secs[s] for s in ("cleanup", "landmarks", "warp", "resample"))
        share.setdefault(kind, []).append(secs["colour"] / reg)
        apart.setdefault(kind, []).append(attrs["colour"].get("pid") != attrs["cleanup"].get("pid"))
    scan_colour = sum(_du(os.path.join(store, "scans", sid, "colour")) for sid in res.ok)
    scans_all = sum(_du(os.path.join(store, "scans", sid)) for sid in res.ok)
    cmodel, smodel = _du(os.path.join(store, "colour_model")), _du(os.path.join(store, "model"))
    colour_bytes = scan_colour + cmodel
    total = _du(store)
    return dict(
        n_scans=len(res.ok), failed=res.failed, partial=res.partial,
        colour_model_scans=(res.model or {}).get("colour", {}).get("n_used"),
        scheduler=scheduler,
        colour_seconds_share_of_registration={
            k: dict(median=float(np.median(v)), max=float(np.max(v)), n=len(v),
                    in_another_process_than_cleanup=int(np.sum(apart[k])),
                    max_same_process=float(np.max(np.asarray(v)[~np.asarray(apart[k])]))
                    if not np.all(apart[k]) else None)
            for k, v in share.items() if v},
        store_bytes=total, colour_bytes=colour_bytes,
        store_growth=colour_bytes / max(total - colour_bytes, 1),
        per_scan_growth=scan_colour / max(scans_all - scan_colour, 1),
        colour_model_bytes=cmodel, shape_model_bytes=smodel)


def _train_store(n, profile, seed, cache):
    """The store of a real build (``pipeline.build.build``, catalog defaults, colour stage
    on, synchronous) of ``n`` synthetic scans with per-vertex colours (database ``seed``);
    cached in ``cache``/colour-train-<n>-<seed> (a ``.complete`` stamp)."""
    from pipeline.build import build
    from pipeline.catalog import load_catalog

    folder = os.path.join(cache, f"colour-train-{profile}-{n}-{seed}")
    store = os.path.join(folder, "store.zarr")
    if os.path.exists(os.path.join(folder, ".complete")):
        return store
    os.makedirs(folder, exist_ok=True)
    db = os.path.join(folder, "train")
    if not os.path.exists(os.path.join(db, "manifest.csv")):
        data_synth.write_database(db, n, seed=seed, profile=profile, progress=False,
                                  colour="vertex")
    cat = os.path.join(folder, "catalog.yaml")
    with open(cat, "w") as fh:
        fh.write(f"database: {{scans: '{db}/scans'}}\nstore: '{store}'\n"
                 "scheduler: {kind: synchronous}\n")
    res = build(load_catalog(cat), echo=lambda m: None, progress=False, no_report=True)
    if not (res.model or {}).get("colour", {}).get("n_used"):
        raise SystemExit(f"the training build made no colour model: {res.model}")
    open(os.path.join(folder, ".complete"), "w").close()
    return store


def _held_out(cache, profile, n, seed, colour):
    folder = os.path.join(cache, f"colour-test-{profile}-{colour}-{n}-{seed}")
    if not os.path.exists(os.path.join(folder, "manifest.csv")):
        data_synth.write_database(folder, n, seed=seed, profile=profile, progress=False,
                                  colour=colour)
    man = __import__("pandas").read_csv(os.path.join(folder, "manifest.csv"))
    return [(os.path.join(folder, r.file), os.path.join(folder, r.truth))
            for _, r in man.iterrows()]


def run_fit_colour(scan, store, work):
    """``mfm fit SCAN --model STORE --out WORK/<stem>_fit`` in this process (the CLI's own
    command: registration, shape fit, colour fit); its coloured reconstruction's vertex
    colours (V, 3) sRGB in [0, 1] (``reconstruction_colour.ply``) and params.json."""
    from pipeline.cmd_fit import command

    stem = os.path.splitext(os.path.basename(scan))[0]
    out = os.path.join(work, stem + "_fit")
    command.main([scan, "--model", store, "--out", out], standalone_mode=False)
    with open(os.path.join(out, "params.json")) as fh:
        doc = json.load(fh)
    return read_colour(os.path.join(out, "reconstruction_colour.ply")).colours, doc


def run_repair_colour(scan, store, work):
    """``mfm repair SCAN --model STORE --out WORK/<stem>.ply`` in this process; the colours
    of ``<stem>_colour.ply`` (V, 3) sRGB in [0, 1] and ``<stem>.json``."""
    from pipeline.cmd_repair import command

    stem = os.path.splitext(os.path.basename(scan))[0]
    out = os.path.join(work, stem + ".ply")
    command.main([scan, "--model", store, "--out", out], standalone_mode=False)
    with open(os.path.join(work, stem + ".json")) as fh:
        doc = json.load(fh)
    return read_colour(os.path.join(work, stem + "_colour.ply")).colours, doc


def fitrep_part(n_train, n_fit, n_repair, seed, cache):
    """``mfm fit`` / ``mfm repair`` colour on held-out scans (issue 27 bars): a colour model
    from a build of ``n_train`` coloured realistic scans; ``n_fit`` held-out full realistic
    scans (half per-vertex PLY, half textured OBJ) through the real ``mfm fit``, ``n_repair``
    held-out partial scans (``data_synth`` profiles partial / half / lower / upper, 70-80%
    of the face cut away) through the real ``mfm repair``. Output vertex i is reference
    vertex i, so the figure is ΔE (CIEDE2000, sRGB) of the output's vertex colours against
    ``reference_colour``: median over all vertices (fit) or over the part the scan does
    not measure (``~measured``, repair), divided by the same median of the colour model's
    mean colour; per scan and the median of the per-scan ratios (bars: fit <= 0.5,
    repair <= 0.8)."""
    import zarr

    from pipeline.modelbuild._colour import load_colour_model
    from stages.errors import MfmError

    store = _train_store(n_train, "realistic", seed + 10, cache)
    model, space = load_colour_model(zarr.open_group(store, mode="r"))
    mean = MC.from_space(model.mean_face(), space)
    work = tempfile.mkdtemp(dir=cache)
    jobs = []
    half = n_fit // 2
    for i, (colour, n) in enumerate((("vertex", n_fit - half), ("texture", half))):
        jobs += [("fit", "realistic", colour, s, t)        # other identities per kind
                 for s, t in _held_out(cache, "realistic", n, seed + 20 + i, colour)]
    from data_synth.defects import CUT_REGIONS as profiles
    per = -(-n_repair // len(profiles))
    for i, prof in enumerate(profiles):
        jobs += [("repair", prof, "vertex", s, t)
                 for s, t in _held_out(cache, prof, per, seed + 30 + i, "vertex")]
    rows = {"fit": [], "repair": []}
    for kind, prof, colour, scan, tpath in jobs:
        t = np.load(tpath)
        tc, measured = t["reference_colour"], np.asarray(t["measured"], bool)
        row = dict(scan=os.path.basename(scan), profile=prof, colour=colour)
        t0 = time.process_time()
        try:
            col, doc = (run_fit_colour if kind == "fit" else run_repair_colour)(scan, store,
                                                                                 work)
        except (MfmError, FileNotFoundError) as exc:
            row["error"] = f"{type(exc).__name__}: {exc}"
            rows[kind].append(row)
            print(f"{kind} {row['scan']}: {row['error']}", flush=True)
            continue
        row["cpu_s"] = time.process_time() - t0
        part = np.ones(len(tc), bool) if kind == "fit" else ~measured
        de = MC.delta_e(col[part], tc[part])
        dm = MC.delta_e(mean[part], tc[part])
        row.update(n_vertices=int(part.sum()), measured_share=float(measured.mean()),
                   colour_measured_share=doc.get("colour", {}).get("measured_share"),
                   de_median=float(np.median(de)), mean_colour_de_median=float(np.median(dm)),
                   de_p95=float(np.percentile(de, 95)))
        row["ratio"] = row["de_median"] / max(row["mean_colour_de_median"], 1e-9)
        if kind == "repair":
            kept = MC.delta_e(col[measured], tc[measured])
            row["measured_part_de_median"] = float(np.median(kept)) if len(kept) else None
        elif (~measured).any():                 # fit: beside it, the part the scan lacks
            row["unmeasured_ratio"] = float(np.median(MC.delta_e(col[~measured],
                                                                 tc[~measured]))
                                            / max(np.median(dm[~measured[part]]), 1e-9))
        rows[kind].append(row)
        print(f"{kind} {prof:9s} {colour:7s} {row['scan']}: dE {row['de_median']:.2f} vs mean "
              f"{row['mean_colour_de_median']:.2f} -> ratio {row['ratio']:.3f} "
              f"({row['cpu_s']:.1f} s)", flush=True)
    out = dict(train=n_train, space=space, components=int(model.n_components),
               bars={"fit": 0.5, "repair": 0.8})
    for kind, rr in rows.items():
        ok = [r for r in rr if "ratio" in r]
        out[kind] = dict(
            n=len(rr), n_failed=len(rr) - len(ok),
            median_ratio=float(np.median([r["ratio"] for r in ok])) if ok else None,
            max_ratio=float(np.max([r["ratio"] for r in ok])) if ok else None,
            median_de=float(np.median([r["de_median"] for r in ok])) if ok else None,
            median_mean_colour_de=float(np.median([r["mean_colour_de_median"] for r in ok]))
            if ok else None,
            median_unmeasured_ratio=float(np.median([r["unmeasured_ratio"] for r in ok]))
            if ok and all("unmeasured_ratio" in r for r in ok) else None,
            scans=rr)
        if ok:
            out[kind]["met"] = bool(out[kind]["median_ratio"] <= out["bars"][kind])
            print(f"{kind}: median ratio {out[kind]['median_ratio']:.3f} (max "
                  f"{out[kind]['max_ratio']:.3f}) over {len(ok)}/{len(rr)} scans, bar "
                  f"{out['bars'][kind]}", flush=True)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--profile", default="realistic")
    ap.add_argument("--seed", type=int, default=2700)
    ap.add_argument("--train", type=int, default=200)
    ap.add_argument("--test", type=int, default=50)
    ap.add_argument("--model-n", type=int, default=0,
                    help="also register this many coloured scans for the colour model's "
                         "held-out figure (10 held out)")
    ap.add_argument("--build-n", type=int, default=0,
                    help="also a real build of this many per-vertex + textured scans: the "
                         "colour task's share of the registration time, the store's growth")
    ap.add_argument("--build-scheduler", default="synchronous",
                    choices=("synchronous", "distributed"),
                    help="--build-n's scheduler (distributed: a local cluster of 2 workers; "
                         "results under build_distributed)")
    ap.add_argument("--fitrep", type=int, nargs=3, metavar=("TRAIN", "FIT", "REPAIR"),
                    default=None, help="also mfm fit / mfm repair colour on held-out scans: "
                    "a colour model of TRAIN coloured scans, FIT full and REPAIR partial "
                    "held-out scans (e.g. 40 10 12)")
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "mfm-bench-colour"),
                    help="cache of --fitrep's training store and held-out scans")
    ap.add_argument("--skip-stage", action="store_true")
    ap.add_argument("--skip-space", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        if not a.skip_stage:
            res["stage"] = stage_part(a.n, a.profile, a.seed, tmp)
        if a.model_n:
            res["model_from_registered_scans"] = model_part(a.model_n, a.profile, a.seed, tmp)
        if a.build_n:
            key = "build" if a.build_scheduler == "synchronous" else f"build_{a.build_scheduler}"
            res[key] = build_part(a.build_n, a.profile, a.seed, tmp, a.build_scheduler)
            print(json.dumps(res[key], indent=1), flush=True)
        if a.fitrep:
            os.makedirs(a.cache, exist_ok=True)
            res["fit_repair"] = fitrep_part(*a.fitrep, a.seed, a.cache)
    if not a.skip_space:
        res["colour_space"] = space_part(a.train, a.test, a.seed)
    if a.out and os.path.exists(a.out):           # a partial run updates its own parts
        with open(a.out) as fh:
            res = {**json.load(fh), **res}
    text = json.dumps(res, indent=1)
    print(text)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
