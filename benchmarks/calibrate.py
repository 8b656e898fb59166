"""Benchmark of landmark calibration (issue 14; not a test). Prints a table and JSON.

    OMP_NUM_THREADS=1 python benchmarks/calibrate.py [--n 50] [--calibrate 10] [--seed 0]
                                                     [--store STORE --db DB] [--json OUT]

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
    args = ap.parse_args(argv)

    ref = load_reference()
    if not glob.glob(os.path.join(args.db, "scans", "*.ply")):
        from data_synth import write_database
        write_database(args.db, args.n, seed=args.seed, profile="realistic", progress=True,
                       workers=2)
    ids = sorted(os.path.splitext(os.path.basename(p))[0]
                 for p in glob.glob(os.path.join(args.db, "scans", "*.ply")))[:args.n]
    t0 = time.perf_counter()
    regs = _registrations(args, ids, ref)
    ids = [s for s in ids if s in regs]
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
        vals = dict(inner51_median=g["inner51"], inner51_p95=float(np.nanpercentile(inner, 95)),
                    **{k: g[k] for k in C.GROUPS})
        summary[name] = vals
        print(f"{name:34s}" + "".join(f"{v:16.2f}" for v in vals.values()))
    gap = summary["calibrated, landmark stage"]["inner51_median"] - \
        summary["builtin vs unshifted truth"]["inner51_median"]
    print(f"landmark stage after calibration minus before (unshifted): {gap:+.3f} mm "
          f"(bar: within 0.15 mm); {t_stage:.2f} s per test scan; {time.perf_counter() - t0:.0f} s")
    doc = dict(n_calibrate=len(train), n_test=len(test), seed=args.seed,
               convention_seed=args.convention_seed,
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
