"""Cost of one scan's registration against the scan's size (issue 15 item 6, not a test).

    python benchmarks/scale.py [--seeds 0 1 2] [--levels 0 1 2 3] [--real-levels 1 2 3 4]
                               [--points 36500 1560000] [--repeat 3] [--profile]
                               [--baseline /work/baseline] [--current DIR]
                               [--baseline-levels 0 1 2]
                               [--baseline-seeds 0] [--read] [--out results.json]

Test scans are data_synth 'realistic' scans (~35,000 vertices) and, with
``--real-levels``, the Lee Perry-Smith head scan (GLB, 1 unit = 50 mm; its face
half, 5,455 vertices),
each subdivided ``level`` times (trimesh midpoint subdivision: 4x the vertices per
level, the same surface, so the synthetic truth's landmarks stay valid), and, with
``--points N ...``, *natively dense* realistic scans (``native<seed>``): the
'realistic' profile with ``target_points=N`` (its own is 36,500: 35.6k vertices),
noise, holes, spikes and fragments at full density, the same face, pose and truth
landmarks as the seed's 35k scan but another realization of the defects (a
subdivided mesh is too regular to be the honest test). ``--levels`` with no value
skips the subdivided synthetic scans. Every
(scan, level, code) runs in a fresh subprocess that only loads the mesh and
registers it as the pipeline does (cleanup -> landmarks -> warp -> resample, and
for a working-copy scan the move onto the full-resolution scan), so its peak RSS
(``VmHWM``, the mesh arrays and the imports included) is the registration's. ``--baseline DIR`` runs the same
with ``PYTHONPATH=DIR`` (e.g. the checkout of b7a67be, before the working copy);
``--current DIR`` runs the "current" code from another folder the same way.

Per run (one JSON line, ``--out`` collects them): vertices, seconds and CPU
seconds per stage (``onto_scan`` included in ``resample``), total, peak RSS (MB),
landmark error against the truth (mean over the 68 landmarks, mm; synthetic
scans) and the landmarks' mean distance to those the same code finds on the
same scan at its smallest level or size run (``lm_vs_level0_mm``; the real scan has no
truth). Then a table per code, kind of scan and level: medians over the scans
(seconds per stage, wall and CPU totals with their ratios to the smallest
level, "x L0"; "med cpu": the median over the scans of each scan's median CPU over
its repeats, and its ratio), the mean landmark error and distance to the smallest level. On
a shared machine the CPU seconds are the fairer figure; ``--repeat N`` runs N
children per scan, in N rounds over all the scans (a load that comes and goes
weighs on every size alike), and keeps the one with the least CPU (``cpu_runs_s``
lists all, in round order). The child imports
trimesh before timing, as the pipeline has (it reads the scans with it).

Reading the scan file is not in the stages' figures (the child loads the arrays
from an .npz). ``--read`` also writes each mesh as a binary PLY (``write_ply``)
and has the child read it with ``pipeline.io.read_mesh`` before the stages,
timed apart (``read_s``, ``read_cpu_s``; ``total_with_read_cpu_s`` adds it; the
stages still run on the .npz arrays, so their figures do not change): the
cost a user pays per read (``mfm build`` reads a working-copy scan twice, for
the cleanup and for the move onto the full-resolution scan).
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time

# run as a script, this folder comes first on sys.path: keep its scripts from shadowing
# installed modules (benchmarks/build_bench.py was named pipeline.py and shadowed ``pipeline``)
_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]

import numpy as np  # noqa: E402

ROOT = os.path.dirname(_here)
GLB = os.path.join(ROOT, "tests", "data", "lee-perry-smith", "LeePerrySmith.glb")
STAGES = ("cleanup", "landmarks", "warp", "resample")


def make_native(seeds, points, folder):
    """Write ``native<seed>_P<N>.npz``: the 'realistic' scan of each seed made
    directly at ~N vertices (``target_points=N``); made here, in the parent, once
    (1.5M vertices: ~17 s and ~1.3 GB), not in the measured child."""
    import dataclasses

    from data_synth.database import PROFILES, make_scan

    out = []
    for s in seeds:
        for n in points:
            path = os.path.join(folder, f"native{s}_P{n}.npz")
            if not os.path.exists(path):
                sc = make_scan(s, dataclasses.replace(PROFILES["realistic"], target_points=int(n)))
                np.savez(path, vertices=sc.vertices, faces=sc.faces,
                         truth=sc.truth["landmarks"])
                del sc
            out.append((f"native{s}", int(n), path))
    return out


def make_meshes(seeds, levels, real_levels, folder):
    """Write ``<name>_L<level>.npz`` (vertices, faces, truth landmarks or empty)."""
    import trimesh

    from data_synth.database import make_scan
    from pipeline.io import read_mesh

    sources = [(f"synth{s}", lambda s=s: make_scan(s, "realistic"), levels)
               for s in seeds] if levels else []
    if real_levels:
        sources.append(("lps", None, real_levels))
    out = []
    for name, make, levels in sources:
        if make is None:
            # the face half of the closed head (faces in front of the 40th percentile
            # of z): a closed head has no view direction, the method registers face scans
            v, f = read_mesh(GLB, units=50.0)
            f = f[v[f].mean(axis=1)[:, 2] > np.percentile(v[:, 2], 40)]
            used = np.unique(f)
            remap = np.full(len(v), -1)
            remap[used] = np.arange(len(used))
            v, f = v[used], remap[f]
            truth = np.zeros((0, 3))
        else:
            sc = make()
            v, f, truth = sc.vertices, sc.faces, sc.truth["landmarks"]
        for level in range(max(levels) + 1):
            path = os.path.join(folder, f"{name}_L{level}.npz")
            if level in levels:
                if not os.path.exists(path):
                    np.savez(path, vertices=v, faces=f, truth=truth)
                out.append((name, level, path))
            if level < max(levels):
                v, f = trimesh.remesh.subdivide(v, f)
    return out


def _peak_rss_mb():
    """Peak RSS of this process image, MB (``VmHWM``: unlike ``ru_maxrss`` it is
    not inherited across exec from the parent that made the meshes)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _ply_of(path):
    """The mesh of ``path`` (.npz) as a binary PLY beside it (written once), and a
    tetrahedron's PLY (the reader's warm-up)."""
    from pipeline.io import write_ply

    ply = path[:-len(".npz")] + ".ply"
    tiny = os.path.join(os.path.dirname(path), "tetrahedron.ply")
    if not os.path.exists(tiny):
        write_ply(tiny, np.eye(4, 3), np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]]))
    if not os.path.exists(ply):
        d = np.load(path)
        write_ply(ply + ".tmp", d["vertices"], d["faces"])
        os.replace(ply + ".tmp", ply)
    return ply, tiny


def register_one(path, read=False):
    """Register the mesh in ``path`` as the pipeline does; a dict of figures.
    With ``read``, the mesh's PLY is also read with ``read_mesh``, timed apart."""
    from pipeline.reference import load_reference
    from stages.registration.cleanup import cleanup
    from stages.registration.landmarks import find_landmarks
    from stages.registration.resample import resample
    from stages.registration.warp import warp

    import trimesh.triangles  # noqa: F401  (loaded in the pipeline by read_mesh)

    read_s = read_cpu = None
    if read:                              # timed apart; the stages run on the .npz arrays
        from pipeline.io import read_mesh
        ply, tiny = _ply_of(path)
        read_mesh(tiny)                   # the reader's lazy imports: once per process, not per scan
        t0, c0 = time.perf_counter(), time.process_time()
        rv, rf = read_mesh(ply)
        read_s, read_cpu = time.perf_counter() - t0, time.process_time() - c0
        n_read = (len(rv), len(rf))
        del rv, rf
    d = np.load(path)
    v, f, truth = d["vertices"], d["faces"], d["truth"]
    if read:
        assert n_read == (len(v), len(f)), (n_read, len(v), len(f))
    ref = load_reference()
    wall, cpu = {}, {}
    clock = [time.perf_counter(), time.process_time()]

    def lap(stage):
        now = [time.perf_counter(), time.process_time()]
        wall[stage], cpu[stage] = now[0] - clock[0], now[1] - clock[1]
        clock[:] = now

    rss0 = _peak_rss_mb()
    clock[:] = [time.perf_counter(), time.process_time()]
    cl = cleanup(v, f)
    lap("cleanup")
    lm = find_landmarks(cl.vertices, cl.faces, ref)
    lap("landmarks")
    wr = warp(cl.vertices, lm.landmarks, ref.landmark_points, confidence=lm.confidence)
    lap("warp")
    rs = resample(wr.vertices, cl.faces, cl.vertices, ref, fill=wr.to_scan)
    on_scan = onto_cpu = None
    if getattr(cl, "scan_to_work", None) is not None:
        from stages.registration.workcopy import onto_scan
        c0 = time.process_time()
        on = onto_scan(rs.registered, rs.valid, cl.faces, rs.triangle, v, f, cl.scan_to_work)
        onto_cpu = round(time.process_time() - c0, 3)
        on_scan = float(on.on_scan.sum() / max(rs.valid.sum(), 1))
    lap("resample")
    q = np.asarray(lm.landmarks)
    return dict(vertices=int(len(v)), working_vertices=int(len(cl.vertices)),
                seconds={k: round(x, 3) for k, x in wall.items()},
                cpu_seconds={k: round(x, 3) for k, x in cpu.items()},
                total_s=round(sum(wall.values()), 3), total_cpu_s=round(sum(cpu.values()), 3),
                peak_rss_mb=round(_peak_rss_mb(), 1),
                rss_before_mb=round(rss0, 1),
                coverage=round(float(np.mean(rs.valid)), 4), on_scan=on_scan,
                onto_scan_cpu_s=onto_cpu,
                **({} if read_s is None else dict(
                    read_s=round(read_s, 3), read_cpu_s=round(read_cpu, 3),
                    total_with_read_cpu_s=round(sum(cpu.values()) + read_cpu, 3))),
                lm_error_mm=(round(float(np.linalg.norm(q - truth, axis=1).mean()), 4)
                             if len(truth) else None),
                landmarks=q.tolist())


def run_child(path, code, profile=False, repeat=1, read=False):
    """The figures of one fresh child registering ``path``; with ``repeat`` > 1,
    of the run with the least CPU among ``repeat`` children (on a shared machine
    the others' load only adds)."""
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    if code != ROOT:
        env["PYTHONPATH"] = code
    runs = []
    for _ in range(max(1, repeat)):
        p = subprocess.run([sys.executable, os.path.abspath(__file__), "--one", path] +
                           (["--profile"] if profile else []) + (["--read"] if read else []),
                           env=env, capture_output=True, text=True, cwd="/tmp")
        if p.returncode:
            return dict(error=p.stderr.strip().splitlines()[-1] if p.stderr.strip() else "failed")
        if profile:
            print(p.stderr, file=sys.stderr, flush=True)
        runs.append(json.loads(p.stdout.strip().splitlines()[-1]))
    best = min(runs, key=lambda r: r["total_cpu_s"])
    if len(runs) > 1:
        best["cpu_runs_s"] = [r["total_cpu_s"] for r in runs]
    return best


def _size(r):
    """A row's size key: the subdivision level, or a native scan's target_points."""
    return r["target_points"] if r.get("target_points") is not None else r["level"]


def table(rows):
    lines = [f"{'code':9} {'scans':6} {'size':>7} {'vertices':>9} {'work':>7} " +
             " ".join(f"{s:>9}" for s in STAGES) +
             f" {'total s':>8} {'x L0':>5} {'cpu s':>7} {'x L0':>5} {'med cpu':>7} {'x L0':>5}"
             f" {'RSS MB':>7} {'lm err':>7} {'vs L0':>6}"]
    for code, kind in sorted({(r["code"], r["scan"].rstrip("0123456789")) for r in rows}):
        base = cbase = mbase = None
        mine = [r for r in rows if r["code"] == code and r["scan"].rstrip("0123456789") == kind]
        for level in sorted({_size(r) for r in mine}):
            rs = [r for r in mine if _size(r) == level and "error" not in r]
            if not rs:
                continue
            med = lambda k: float(np.median([r[k] for r in rs]))      # noqa: E731
            tot, ctot = med("total_s"), med("total_cpu_s")
            # the median over the scans of each scan's median over its repeats
            mtot = float(np.median([np.median(r.get("cpu_runs_s", [r["total_cpu_s"]])) for r in rs]))
            base, cbase, mbase = (tot, ctot, mtot) if base is None else (base, cbase, mbase)
            errs = [r["lm_error_mm"] for r in rs if r["lm_error_mm"] is not None]
            vs0 = [r["lm_vs_level0_mm"] for r in rs if r.get("lm_vs_level0_mm") is not None]
            lines.append(
                f"{code:9} {kind:6} {level:>7} {int(med('vertices')):>9} {int(med('working_vertices')):>7} " +
                " ".join(f"{np.median([r['seconds'][s] for r in rs]):>9.2f}" for s in STAGES) +
                f" {tot:>8.2f} {(tot / base if base else float('nan')):>5.2f}"
                f" {ctot:>7.2f} {(ctot / cbase if cbase else float('nan')):>5.2f}"
                f" {mtot:>7.2f} {(mtot / mbase if mbase else float('nan')):>5.2f}"
                f" {med('peak_rss_mb'):>7.0f} "
                f"{(np.mean(errs) if errs else float('nan')):>7.3f} "
                f"{(np.mean(vs0) if vs0 else float('nan')):>6.3f}")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    ap.add_argument("--levels", type=int, nargs="*", default=[0, 1, 2, 3],
                    help="subdivision levels of the synthetic scans (none: no such scans)")
    ap.add_argument("--real-levels", type=int, nargs="*", default=[],
                    help="levels of the Lee Perry-Smith head scan's face half (5,455 "
                         "vertices; 1 = 22k, 4 = 1.4M)")
    ap.add_argument("--points", type=int, nargs="*", default=[],
                    help="natively dense realistic scans of ~N vertices per seed "
                         "(target_points; 36500 is the profile's own, 1560000 gives >= 1.5M)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="children per scan; the figures of the one with the least CPU")
    ap.add_argument("--profile", action="store_true",
                    help="cProfile each child; its top functions go to stderr")
    ap.add_argument("--baseline", help="code folder run with PYTHONPATH (before/after)")
    ap.add_argument("--current", help="code folder of the 'current' runs (default: this "
                    "checkout; e.g. a worktree of a commit, without others' uncommitted edits)")
    ap.add_argument("--baseline-levels", type=int, nargs="+", default=None)
    ap.add_argument("--baseline-seeds", type=int, nargs="+", default=None)
    ap.add_argument("--read", action="store_true",
                    help="also read each mesh from a binary PLY with read_mesh, timed apart "
                         "(read_cpu_s, total_with_read_cpu_s)")
    ap.add_argument("--cache", default="/tmp/mfm-scale-meshes")
    ap.add_argument("--out")
    a = ap.parse_args()
    if a.one:
        if a.profile:
            import cProfile
            import pstats
            prof = cProfile.Profile()
            r = prof.runcall(register_one, a.one, a.read)
            st = pstats.Stats(prof, stream=sys.stderr)
            st.sort_stats("cumulative").print_stats(40)
            st.sort_stats("tottime").print_stats(25)
        else:
            r = register_one(a.one, a.read)
        print(json.dumps(r))
        return
    os.makedirs(a.cache, exist_ok=True)
    meshes = [(name, level, None, path) for name, level, path in
              make_meshes(a.seeds, a.levels, a.real_levels, a.cache)]
    meshes += [(name, None, n, path) for name, n, path in make_native(a.seeds, a.points, a.cache)]
    codes = [("current", a.current or ROOT)] + ([("baseline", a.baseline)] if a.baseline else [])
    jobs = []
    for name, level, points, path in meshes:
        for code, folder in codes:
            if code == "baseline":
                if a.baseline_levels is not None and level is not None and \
                        level not in a.baseline_levels:
                    continue
                if a.baseline_seeds is not None and name.startswith(("synth", "native")) and \
                        int(name.lstrip("synthative")) not in a.baseline_seeds:
                    continue
            if a.read:
                _ply_of(path)                  # written here, not in the measured child
            jobs.append((name, level, points, path, code, folder))
    # ``--repeat`` rounds over all the scans (round-robin, not N runs of one scan
    # in a row): a load that comes and goes during the run weighs on every scan alike
    runs = [[] for _ in jobs]
    for _ in range(max(1, a.repeat)):
        for i, (name, level, points, path, code, folder) in enumerate(jobs):
            if runs[i] and "error" in runs[i][0]:
                continue
            runs[i].append(run_child(path, folder, a.profile, 1, a.read))
            print(f"{name} {level if points is None else points} {code}: "
                  f"{runs[i][-1].get('total_cpu_s', runs[i][-1].get('error'))}",
                  file=sys.stderr, flush=True)
    rows = []
    for (name, level, points, path, code, folder), rr in zip(jobs, runs):
        if "error" in rr[0]:
            r = dict(rr[0])
        else:
            r = dict(min(rr, key=lambda x: x["total_cpu_s"]))
            if len(rr) > 1:
                r["cpu_runs_s"] = [x["total_cpu_s"] for x in rr]
        r.update(scan=name, level=level, code=code)
        if points is not None:
            r["target_points"] = points
        if "error" not in r:
            l0 = next((x for x in rows if x["scan"] == name and x["code"] == code
                       and "landmarks" in x), None)          # its smallest level
            if l0 is not None:
                r["lm_vs_level0_mm"] = round(float(np.linalg.norm(
                    np.asarray(r["landmarks"]) - np.asarray(l0["landmarks"]), axis=1).mean()), 4)
        rows.append(r)
        print(json.dumps({k: x for k, x in r.items() if k != "landmarks"}), flush=True)
    print(table(rows))
    if a.out:
        with open(a.out, "w") as fh:
            json.dump([{k: x for k, x in r.items() if k != "landmarks"} for r in rows], fh, indent=1)


if __name__ == "__main__":
    main()
