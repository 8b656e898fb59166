"""No corrupted heap (issue 29 item 5).

A build's log once said ``malloc_consolidate(): unaligned fastbin chunk detected``
after the last task: PyMeshLab, first imported on a task thread, left its plugins'
Qt objects pointing at that thread's Qt data, which Qt freed when the thread ended;
their destructors at exit then wrote to the freed block (valgrind: ``Invalid read
... QThreadData::deref() ... inside a block of size 120 free'd``).
``stages.registration.cleanup._pymeshlab`` imports it on a thread that lives as long
as the process.

glibc's checking allocator (``libc_malloc_debug.so`` with ``MALLOC_CHECK_=3``, glibc
>= 2.34) makes the check deterministic: without the fix each of these aborted.
"""
import os
import re
import subprocess
import sys
import textwrap

import numpy as np

ALLOCATOR = re.compile(r"malloc|free\(\)|double free|corrupted", re.IGNORECASE)
DEBUG_MALLOC = next((p for p in ("/usr/lib/x86_64-linux-gnu/libc_malloc_debug.so.0",
                                 "/usr/lib/aarch64-linux-gnu/libc_malloc_debug.so.0",
                                 "/lib64/libc_malloc_debug.so.0")
                     if os.path.exists(p)), None)


def _env():
    env = dict(os.environ)
    if DEBUG_MALLOC:
        env["LD_PRELOAD"] = DEBUG_MALLOC      # glibc's heap checks on every free
        env["MALLOC_CHECK_"] = "3"
    env["PYTHONFAULTHANDLER"] = "1"
    return env


def _messy_scans(folder, n=2):
    """``n`` realistic synthetic scans, each with what a real scanner's export has and
    PyMeshLab's filters remove (duplicate vertices, unreferenced vertices, duplicate
    and null faces, a fin on shared edges): the scans whose cleanup loads PyMeshLab."""
    from data_synth.database import make_scan
    from pipeline.io import write_ply

    folder.mkdir()
    rng = np.random.default_rng(5)
    for i in range(n):
        s = make_scan(40 + i, "realistic")
        v, f = s.vertices, s.faces
        dup = rng.choice(len(v), 300, replace=False)
        v2 = np.r_[v, v[dup], v[:20] + 500.0]            # duplicates, unreferenced far points
        fin = np.c_[f[:100, 0], f[:100, 1], rng.integers(0, len(v), 100)]
        f2 = np.r_[f, f[:50], [[0, 0, 1]] * 5, fin]      # duplicate, null faces, fins
        write_ply(folder / f"messy{i}.ply", v2, f2)
    return folder


def _check_log(p):
    log = p.stdout + p.stderr
    assert not [ln for ln in log.splitlines() if ALLOCATOR.search(ln)], log[-3000:]
    assert p.returncode == 0, log[-3000:]          # an allocator abort exits 134
    return log


def test_pymeshlab_on_a_thread_that_ends_leaves_the_heap_intact(tmp_path):
    """Cleanup with PyMeshLab's filters on a thread that ends before the process (as a
    Dask worker's task thread does at shutdown); the process exits cleanly."""
    _messy_scans(tmp_path / "scans", n=1)
    code = textwrap.dedent(f"""
        import threading
        import numpy as np
        from pipeline.io import read_mesh
        from stages.registration import cleanup as cl
        v, f = read_mesh({str(tmp_path / 'scans' / 'messy0.ply')!r})
        out = []
        t = threading.Thread(target=lambda: out.append(cl.cleanup(v, f)))
        t.start(); t.join()
        r = out[0]
        print("removed", r.removed["duplicate_vertices"], r.removed["nonmanifold_edges"])
        print("keeper", any(th.name == "mfm-pymeshlab" for th in threading.enumerate()))
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300, env=_env(), cwd=tmp_path)
    log = _check_log(p)
    dup, fins = map(int, re.search(r"removed (\d+) (\d+)", log).groups())
    assert dup >= 300 and fins >= 1, log             # PyMeshLab's filters did run
    assert "keeper True" in log, log


def test_subprocess_build_log_has_no_allocator_message(tmp_path):
    """`mfm build` of a few scans whose cleanup needs PyMeshLab, in a subprocess, its
    tasks on a thread pool (threads that end before the process, as a Dask worker's
    task thread): no ``malloc`` / ``free()`` / ``double free`` / ``corrupted`` line in
    its log, exit status 0. (A local cluster's worker runs the same code on its task
    thread; the 5-build and 200-scan figures of the issue are measured by hand.)"""
    sdir = _messy_scans(tmp_path / "scans", n=2)
    cat = tmp_path / "catalog.yaml"
    cat.write_text(f"database: {{scans: '{sdir}/*.ply'}}\nstore: '{tmp_path / 's.zarr'}'\n"
                   "scheduler: {kind: threads, workers: 2}\n")
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", "build", str(cat), "--no-report"],
                       capture_output=True, text=True, timeout=900, env=_env(), cwd=tmp_path)
    log = _check_log(p)
    assert re.search(r"\b2 ok, 0 failed", p.stdout.strip().splitlines()[-1]), log[-3000:]
