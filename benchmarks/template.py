"""Benchmark of an own template (issue 14, item 4; not a test). Prints a table and JSON.

    OMP_NUM_THREADS=1 python benchmarks/template.py [--n 20] [--seed 0] [--vertices 4000]
                                                    [--method decimate|isotropic|permute] [--db DB] [--json OUT]

The own template: the built-in reference remeshed to ~``--vertices`` vertices
(``--method decimate``: PyMeshLab quadric edge collapse, boundaries kept;
``isotropic``: explicit isotropic remeshing; ``permute``: not remeshed, a control of
what the vertex order alone changes — the landmark stage's random samples), its vertices put in a random order, its
landmarks given as positions (the built-in landmark positions, ``.csv``), prepared by
``mfm reference`` (:func:`pipeline.cmd_reference.prepare`). The same ``--n``
realistic synthetic scans are registered (``stages.registration.register.register``, default
parameters) to the built-in and to the own template; the landmark figures (error of
the 68 found landmarks against the synthetic truth, mm: inner-51 median and p95, per
group) are printed side by side with their ratio. The bar: the own template's
figures within 10% of the built-in's.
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


def own_template(folder, n_vertices=4000, seed=0, method="decimate"):
    """Write ``folder/own.ply`` (the built-in reference remeshed to ~n_vertices, vertices
    in a random order) and ``folder/own.csv`` (the built-in landmark positions).
    ``method``: ``decimate`` (quadric edge collapse, boundaries kept), ``isotropic``
    (explicit isotropic remeshing at the edge length that gives ~n_vertices) or
    ``permute`` (no remeshing: the built-in mesh, only in another vertex order).

    Returns (mesh path, landmarks path, permutation (V,) int: new vertex i = decimated
    vertex perm[i])."""
    import pymeshlab

    from pipeline.annotations import write_annotation_csv
    from pipeline.io import write_ply
    from pipeline.reference import builtin_reference

    ref = builtin_reference()
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(ref.vertices, np.float64),
                               np.asarray(ref.faces, np.int32)))
    if method == "decimate":
        # a closed manifold's F ≈ 2V; this open face with eye/mouth holes: F ≈ 1.93 V
        ms.meshing_decimation_quadric_edge_collapse(
            targetfacenum=int(round(n_vertices * len(ref.faces) / len(ref.vertices))),
            preserveboundary=True, boundaryweight=2.0, preservenormal=True,
            preservetopology=True, optimalplacement=True, planarquadric=True, qualitythr=0.5)
    elif method == "isotropic":
        # equilateral triangles of edge e: ~2 / (sqrt(3) e^2) vertices per mm^2
        X, F = np.asarray(ref.vertices), np.asarray(ref.faces)
        area = np.linalg.norm(np.cross(X[F[:, 1]] - X[F[:, 0]], X[F[:, 2]] - X[F[:, 0]]),
                              axis=1).sum() / 2
        e = float(np.sqrt(2 * area / (np.sqrt(3) * n_vertices)))
        ms.meshing_isotropic_explicit_remeshing(
            iterations=6, targetlen=pymeshlab.PureValue(e), featuredeg=30,
            checksurfdist=True, maxsurfdist=pymeshlab.PureValue(0.2))
    elif method != "permute":
        raise ValueError(f"method must be decimate, isotropic or permute, not {method!r}")
    m = ms.current_mesh()
    v, f = m.vertex_matrix(), m.face_matrix().astype(np.int64)
    perm = np.random.default_rng(seed).permutation(len(v))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(v))
    os.makedirs(folder, exist_ok=True)
    mesh, lms = os.path.join(folder, "own.ply"), os.path.join(folder, "own.csv")
    write_ply(mesh, v[perm], inv[f], comment="built-in reference, decimated and permuted")
    write_annotation_csv(lms, ref.landmark_points, ref.landmark_names)
    return mesh, lms, perm


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=20, help="realistic scans (default 20)")
    ap.add_argument("--seed", type=int, default=0, help="database seed (default 0)")
    ap.add_argument("--vertices", type=int, default=4000, help="own template size (default 4000)")
    ap.add_argument("--method", choices=["decimate", "isotropic", "permute"], default="decimate",
                    help="remeshing of the own template (default: quadric decimation; permute: "
                         "the built-in mesh in another vertex order, a control)")
    ap.add_argument("--db", default="/tmp/mfm-bench-template/db", help="synthetic database")
    ap.add_argument("--json", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)

    from pipeline.cmd_reference import prepare
    from pipeline.io import read_mesh
    from pipeline.reference import builtin_reference
    from stages.template import calibrate as C
    from stages.errors import ScanError
    from stages.registration.register import register

    if len(glob.glob(os.path.join(args.db, "scans", "*.ply"))) < args.n:
        from data_synth import write_database
        write_database(args.db, args.n, seed=args.seed, profile="realistic", progress=True,
                       workers=2)
    ids = sorted(os.path.splitext(os.path.basename(p))[0]
                 for p in glob.glob(os.path.join(args.db, "scans", "*.ply")))[:args.n]
    folder = os.path.join(os.path.dirname(args.db), "template")
    mesh, lms, _ = own_template(folder, args.vertices, method=args.method)
    t0 = time.perf_counter()
    own, prov, _ = prepare(mesh, lms, os.path.join(folder, "own.npz"), force=True)
    t_prep = time.perf_counter() - t0
    refs = {"builtin": builtin_reference(), "own": own}
    err = {k: [] for k in refs}
    cov = {k: [] for k in refs}
    secs = {k: 0.0 for k in refs}
    failed = {k: [] for k in refs}
    for sid in ids:
        v, f = read_mesh(os.path.join(args.db, "scans", f"{sid}.ply"))
        truth = np.load(os.path.join(args.db, "truth", f"{sid}.npz"))["landmarks"]
        for k, ref in refs.items():
            t = time.perf_counter()
            try:
                reg = register(v, f, ref)
            except ScanError as exc:
                failed[k].append(f"{sid}: {exc}")
                err[k].append(np.full(68, np.nan))
                continue
            finally:
                secs[k] += time.perf_counter() - t
            err[k].append(np.linalg.norm(reg.landmarks - truth, axis=1))
            cov[k].append(float(np.mean(reg.valid)))
    summary = {}
    for k in refs:
        e = np.stack(err[k])
        g = C.group_errors(e)
        summary[k] = dict(inner51_median=g["inner51"],
                          inner51_p95=float(np.nanpercentile(e[:, 17:], 95)),
                          **{n: g[n] for n in C.GROUPS},
                          coverage=float(np.mean(cov[k])) if cov[k] else float("nan"),
                          seconds_per_scan=secs[k] / len(ids), failed=failed[k])
    keys = ["inner51_median", "inner51_p95"] + list(C.GROUPS)
    print(f"{len(ids)} realistic scans (seed {args.seed}); own template ({args.method}) "
          f"{prov['n_vertices']} vertices, {prov['n_faces']} triangles, landmarks "
          f"{prov['landmark_offset_max_mm']:.2f} mm max off its surface, prepared in {t_prep:.1f} s")
    print(f"{'landmark error (mm)':22s}" + "".join(f"{h:>15s}" for h in keys + ["coverage", "s/scan"]))
    for k in refs:
        s = summary[k]
        print(f"{k:22s}" + "".join(f"{s[h]:15.3f}" for h in keys + ["coverage", "seconds_per_scan"]))
    ratio = {h: summary["own"][h] / summary["builtin"][h] for h in keys}
    print(f"{'own / builtin':22s}" + "".join(f"{ratio[h]:15.3f}" for h in keys))
    worst = max(ratio[h] for h in ("inner51_median", "inner51_p95"))
    print(f"bar (own within 10% of builtin on inner-51 median and p95): worst ratio "
          f"{worst:.3f} -> {'met' if worst <= 1.10 else 'NOT met'}; failed: builtin "
          f"{len(failed['builtin'])}, own {len(failed['own'])}")
    doc = dict(n=len(ids), seed=args.seed, method=args.method, template=prov, figures=summary, ratio=ratio,
               bar_met=bool(worst <= 1.10))
    print(json.dumps(doc, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
