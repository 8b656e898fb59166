"""Benchmark of landmark calibration (issue 14; not a test). Prints a table and JSON.

    OMP_NUM_THREADS=1 python benchmarks/calibrate.py [--n 50] [--calibrate 10] [--seed 0]
                                                     [--store STORE --db DB] [--json OUT]
                                                     [--own-scheme] [--profile beyond]

A simulated annotation convention: every truth landmark moved along the true face
surface by a fixed offset of 1–4 mm (the same place on every face: the offset is
drawn once on the reference surface, then carried to each face through its exact
correspondence). ``mfm calibrate``'s functions learn it from the first
``--calibrate`` scans (their registrations + the shifted annotations) and are
tested on the others, two ways:

- ``via registration``: the calibrated surface points taken on the test scan's
  registered face (what ``mfm calibrate`` reports leave-one-out);
- ``landmark stage``: the landmark stage re-run on the test scan with the
  calibrated reference (what ``mfm register --reference REF.npz`` gives).

The bar (issue 14): after calibration, the inner-51 median against the shifted
truth within 0.15 mm of the landmark stage's figure against the unshifted truth.
Registrations come from a built store (``--store`` with the synthetic database
``--db`` it was built from) or are computed here (``stages.registration.register``), cached in
``/tmp/mfm-bench-calibrate`` by stage versions.

``--own-scheme``: the user's own point set (issue 29 item 2). 22 named points of a lab's
scheme unlike the 68 (brow points, eye corners and lids, alar points, subnasale, lip
and chin points, placed between and beside the Multi-PIE points and then on the
surface: :func:`own_scheme`), true on every face through its exact correspondence
(the truth npz's reference vertices). ``mfm calibrate``'s functions calibrate them
and the 68-point convention on the same first ``--calibrate`` scans; the figure is
the leave-one-out error over those scans (what ``mfm calibrate`` prints) and the
error on the held-out scans, 22 points against the 68's. The bar: the 22 points'
leave-one-out median within 0.2 mm of the 68-point calibration's (not worse by more
than 0.2 mm than either its 68 or its inner 51; ``gap_loo_median*_mm`` in the JSON).
"""
import argparse
import glob
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

import numpy as np  # noqa: E402

from pipeline.reference import load_reference  # noqa: E402
from stages.template import calibrate as C  # noqa: E402
from stages.template.reference import surface_points, with_surface_landmarks  # noqa: E402


def convention(reference, seed, lo=1.0, hi=4.0):
    """(tri, bary) of every landmark moved lo..hi mm along the reference surface."""
    rng = np.random.default_rng(seed)
    p = reference.landmark_points
    n = reference.normals[reference.landmarks]
    u = rng.normal(size=p.shape)
    u -= (u * n).sum(1, keepdims=True) * n
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    q = p + rng.uniform(lo, hi, size=(len(p), 1)) * u
    tri, bary, _ = C.closest_surface_points(reference.vertices, reference.faces, q)
    return tri, bary


#: the lab scheme of --own-scheme: name -> (Multi-PIE points averaged, offset (x, y) mm)
OWN_SCHEME = {
    "brow_r_inner": ((21,), (-2.0, 5.0)), "brow_r_mid": ((19,), (0.0, 6.0)),
    "brow_r_outer": ((17,), (3.0, 4.0)), "brow_l_inner": ((22,), (2.0, 5.0)),
    "brow_l_mid": ((24,), (0.0, 6.0)), "brow_l_outer": ((26,), (-3.0, 4.0)),
    "exocanthion_r": ((36,), (-3.0, 0.0)), "endocanthion_r": ((39,), (2.0, 0.0)),
    "exocanthion_l": ((45,), (3.0, 0.0)), "endocanthion_l": ((42,), (-2.0, 0.0)),
    "lid_upper_r": ((37, 38), (0.0, 2.0)), "lid_lower_r": ((40, 41), (0.0, -2.5)),
    "lid_upper_l": ((43, 44), (0.0, 2.0)), "lid_lower_l": ((46, 47), (0.0, -2.5)),
    "alare_r": ((31,), (-4.0, 1.0)), "alare_l": ((35,), (4.0, 1.0)),
    "subnasale": ((33,), (0.0, -3.0)), "labrale_sup": ((51, 62), (0.0, 0.0)),
    "labrale_inf": ((57, 66), (0.0, 0.0)), "cheilion_r": ((48,), (-2.0, 0.0)),
    "cheilion_l": ((54,), (2.0, 0.0)), "pogonion": ((8, 57), (0.0, -3.0)),
}


def own_scheme(reference):
    """(names, tri, bary) of the 22 points of :data:`OWN_SCHEME` on the reference
    surface (each: the mean of its Multi-PIE points moved by its (x, y) offset in the
    frontal plane, then the closest surface point)."""
    p = reference.landmark_points
    names = list(OWN_SCHEME)
    q = np.stack([p[list(ix)].mean(0) + np.array([dx, dy, 0.0])
                  for ix, (dx, dy) in OWN_SCHEME.values()])
    q[:, 2] += 10.0           # from in front of the face, so the closest point is its front
    tri, bary, _ = C.closest_surface_points(reference.vertices, reference.faces, q)
    return names, tri, bary


def _calibrated_errors(ref, regs, train, test, truth_of, min_scans=1):
    """Leave-one-out errors on ``train`` (S, L) and held-out errors on ``test`` of the
    points ``truth_of[sid]`` (L, 3), calibrated on ``train``; and the calibrated places
    (tri, bary)."""
    carried = [C.carry_to_reference(regs[s][0], regs[s][1], ref.faces, truth_of[s])
               for s in train]
    T = np.stack([c[0] for c in carried])
    B = np.stack([c[1] for c in carried])
    tri, bary, _, _ = C.calibrate_landmarks(ref.vertices, ref.faces, T, B, min_scans=min_scans)
    loo = C.leave_one_out(ref.vertices, ref.faces, T, B, np.stack([regs[s][0] for s in train]))
    e_loo = _err(loo, np.stack([truth_of[s] for s in train]))
    e_test = np.stack([_err(surface_points(regs[s][0], ref.faces, tri, bary), truth_of[s])
                       for s in test]) if test else np.zeros((0, len(tri)))
    return e_loo, e_test, tri, bary


def _stats(e):
    e = np.asarray(e, float)
    e = e[np.isfinite(e)]
    return dict(median=float(np.median(e)), p95=float(np.percentile(e, 95)),
                max=float(e.max()), n=int(e.size))


def own_scheme_main(args, ref, ids, regs):
    """The --own-scheme figures (module docstring); returns the JSON document."""
    names, tri_o, bary_o = own_scheme(ref)
    tri_c, bary_c = convention(ref, args.convention_seed)
    own, conv = {}, {}
    for sid in ids:
        d = np.load(os.path.join(args.db, "truth", f"{sid}.npz"))
        own[sid] = surface_points(d["reference_vertices"], ref.faces, tri_o, bary_o)
        conv[sid] = surface_points(d["reference_vertices"], ref.faces, tri_c, bary_c)
    train, test = ids[:args.calibrate], ids[args.calibrate:]
    lo68, te68, _, _ = _calibrated_errors(ref, regs, train, test, conv)
    loo, teo, tri, bary = _calibrated_errors(ref, regs, train, test, own)
    found = _err(surface_points(ref.vertices, ref.faces, tri, bary),
                 surface_points(ref.vertices, ref.faces, tri_o, bary_o))
    near68 = np.min(np.linalg.norm(surface_points(ref.vertices, ref.faces, tri_o, bary_o)[:, None]
                                   - ref.landmark_points[None], axis=2), axis=1)
    doc = dict(n_calibrate=len(train), n_test=len(test), seed=args.seed,
               convention_seed=args.convention_seed, n_points=len(names),
               own_points_nearest_multipie_mm=_stats(near68),
               own_calibrated_from_true_places_mm=_stats(found),
               loo={"68 (convention)": _stats(lo68), "68 inner51": _stats(lo68[:, 17:]),
                    "own 22": _stats(loo)},
               held_out={"68 (convention)": _stats(te68), "68 inner51": _stats(te68[:, 17:]),
                         "own 22": _stats(teo)} if test else None,
               per_point_loo_median_mm={n: float(np.nanmedian(loo[:, j]))
                                        for j, n in enumerate(names)})
    gap = doc["loo"]["own 22"]["median"] - doc["loo"]["68 (convention)"]["median"]
    gap51 = doc["loo"]["own 22"]["median"] - doc["loo"]["68 inner51"]["median"]
    doc["gap_loo_median_mm"] = float(gap)
    doc["gap_loo_median_vs_inner51_mm"] = float(gap51)
    doc["bar"] = ("own-point leave-one-out median within 0.2 mm of the 68-point calibration's "
                  "(not worse by more than 0.2 mm: against all 68 and against the inner 51)")
    doc["bar_met"] = bool(gap <= 0.2 and gap51 <= 0.2)
    print(f"own scheme: {len(names)} points ({doc['own_points_nearest_multipie_mm']['median']:.1f}"
          f" mm median from the nearest Multi-PIE point); calibrated on {len(train)} scans, "
          f"{len(test)} held out")
    print(f"{'':22s}{'LOO median':>12s}{'LOO p95':>10s}{'held-out median':>17s}{'held-out p95':>14s}")
    for k in ("68 (convention)", "68 inner51", "own 22"):
        a, b = doc["loo"][k], (doc["held_out"] or {}).get(k, dict(median=np.nan, p95=np.nan))
        print(f"{k:22s}{a['median']:12.2f}{a['p95']:10.2f}{b['median']:17.2f}{b['p95']:14.2f}")
    print(f"own minus 68, leave-one-out median: {gap:+.3f} mm (all 68), {gap51:+.3f} mm "
          f"(inner 51); bar: not worse by more than 0.2 mm -> "
          f"{'met' if doc['bar_met'] else 'NOT met'}")
    for n, v in doc["per_point_loo_median_mm"].items():
        print(f"  {n:16s}{v:6.2f}")
    return doc


def _registrations(args, ids, reference):
    """{scan_id: (registered, valid, landmarks)} from the store or computed (cached)."""
    out = {}
    if args.store:
        import zarr
        root = zarr.open_group(args.store, mode="r")
        for sid in ids:
            g = root["scans"].get(sid)
            if g is None or "resample" not in g:
                continue
            out[sid] = (g["resample/registered"][...], g["resample/valid"][...],
                        g["landmarks/landmarks"][...])
        return out
    from pipeline.io import read_mesh
    from stages.registration import cleanup as CL, landmarks as LM, resample as RS, warp as WP
    from stages.errors import ScanError
    from stages.registration.register import register

    key = "-".join(str(m.VERSION) for m in (CL, LM, WP, RS))
    cache = os.path.join("/tmp/mfm-bench-calibrate", key)
    os.makedirs(cache, exist_ok=True)
    for sid in ids:
        f = os.path.join(cache, f"{sid}.npz")
        if not os.path.exists(f):
            v, fc = read_mesh(os.path.join(args.db, "scans", f"{sid}.ply"))
            try:
                reg = register(v, fc, reference)
            except ScanError:
                continue
            np.savez(f, registered=reg.registered, valid=reg.valid, landmarks=reg.landmarks)
        d = np.load(f)
        out[sid] = (d["registered"], d["valid"], d["landmarks"])
    return out


def _stage_landmarks(args, sid, reference):
    """The landmark stage on one scan (cleanup first) with ``reference``."""
    from pipeline.io import read_mesh
    from stages.registration.cleanup import cleanup
    from stages.registration.landmarks import find_landmarks

    v, f = read_mesh(os.path.join(args.db, "scans", f"{sid}.ply"))
    cl = cleanup(v, f)
    return find_landmarks(cl.vertices, cl.faces, reference).landmarks


def _err(a, b):
    return np.linalg.norm(np.asarray(a, float) - np.asarray(b, float), axis=-1)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=50, help="realistic scans in all (default 50)")
    ap.add_argument("--calibrate", type=int, default=10, help="scans to calibrate on (default 10)")
    ap.add_argument("--seed", type=int, default=0, help="database seed (default 0)")
    ap.add_argument("--convention-seed", type=int, default=7)
    ap.add_argument("--db", default="/tmp/mfm-bench-calibrate/db", help="synthetic database")
    ap.add_argument("--store", default=None, help="reuse the registrations of a built store")
    ap.add_argument("--json", default=None, help="also write the JSON here")
    ap.add_argument("--profile", default="realistic",
                    help="mfm synth profile of the database (default realistic; beyond: faces "
                         "outside the ICT model's span, issue 29 item 4)")
    ap.add_argument("--own-scheme", action="store_true",
                    help="the user's own 22-point scheme against the 68 (issue 29 item 2)")
    args = ap.parse_args(argv)

    ref = load_reference()
    if not glob.glob(os.path.join(args.db, "scans", "*.ply")):
        from data_synth import write_database
        write_database(args.db, args.n, seed=args.seed, profile=args.profile, progress=True,
                       workers=2)
    ids = sorted(os.path.splitext(os.path.basename(p))[0]
                 for p in glob.glob(os.path.join(args.db, "scans", "*.ply")))[:args.n]
    t0 = time.perf_counter()
    regs = _registrations(args, ids, ref)
    failed = [s for s in ids if s not in regs]
    ids = [s for s in ids if s in regs]
    if args.own_scheme:
        doc = own_scheme_main(args, ref, ids, regs)
        doc["seconds"] = time.perf_counter() - t0
        print(json.dumps({k: v for k, v in doc.items() if k != "per_point_loo_median_mm"},
                         indent=1))
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(doc, fh, indent=1)
        return
    tri_c, bary_c = convention(ref, args.convention_seed)
    truth, shifted = {}, {}
    for sid in ids:
        d = np.load(os.path.join(args.db, "truth", f"{sid}.npz"))
        truth[sid] = d["landmarks"]
        shifted[sid] = surface_points(d["reference_vertices"], ref.faces, tri_c, bary_c)
    offset = _err(surface_points(ref.vertices, ref.faces, tri_c, bary_c), ref.landmark_points)
    train, test = ids[:args.calibrate], ids[args.calibrate:]

    carried = [C.carry_to_reference(regs[s][0], regs[s][1], ref.faces, shifted[s]) for s in train]
    T = np.stack([c[0] for c in carried])
    B = np.stack([c[1] for c in carried])
    tri, bary, count, spread = C.calibrate_landmarks(ref.vertices, ref.faces, T, B)
    keep = tri >= 0          # a landmark no calibration scan gave keeps its builtin place
    if not keep.all():
        raise SystemExit(f"landmarks {np.flatnonzero(~keep).tolist()} have no calibration data")
    cal_ref = with_surface_landmarks(ref, tri, bary)
    moved = _err(cal_ref.landmark_points, surface_points(ref.vertices, ref.faces, tri_c, bary_c))

    rows = {}
    rows["builtin vs unshifted truth"] = np.stack([_err(regs[s][2], truth[s]) for s in test])
    rows["builtin vs shifted truth (raw)"] = np.stack([_err(regs[s][2], shifted[s]) for s in test])
    rows["calibrated, via registration"] = np.stack(
        [_err(surface_points(regs[s][0], ref.faces, cal_ref.landmark_triangles,
                             cal_ref.landmark_barycentric), shifted[s]) for s in test])
    t1 = time.perf_counter()
    rows["calibrated, landmark stage"] = np.stack(
        [_err(_stage_landmarks(args, s, cal_ref), shifted[s]) for s in test])
    t_stage = (time.perf_counter() - t1) / max(1, len(test))

    summary = {}
    print(f"{len(train)} calibration scans, {len(test)} test scans; convention offset "
          f"{offset.min():.2f}-{offset.max():.2f} mm (median {np.median(offset):.2f}); "
          f"calibrated landmarks {np.median(moved):.2f} mm (median) from the convention's places "
          "on the reference")
    head = ["inner51 median", "inner51 p95"] + list(C.GROUPS)
    print(f"{'':34s}" + "".join(f"{h:>16s}" for h in head))
    for name, e in rows.items():
        g = C.group_errors(e)
        inner = e[:, 17:]
        per_scan = np.nanmedian(inner, axis=1)
        vals = dict(inner51_median=g["inner51"], inner51_p95=float(np.nanpercentile(inner, 95)),
                    **{k: g[k] for k in C.GROUPS})
        summary[name] = dict(vals, worst_scan_inner51_median=float(per_scan.max()),
                             scans_over_3mm=int((per_scan > 3.0).sum()),
                             worst_scan=test[int(per_scan.argmax())])
        print(f"{name:34s}" + "".join(f"{v:16.2f}" for v in vals.values())
              + f"   worst scan {per_scan.max():.2f} mm, {int((per_scan > 3.0).sum())} above 3 mm")
    gap = summary["calibrated, landmark stage"]["inner51_median"] - \
        summary["builtin vs unshifted truth"]["inner51_median"]
    print(f"landmark stage after calibration minus before (unshifted): {gap:+.3f} mm "
          f"(bar: within 0.15 mm); {t_stage:.2f} s per test scan; {time.perf_counter() - t0:.0f} s")
    doc = dict(profile=args.profile, n_calibrate=len(train), n_test=len(test), seed=args.seed,
               failed_registrations=failed, convention_seed=args.convention_seed,
               offset_mm=dict(min=float(offset.min()), median=float(np.median(offset)),
                              max=float(offset.max())),
               calibrated_from_convention_median_mm=float(np.median(moved)),
               figures=summary, gap_inner51_median_mm=float(gap))
    print(json.dumps(doc, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
