"""Do two versions of the code build the same store? (the check of a refactor that must
change nothing: every array of every scan stage and of the model, byte for byte).

    python benchmarks/store_identity.py --baseline DIR_A --current DIR_B \
        [--realistic 50 --hard 20] [--work /tmp/store_identity] [--json OUT.json]

DIR_A and DIR_B are checkouts of mfm (e.g. ``git worktree add /tmp/a 421da7d``). Writes a
database of ``--realistic`` realistic and ``--hard`` hard synthetic scans (seeds 11 and 12),
builds it with each checkout (``mfm build`` run with that checkout first on the path, the
catalog of the checkout, 2 workers), compares the two stores with
``tools/compare_stores.py`` (zarr only, no mfm code) and writes a JSON summary
(default ``benchmarks/results/store_identity.json``).
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _run(args, env=None):
    t0 = time.perf_counter()
    r = subprocess.run(args, capture_output=True, text=True, env=env)
    if r.returncode not in (0, 1):
        sys.exit(f"{' '.join(args[:3])}...: exit {r.returncode}\n{r.stderr[-2000:]}")
    return r, time.perf_counter() - t0


def _mfm(checkout, *args):
    env = dict(os.environ, PYTHONPATH=os.path.abspath(checkout))
    return _run([sys.executable, "-c", "from pipeline.cli import main; main()", *args], env)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", required=True, help="checkout of the code before")
    ap.add_argument("--current", required=True, help="checkout of the code after")
    ap.add_argument("--realistic", type=int, default=50)
    ap.add_argument("--hard", type=int, default=20)
    ap.add_argument("--work", default="/tmp/mfm_store_identity")
    ap.add_argument("--json", default=os.path.join(HERE, "results", "store_identity.json"))
    a = ap.parse_args(argv)
    os.makedirs(a.work, exist_ok=True)
    scans = os.path.join(a.work, "mix", "scans")
    if not os.path.isdir(scans):
        os.makedirs(scans)
        for profile, n, seed in (("realistic", a.realistic, 11), ("hard", a.hard, 12)):
            out = os.path.join(a.work, profile)
            _mfm(a.current, "synth", out, "--n", str(n), "--seed", str(seed), "--profile", profile)
            for f in sorted(os.listdir(os.path.join(out, "scans"))):
                shutil.copy(os.path.join(out, "scans", f), os.path.join(scans, f"{profile[0]}_{f}"))
    result = dict(realistic=a.realistic, hard=a.hard, builds={})
    for name, checkout in (("baseline", a.baseline), ("current", a.current)):
        store = os.path.join(a.work, f"{name}.zarr")
        shutil.rmtree(store, ignore_errors=True)
        r, secs = _mfm(checkout, "build", os.path.join(checkout, "catalog.yaml"), "--scans",
                       os.path.join(scans, "*.ply"), "--store", store, "--workers", "2", "-q")
        result["builds"][name] = dict(checkout=os.path.abspath(checkout), seconds=round(secs, 1),
                                      summary=r.stdout.strip().splitlines()[-1])
        print(f"{name}: {result['builds'][name]['summary']}")
    r, _ = _run([sys.executable, os.path.join(HERE, "..", "tools", "compare_stores.py"),
                 os.path.join(a.work, "baseline.zarr"), os.path.join(a.work, "current.zarr")])
    lines = r.stdout.strip().splitlines()
    result.update(identical=r.returncode == 0, compare=lines[-1] if lines else "",
                  differences=lines[:-1][:50])
    print(result["compare"])
    os.makedirs(os.path.dirname(a.json), exist_ok=True)
    with open(a.json, "w") as fh:
        json.dump(result, fh, indent=1)
    return 0 if result["identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
