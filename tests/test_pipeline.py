"""The build pipeline end to end on a few small synthetic scans with the real stages:
resume by fingerprints, incremental rebuilds, fault isolation, schedulers
(threads, distributed.LocalCluster, an external `dask scheduler`), S3 store, SIGKILL."""
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from data_synth import make_scan
from pipeline import stagetable
from pipeline import store as st
from pipeline.build import build
from pipeline.catalog import load_catalog
from pipeline.io import write_ply

STAGES = stagetable.names()          # cleanup, landmarks, warp, resample, colour
SEEDS = (0, 1, 2)                    # 'clean' scans that register with the default stages
# the real stages; the paper's ray cast (no non-rigid refinement) keeps the tests fast
STAGE_YAML = "stages: {resample: {method: paper}}\n"


def write_catalog(folder, scans, store, kind="threads", workers=2, extra=""):
    path = os.path.join(folder, f"catalog-{random.random():.9f}.yaml")
    with open(path, "w") as fh:
        fh.write(f"database: {{scans: '{scans}'}}\nstore: '{store}'\n"
                 f"scheduler: {{kind: '{kind}', workers: {workers}}}\n" + STAGE_YAML + extra)
    return path


def run(cat_path, **kw):
    return build(load_catalog(cat_path), echo=lambda m: None, progress=False, model=False,
                 no_report=True, **kw)


def store_bytes(url, scans=None):
    """(scan, stage, array) -> bytes of every committed array in the store."""
    root = st.open_store(url, mode="r")
    out = {}
    for sid in scans or st.list_scans(root):
        for s in STAGES:
            if st.stage_fingerprint(root, sid, s) is None:
                continue
            arrays, _ = st.read_stage(root, sid, s)
            out.update({(sid, s, k): (v.dtype.str, v.shape, v.tobytes())
                        for k, v in arrays.items()})
    return out


def n_done(res):
    return sum(res.executed.values())


@pytest.fixture(scope="module")
def db(tmp_path_factory):
    """Three good scans and a build of them (threads) that the other tests copy."""
    d = tmp_path_factory.mktemp("pipe")
    os.makedirs(d / "scans")
    meshes = {}
    for i in SEEDS:
        s = make_scan(i, "clean")
        meshes[f"face{i}"] = (s.vertices, s.faces)
        write_ply(d / "scans" / f"face{i}.ply", s.vertices, s.faces)
    cat = write_catalog(d, d / "scans" / "*.ply", d / "base.zarr")
    t0 = time.perf_counter()
    res = run(cat)
    seconds = time.perf_counter() - t0
    assert sorted(res.ok) == [f"face{i}" for i in SEEDS], res.failed
    assert res.executed == {s: len(SEEDS) for s in STAGES}
    return dict(dir=d, scans=d / "scans", store=str(d / "base.zarr"), meshes=meshes,
                seconds=seconds, bytes=store_bytes(str(d / "base.zarr")))


def copy_db(db, tmp_path, store=True, scans=False):
    sdir = db["scans"]
    if scans:
        sdir = tmp_path / "scans"
        shutil.copytree(db["scans"], sdir)
    url = str(tmp_path / "s.zarr")
    if store:
        shutil.copytree(db["store"], url)
    return sdir, url


def test_pipeline_equals_register(db):
    """The stage adapters give exactly what stages.registration.register.register gives."""
    from stages.registration.register import RegistrationParams, register
    from pipeline.io import read_mesh
    from pipeline.reference import load_reference

    from threadpoolctl import threadpool_limits

    v, f = read_mesh(db["scans"] / "face1.ply")
    with threadpool_limits(limits=1):      # as in the build: one BLAS thread
        reg = register(v, f, load_reference(), RegistrationParams.from_dict(
            {"resample": {"method": "paper"}}))
    root = st.open_store(db["store"], mode="r")
    r, _ = st.read_stage(root, "face1", "resample")
    lm, _ = st.read_stage(root, "face1", "landmarks")
    assert r["registered"].tobytes() == reg.registered.tobytes()
    assert np.array_equal(r["valid"], reg.valid) and np.array_equal(lm["landmarks"],
                                                                     reg.landmarks)


def test_noop_rebuild_and_parameter_changes(db, tmp_path):
    sdir, url = copy_db(db, tmp_path)
    cat = write_catalog(tmp_path, sdir / "*.ply", url)
    res = run(cat)
    assert n_done(res) == 0 and res.skipped == {s: 3 for s in STAGES}
    assert store_bytes(url) == db["bytes"]
    # a parameter of the last registration stage: it reruns, for every scan, and the
    # colour stage that reads it
    with open(cat, "w") as fh:
        fh.write(f"database: {{scans: '{sdir}/*.ply'}}\nstore: '{url}'\n"
                 "scheduler: {kind: threads, workers: 2}\n"
                 "stages: {resample: {method: paper, t_max: 8.0}}\n")
    res = run(cat)
    assert res.executed == {"resample": 3, "colour": 3}
    root = st.open_store(url, mode="r")
    assert st.stage_attrs(root, "face0", "resample")["params"]["t_max"] == 8.0
    # a parameter of the warp: warp and resample rerun, nothing before them
    with open(cat, "w") as fh:
        fh.write(f"database: {{scans: '{sdir}/*.ply'}}\nstore: '{url}'\n"
                 "scheduler: {kind: threads, workers: 2}\n"
                 "stages: {resample: {method: paper, t_max: 8.0}, warp: {lam: 0.5}}\n")
    res = run(cat)
    assert res.executed == {"warp": 3, "resample": 3, "colour": 3}
    assert sorted(res.ok) == ["face0", "face1", "face2"]


def test_added_removed_and_changed_scans(db, tmp_path):
    sdir, url = copy_db(db, tmp_path, scans=True)
    cat = write_catalog(tmp_path, sdir / "*.ply", url)
    v0, f0 = db["meshes"]["face0"]
    # added: face0 moved by 100 mm, a new file -> that scan only
    write_ply(sdir / "face3.ply", v0 + [100.0, -40.0, 25.0], f0)
    res = run(cat)
    assert res.executed == {s: 1 for s in STAGES}
    assert {r["scan"] for r in res.tasks.values() if r["status"] == "done"} == {"face3"}
    # removed: gone from the store, nothing recomputed
    os.remove(sdir / "face2.ply")
    res = run(cat)
    assert n_done(res) == 0 and res.removed == ["face2"]
    assert st.list_scans(st.open_store(url, mode="r")) == ["face0", "face1", "face3"]
    # changed in place (the same face turned by 20 degrees): that scan is redone
    v1, f1 = db["meshes"]["face1"]
    a = np.radians(20)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    write_ply(sdir / "face1.ply", v1 @ rot.T, f1)
    res = run(cat)
    assert res.executed == {s: 1 for s in STAGES}
    assert {r["scan"] for r in res.tasks.values() if r["status"] == "done"} == {"face1"}
    # same bytes, new mtime: nothing; new bytes, same geometry (a header comment):
    # the file is read again, but the cleaned mesh has the same content hash, so
    # nothing after cleanup reruns but colour (which reads the file's colours)
    data = (sdir / "face0.ply").read_bytes()
    time.sleep(0.01)
    (sdir / "face0.ply").write_bytes(data)
    assert n_done(run(cat)) == 0
    write_ply(sdir / "face0.ply", v0, f0, comment="re-exported")
    res = run(cat)
    assert res.executed == {"cleanup": 1, "colour": 1}
    assert store_bytes(url, ["face0"]) == {k: v for k, v in db["bytes"].items()
                                           if k[0] == "face0"}


def bad_database(db, folder):
    """face0 (good) plus an empty file, a truncated PLY, a NaN mesh, a sphere and a
    second file with face0's id."""
    import trimesh

    os.makedirs(folder)
    shutil.copy(db["scans"] / "face0.ply", folder / "face0.ply")
    (folder / "empty.ply").write_bytes(b"")
    data = (db["scans"] / "face1.ply").read_bytes()
    (folder / "truncated.ply").write_bytes(data[: len(data) // 2])
    v, f = db["meshes"]["face2"]
    v = v.copy()
    v[100] = np.nan
    write_ply(folder / "nan.ply", v, f)
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=90.0)
    write_ply(folder / "sphere.ply", sphere.vertices, sphere.faces)
    trimesh.Trimesh(*db["meshes"]["face1"], process=False).export(folder / "face0.stl")
    return {"empty": "empty", "truncated": "truncated", "nan": "nan", "sphere": "not_a_face"}


def test_bad_scans_are_isolated(db, tmp_path, monkeypatch, capsys):
    import json
    from pipeline.cli import main

    expect = bad_database(db, tmp_path / "bad")
    cat = write_catalog(tmp_path, tmp_path / "bad", tmp_path / "s.zarr")

    def mfm(*args):
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            main(list(args))
        out = capsys.readouterr()
        return e.value.code, out.out, out.err

    code, out, err = mfm("build", cat, "--no-report", "-q")
    assert code == 0, err
    # face0 is good: it finishes (ok, or flagged by the QC thresholds), the 5 others fail
    summary = out.strip().splitlines()[-1]
    assert summary.startswith(("1 ok, 5 failed, 0 flagged in ", "0 ok, 5 failed, 1 flagged in ")), summary
    code, out, _ = mfm("status", cat, "--json")
    rows = json.loads(out)
    by_id = {}
    for r in rows:
        by_id.setdefault(r["scan_id"], []).append(r)
    assert [r["status"] for r in by_id["face0"]] in (["ok", "failed"], ["flagged", "failed"])
    ok, dup = by_id["face0"]
    assert ok["path"].endswith("face0.ply") and ok["last_stage"] == "resample"
    assert dup["reason"] == "duplicate_id" and dup["path"].endswith("face0.stl")
    for sid, reason in expect.items():
        (r,) = by_id[sid]
        assert (r["status"], r["reason"]) == ("failed", reason), r
        assert r["message"]
    assert by_id["truncated"][0]["failed_stage"] == "read"
    root = st.open_store(tmp_path / "s.zarr", mode="r")
    assert "Traceback" in st.scan_failure(root, "nan")["traceback"]
    # --strict: exit 1; the rerun recomputes nothing (failures are cached by fingerprint)
    code, out, _ = mfm("build", cat, "--no-report", "--strict", "-q")
    assert code == 1 and out.strip().splitlines()[-1].split(" in ")[0] == summary.split(" in ")[0]
    # fix the bad file in place: only it is retried, and it now passes
    write_ply(tmp_path / "bad" / "nan.ply", *db["meshes"]["face2"])
    res = run(cat)
    assert res.executed == {s: 1 for s in STAGES} and "nan" in res.ok
    assert st.scan_failure(st.open_store(tmp_path / "s.zarr", mode="r"), "nan") is None


def test_local_cluster_two_workers(db, tmp_path):
    """Default-style scheduler: a real distributed.LocalCluster with 2 worker processes."""
    cat = write_catalog(tmp_path, db["scans"] / "face[01].ply", tmp_path / "s.zarr",
                        kind="distributed", workers=2)
    res = build(load_catalog(cat), echo=lambda m: None, progress=False, no_report=True)
    assert sorted(res.ok) == ["face0", "face1"] and res.executed == {s: 2 for s in STAGES}
    assert res.quality == {"done": 2}         # the QC signals computed by the workers
    got = store_bytes(str(tmp_path / "s.zarr"))
    assert got == {k: v for k, v in db["bytes"].items() if k[0] in ("face0", "face1")}
    root = st.open_store(tmp_path / "s.zarr", mode="r")
    pids = {st.stage_attrs(root, s, g)["pid"] for s in ("face0", "face1") for g in STAGES}
    assert os.getpid() not in pids          # the work ran in the worker processes
    # a rebuild with nothing to do is planned in the driver: no cluster is started
    said = []
    res = build(load_catalog(cat), echo=said.append, progress=False, model=False,
                no_report=True)
    assert n_done(res) == 0 and res.skipped == {s: 2 for s in STAGES}
    assert not any("Dask cluster" in m for m in said), said


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_external_dask_cluster(db, tmp_path, capsys):
    """`dask scheduler` + two `dask worker` processes; mfm build --scheduler tcp://..."""
    from distributed import Client
    from pipeline.cli import main

    dask = [sys.executable, "-m", "dask"]                   # the `dask` command
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = dict(os.environ, PYTHONPATH=os.path.dirname(os.path.dirname(__file__)))
    procs = [subprocess.Popen(dask + ["scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", ":0", "--no-show"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        for _ in range(2):
            procs.append(subprocess.Popen(dask + ["worker", addr, "--nthreads", "1",
                                           "--nworkers", "1", "--no-dashboard"], env=env,
                                          stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL))
        with Client(addr, timeout="60s") as c:
            c.wait_for_workers(2, timeout=60)
            worker_pids = set(c.run(os.getpid).values())
        sdir, url = copy_db(db, tmp_path)
        cat = os.path.join(tmp_path, "c.yaml")
        with open(cat, "w") as fh:
            fh.write(f"database: {{scans: '{sdir}/*.ply'}}\nstore: '{url}'\n"
                     "stages: {resample: {method: paper, t_max: 9.0}}\n")
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            main(["build", cat, "--scheduler", addr, "--no-report", "-q"])
        out = capsys.readouterr()
        assert e.value.code == 0, out.err
        assert out.out.strip().splitlines()[-1].startswith("3 ok, 0 failed")
        assert f"Dask cluster {addr}, 2 worker(s)" in out.err
        root = st.open_store(url, mode="r")
        for sid in ("face0", "face1", "face2"):
            a = st.stage_attrs(root, sid, "resample")
            assert a["params"]["t_max"] == 9.0 and a["pid"] in worker_pids
            assert st.stage_attrs(root, sid, "warp")["pid"] not in worker_pids  # not redone
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()


def test_s3_store(db, tmp_path, monkeypatch):
    """The store on an S3-compatible server (moto) through an s3:// URL."""
    import boto3
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    try:
        host, port = server.get_host_and_port()
        endpoint = f"http://{host}:{port}"
        for k, v in dict(AWS_ACCESS_KEY_ID="test", AWS_SECRET_ACCESS_KEY="test",
                         AWS_DEFAULT_REGION="us-east-1", AWS_ENDPOINT_URL=endpoint).items():
            monkeypatch.setenv(k, v)
        boto3.client("s3", endpoint_url=endpoint).create_bucket(Bucket="mfm")
        url = "s3://mfm/builds/test.zarr"
        cat = write_catalog(tmp_path, db["scans"] / "face2.ply", url)
        res = run(cat)
        assert res.ok == ["face2"] and res.executed == {s: 1 for s in STAGES}
        assert store_bytes(url) == {k: v for k, v in db["bytes"].items() if k[0] == "face2"}
        res = run(cat)
        assert n_done(res) == 0 and res.skipped == {s: 1 for s in STAGES}
        keys = boto3.client("s3", endpoint_url=endpoint).list_objects_v2(
            Bucket="mfm", Prefix="builds/test.zarr/scans/face2/resample/")
        assert any(o["Key"].endswith("zarr.json") for o in keys["Contents"])
    finally:
        server.stop()


def committed_pairs(url):
    root = st.open_store(url, mode="r")
    return {(sid, s) for sid in st.list_scans(root) for s in STAGES
            if st.stage_fingerprint(root, sid, s) is not None}


def test_sigkill_then_resume_is_bitwise_equal(db, tmp_path):
    url = str(tmp_path / "s.zarr")
    cat = write_catalog(tmp_path, db["scans"] / "*.ply", url, kind="synchronous")
    rng = random.Random()
    delay = rng.uniform(2.0, 2.0 + 0.8 * db["seconds"])
    p = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "build", cat, "--no-report",
                          "-q"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.perf_counter()
    while p.poll() is None and time.perf_counter() - t0 < delay:
        time.sleep(0.02)
    if p.poll() is None:
        p.send_signal(signal.SIGKILL)
    assert p.wait(30) in (-signal.SIGKILL, 0), p.stderr.read()
    p.stderr.close()
    before = committed_pairs(url) if os.path.isdir(url) else set()
    res = run(cat)
    redone = {(r["scan"], r["stage"]) for r in res.tasks.values() if r["status"] == "done"}
    everything = {(f"face{i}", s) for i in SEEDS for s in STAGES}
    assert redone == everything - before, f"killed after {delay:.2f} s"
    assert sorted(res.ok) == ["face0", "face1", "face2"]
    assert store_bytes(url) == db["bytes"]


def test_status_and_export(db, tmp_path, capsys):
    import json
    from pipeline.cli import main

    def mfm(*args):
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            main(list(args))
        return e.value.code, capsys.readouterr().out

    code, out = mfm("status", "--store", db["store"], "--json")
    rows = json.loads(out)
    assert code == 0 and [r["status"] for r in rows] == ["ok"] * 3
    assert all(r["seconds_resample"] > 0 and r["last_stage"] == "resample" for r in rows)
    code, out = mfm("status", "--store", db["store"])
    assert code == 0 and "3 ok, 0 flagged, 0 failed, 0 pending" in out
    code, _ = mfm("export", "--store", db["store"], "--what", "registered", "--out",
                  str(tmp_path / "ex"))
    assert code == 0 and sorted(os.listdir(tmp_path / "ex")) == [f"face{i}.npz" for i in SEEDS]
    d = np.load(tmp_path / "ex" / "face1.npz")
    assert set(d.files) == {"registered", "valid", "triangle", "barycentric", "landmarks",
                            "landmark_residual", "transforms", "rigid", "affine", "local",
                            "timings"}
    r, _ = st.read_stage(st.open_store(db["store"], mode="r"), "face1", "resample")
    assert d["registered"].tobytes() == r["registered"].tobytes()
    assert d["transforms"].shape == (70, 4, 4)


def test_build_synthesizes_a_missing_database(tmp_path, capsys):
    """`synthesize_if_missing`: no scans there -> data_synth writes them, then the build."""
    import json
    from pipeline.cli import main

    cat = tmp_path / "catalog.yaml"
    cat.write_text("database:\n  scans: data/scans/*.ply\n  synthesize_if_missing: "
                   "{out: data, n: 2, profile: clean, seed: 3}\nstore: store.zarr\n"
                   "scheduler: {kind: threads, workers: 2}\n" + STAGE_YAML)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["build", str(cat), "--no-report", "-q"])
    err = capsys.readouterr().err
    assert e.value.code == 0, err
    assert "writing 2 synthetic clean scans" in err
    files = sorted(os.listdir(tmp_path / "data" / "scans"))
    assert files == ["clean-3-0000.ply", "clean-3-0001.ply"]
    with pytest.raises(SystemExit):
        main(["status", str(cat), "--json"])
    rows = json.loads(capsys.readouterr().out)
    assert [r["scan_id"] for r in rows] == ["clean-3-0000", "clean-3-0001"]
    assert all(r["status"] in ("ok", "flagged", "failed") for r in rows)   # none pending
    assert all(r["reason"] for r in rows if r["status"] == "failed")


def test_status_of_a_store_is_what_it_was_built_from(db, tmp_path, monkeypatch):
    """`mfm status --store S` lists the scans S was built from (`--scans` of its own
    database), not the catalog of the current folder; a CATALOG argument still wins
    for what it names."""
    import json

    from click.testing import CliRunner
    from pipeline.cli import cli

    sdir, url = copy_db(db, tmp_path, scans=True)
    # a build of the store with --scans: its catalog names another database
    (tmp_path / "a").mkdir()
    cat_a = write_catalog(tmp_path / "a", tmp_path / "a" / "nothing" / "*.ply", url)
    res = build(load_catalog(cat_a, overrides=dict(scans=str(sdir / "*.ply"), store=url)),
                echo=lambda m: None, progress=False, model=False, no_report=True)
    assert sorted(res.ok) == ["face0", "face1", "face2"] and n_done(res) == 0
    # another folder whose catalog.yaml names a database of four other scans
    home = tmp_path / "home"
    os.makedirs(home / "db")
    for i in range(4):
        (home / "db" / f"other{i}.ply").write_bytes(b"")
    (home / "catalog.yaml").write_text("database: {scans: db/*.ply}\nstore: st.zarr\n")
    monkeypatch.chdir(home)

    def status(*args):
        r = CliRunner().invoke(cli, ["status", *args])
        assert r.exit_code == 0, r.output
        return r.output

    rows = json.loads(status("--store", url, "--json"))
    assert [(r["scan_id"], r["status"]) for r in rows] == [(f"face{i}", "ok") for i in SEEDS]
    assert "3 ok, 0 flagged, 0 failed, 0 pending" in status("--store", url)
    rows = json.loads(status("catalog.yaml", "--store", url, "--json"))
    assert [(r["scan_id"], r["status"]) for r in rows] == (
        [(f"face{i}", "ok") for i in SEEDS] + [(f"other{i}", "pending") for i in range(4)])
    # a scan the build was given but that is not in the store yet: pending
    root = st.open_store(url, mode="a")
    root.attrs["scans"] = list(root.attrs["scans"]) + ["face9"]
    rows = json.loads(status("--store", url, "--json"))
    assert [r["scan_id"] for r in rows if r["status"] == "pending"] == ["face9"]


def test_distributed_build_log_is_clean(db, tmp_path):
    """`mfm build` on a local cluster of 2 worker processes (the default scheduler)
    run as a user runs it: no Traceback and no ERROR line, whatever the order in
    which the cluster's processes stop."""
    import re

    sdir, url = copy_db(db, tmp_path)
    cat = tmp_path / "catalog.yaml"
    # the last stage with another parameter: three tasks on the cluster, then the model
    cat.write_text(f"database: {{scans: '{sdir}/*.ply'}}\nstore: '{url}'\n"
                   "scheduler: {kind: distributed, workers: 2}\n"
                   "stages: {resample: {method: paper, t_max: 9.0}}\n")
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", "build", str(cat), "--no-report"],
                       capture_output=True, text=True, timeout=900, cwd=tmp_path)
    log = p.stdout + p.stderr
    assert p.returncode == 0, log
    assert "local Dask cluster, 2 worker process(es)" in p.stderr
    assert " 0 failed" in p.stdout.strip().splitlines()[-1], log
    assert "Traceback" not in log and not re.search(r"\bERROR\b", log), log


def test_progress_lines_off_a_terminal_and_silent_when_disabled():
    """pipeline.scheduler.Progress (tqdm): off a TTY one plain line at the start, every
    10% and at the end; nothing when disabled."""
    import io

    from pipeline.scheduler import Progress

    out = io.StringIO()
    bar = Progress(57, label="mfm test", stream=out, unit="scan")
    for _ in range(57):
        bar.update()
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 1 + 57 // 5 + 1
    assert [ln.split()[2] for ln in lines] == [f"{i}/57" for i in range(0, 57, 5)] + ["57/57"]
    assert all(ln.startswith("mfm test: ") for ln in lines) and "(100%)" in lines[-1]
    out = io.StringIO()
    bar = Progress(5, stream=out, enabled=False)
    bar.update(5)
    bar.close()
    assert out.getvalue() == ""


def test_worker_log_filters_are_narrow():
    """The heartbeat failure is dropped only while its worker closes; distributed's two
    performance notes are dropped; any other record is kept."""
    import logging
    from types import SimpleNamespace

    from pipeline.workerlog import DropMessages, HeartbeatOnClose, NOISE

    def rec(name, msg):
        return logging.LogRecord(name, logging.ERROR, __file__, 1, msg, (), None)

    worker = SimpleNamespace(status=SimpleNamespace(name="running"))
    f = HeartbeatOnClose(worker)
    beat = rec("distributed.worker", "Failed to communicate with scheduler during heartbeat.")
    assert f.filter(beat)                      # a running worker: kept
    worker.status.name = "closing"
    assert not f.filter(beat) and f.filter(rec("distributed.worker", "Compute Failed"))
    core = DropMessages(NOISE["distributed.core"])
    assert not core.filter(rec("distributed.core", "Event loop was unresponsive in %s for %.2fs"))
    assert core.filter(rec("distributed.core", "Connection to %s has been closed."))


def test_a_build_fails_a_registration_in_the_wrong_place_with_its_reason(tmp_path):
    """The stage table's resample task runs the place check with the landmark stage's
    stored local maps (as `register` does): beyond-extreme-29-0000, whose landmarks land
    upside down on the forehead, is a failure named ``wrong_place`` in the store (or, if the
    landmark stage ever finds its face, a scan that registers)."""
    from data_synth.database import scan_seed

    sc = make_scan(scan_seed(29, 0), "beyond-extreme")
    os.makedirs(tmp_path / "scans")
    write_ply(tmp_path / "scans" / "upside.ply", sc.vertices, sc.faces)
    cat = write_catalog(tmp_path, tmp_path / "scans" / "*.ply", tmp_path / "s.zarr",
                        kind="synchronous", workers=1)
    run(cat)
    root = st.open_store(tmp_path / "s.zarr", mode="r")
    failure = st.scan_failure(root, "upside")
    if failure is None:        # registered: it must then be on the face
        arrays, _ = st.read_stage(root, "upside", "landmarks")
        err = np.linalg.norm(arrays["landmarks"] - sc.truth["landmarks"], axis=1)[17:]
        assert np.median(err) < 5.0
    else:
        assert (failure["stage"], failure["reason"]) == ("resample", "wrong_place"), failure
