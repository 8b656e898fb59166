"""The store's consolidated index (pipeline.store.load_index): it equals the per-scan
groups whatever was written since it was saved (dirty markers), survives a killed
build and a torn blob, and lets a no-op rebuild skip every step; touching one scan's
file reruns exactly that scan's tasks and the steps that depend on it.

The builds here use stand-in stage adapters (small arrays derived from the file's
bytes and the reference): what is tested is what is planned and rerun, not the
registration (tests/test_pipeline.py runs the real stages)."""
import dataclasses
import gzip
import json
import os
import time

import numpy as np
import pytest

from helpers import fake_adapters
from pipeline import build as B
from pipeline import stagetable as ST
from pipeline import store as st
from pipeline.catalog import load_catalog
from pipeline.io import write_ply
from pipeline.reference import load_reference
from pipeline.report import _html, _qc

N = 6


def _fill(root, sid, fp="a", seconds=1.0):
    for k, s in enumerate(("cleanup", "landmarks", "warp", "resample")):
        st.write_stage(root, sid, s, {"x": np.arange(3) + k}, {"seconds": seconds,
                                                               "output_hash": f"h{k}{fp}"},
                       f"{s}-{fp}")
    st.update_scan_attrs(root, sid, source=f"/db/{sid}.ply", flags=[])


def _truth(root):
    return st.rebuild_index(root).entries


def test_index_follows_the_scan_groups(tmp_path, monkeypatch):
    root = st.open_store(str(tmp_path / "s.zarr"), mode="w")
    for i in range(5):
        _fill(root, f"s{i}")
    assert len(st.dirty_scans(root)) == 5
    idx = st.load_index(root)                         # no blob yet: rebuilt and saved
    assert idx.rebuilt and idx.entries == _truth(root) and st.dirty_scans(root) == set()
    assert idx.fingerprint("s1", "warp") == "warp-a" and idx.stage("s1", "resample")["seconds"] == 1
    gen = idx.generation

    # a saved index and no marker: not one scan group is read
    def no_reads(*a):
        raise AssertionError("read a scan group")
    with monkeypatch.context() as m:
        m.setattr(st, "scan_entry", no_reads)
        again = st.load_index(root)
    assert again.entries == idx.entries and again.generation == gen and not again.refreshed

    # writes after the save (a build killed before it saved the index): the markers say so
    st.write_stage(root, "s2", "resample", {"x": np.zeros(2)}, {"seconds": 9.0}, "resample-b")
    st.record_failure(root, "s3", "warp", ValueError("boom"))
    st.remove_stage(root, "s4", "warp")
    _fill(root, "s9")
    st.remove_scan(root, "s0")
    ro = st.open_store(str(tmp_path / "s.zarr"), mode="r")
    seen = st.load_index(ro)                          # read-only: repaired in memory only
    assert seen.entries == _truth(root) and seen.refreshed == {"s0", "s2", "s3", "s4", "s9"}
    assert seen.fingerprint("s2", "resample") == "resample-b" and "s0" not in seen
    assert "traceback" not in seen.attrs("s3")["failure"]
    assert seen.stage("s4", "warp") is None and len(st.dirty_scans(root)) == 5
    # `mfm status`'s view of a local store (no zarr): the same index, the marked scans
    # read back through zarr
    view = st.open_metadata(str(tmp_path / "s.zarr"))
    assert isinstance(view, st.MetadataView) and view.attrs == ro.attrs.asdict()
    assert st.load_index(view).entries == seen.entries and len(st.dirty_scans(root)) == 5
    with pytest.raises(st.InputError, match="no store"):
        st.open_metadata(str(tmp_path / "none.zarr"))
    fixed = st.load_index(root)
    assert fixed.entries == _truth(root) and st.dirty_scans(root) == set()
    assert fixed.generation == gen + 1

    # a torn blob (a write killed half-way): rebuilt from the groups
    blob = tmp_path / "s.zarr" / "index" / "rows.json.gz"
    data = blob.read_bytes()
    blob.write_bytes(data[: len(data) // 2])
    torn = st.load_index(root)
    assert torn.rebuilt and torn.entries == _truth(root)
    assert gzip.decompress(blob.read_bytes())       # saved whole again

    # a scan group written by code that knows nothing of the index (no marker)
    root.require_group("scans/s7").attrs.update({"source": "/db/s7.ply"})
    assert st.load_index(root).attrs("s7") == {"source": "/db/s7.ply"}

    # the entries' digests: saved with the blob, blind to the file cache only
    idx = st.load_index(root)
    doc = json.loads(gzip.decompress(blob.read_bytes()))
    assert doc["format"] == st.INDEX_FORMAT == 2
    assert doc["digests"] == {s: st.entry_digest(e) for s, e in _truth(root).items()}
    key = idx.content_key()
    st.update_scan_attrs(root, "s1", file_cache={"stat": "local:1:2:3:4", "hash": "ab"})
    touched = st.load_index(root)
    assert touched.refreshed == {"s1"} and touched.content_key() == key
    st.update_scan_attrs(root, "s1", flags=["x"])
    flagged = st.load_index(root)
    assert flagged.content_key() != key
    assert flagged.content_key(["s2", "s3"]) == idx.content_key(["s2", "s3"])
    # a blob of format 1 (no digests) is read, and saved again with them
    doc = dict(json.loads(gzip.decompress(blob.read_bytes())), format=1)
    del doc["digests"]
    blob.write_bytes(gzip.compress(json.dumps(doc).encode()))
    old = st.load_index(root)
    assert not old.rebuilt and old.entries == _truth(root) and not old.refreshed
    assert json.loads(gzip.decompress(blob.read_bytes()))["digests"] == {
        s: st.entry_digest(e) for s, e in _truth(root).items()}


# ----------------------------------------------------------------------------- builds

@pytest.fixture
def fake_build(tmp_path, monkeypatch):
    calls = []
    fakes = fake_adapters(calls)
    stages = tuple(dataclasses.replace(s, run=fakes[s.name]) for s in ST.STAGES
                   if s.name in fakes)
    monkeypatch.setattr(ST, "STAGES", stages)
    drawn = []
    for name in ("fig_histograms", "fig_missing", "fig_landmarks", "fig_failures", "fig_model",
                 "fig_thumbnail"):
        monkeypatch.setattr(_html, name, lambda *a, _n=name, **k: drawn.append(_n) or b"png")
    tables = []
    real_rows = _html.scan_rows
    monkeypatch.setattr(_html, "scan_rows", lambda *a, **k: tables.append(1) or
                        real_rows(*a, **k))
    qc = []
    real_quality = _qc.scan_quality
    monkeypatch.setattr(_qc, "scan_quality", lambda root, sid, *a: qc.append(sid) or
                        real_quality(root, sid, *a))
    scans = tmp_path / "scans"
    scans.mkdir()
    rng = np.random.default_rng(1)
    for i in range(N):
        write_ply(scans / f"f{i}.ply", rng.normal(size=(4, 3)), np.array([[0, 1, 2], [1, 2, 3]]))
        t = time.time_ns() - 10 ** 10      # older than the racy window: their hashes cached
        os.utime(scans / f"f{i}.ply", ns=(t, t))
    cat = tmp_path / "catalog.yaml"
    cat.write_text(f"database: {{scans: '{scans}/*.ply'}}\nstore: '{tmp_path / 's.zarr'}'\n"
                   f"scheduler: {{kind: synchronous}}\nquality: {{report: '{tmp_path / 'r.html'}'}}\n"
                   "model: {components: 2, rank: 4, qc: false, fill_rounds: 1, "
                   "procrustes_rounds: 1}\n")

    def run():
        calls.clear(), drawn.clear(), qc.clear(), tables.clear()
        return B.build(load_catalog(str(cat)), echo=lambda m: None, progress=False)
    return dict(run=run, calls=calls, drawn=drawn, qc=qc, tables=tables, scans=scans,
                tmp=tmp_path, catalog=cat)


def test_noop_rebuild_and_one_touched_scan(fake_build):
    fb = fake_build
    res = fb["run"]()
    assert len(res.ok) == N and res.executed == {s: N for s in ("cleanup", "landmarks", "warp",
                                                                "resample")}
    assert res.model and not res.model["skipped"] and fb["drawn"] and len(fb["qc"]) == N
    assert res.quality == {"done": N}                # computed by the scans' QC tasks
    root = st.open_store(str(fb["tmp"] / "s.zarr"), mode="r")
    assert st.dirty_scans(root) == set() and st.load_index(root).entries == _truth(root)
    html = (fb["tmp"] / "r.html").read_bytes()

    # planning's fast path gives what the full check gives, for every up-to-date scan
    cat = load_catalog(str(fb["catalog"]))
    ctx = B.BuildContext(store=cat["store"], units=cat["database"]["units"],
                         params=cat.stage_params, reference=cat["reference"])
    index = st.load_index(root)
    fast = B._UpToDate(ctx, index)
    files = {f"f{i}": str(fb["scans"] / f"f{i}.ply") for i in range(N)}
    for sid, path in files.items():
        assert fast(sid, path) == B.plan_scan(ctx, root, sid, path, index) is not None

    time.sleep(0.01)
    res = fb["run"]()                                       # nothing changed: nothing at all
    assert res.executed == {} and fb["calls"] == [] and fb["qc"] == [] and fb["drawn"] == []
    assert res.quality == {}
    assert fb["tables"] == []                               # the report's table not even built
    assert res.model["skipped"] and (fb["tmp"] / "r.html").read_bytes() == html

    f = fb["scans"] / "f3.ply"
    st_ = os.stat(f)
    os.utime(f, ns=(st_.st_atime_ns, st_.st_mtime_ns + 10**9))     # touched, same bytes
    assert fast("f3", str(f)) is None and fast("f2", files["f2"]) is not None
    res = fb["run"]()
    assert res.executed == {} and fb["calls"] == [] and res.model["skipped"]
    assert fb["drawn"] == [] and (fb["tmp"] / "r.html").read_bytes() == html

    # anything the report shows changes its fingerprint: here a scan's outlier score
    wroot = st.open_store(str(fb["tmp"] / "s.zarr"), mode="a")
    st.update_scan_attrs(wroot, "f1", outlier_p=0.25)
    _html.write_report(wroot, cat, fb["tmp"] / "r.html")
    assert fb["tables"] == [1] and "fig_histograms" in fb["drawn"]

    rng = np.random.default_rng(7)                          # new bytes: f3 and what needs it
    write_ply(f, rng.normal(size=(4, 3)), np.array([[0, 1, 2], [1, 2, 3]]))
    res = fb["run"]()
    assert sorted(fb["calls"]) == sorted((s, "f3") for s in ("cleanup", "landmarks", "warp",
                                                               "resample"))
    assert res.executed == {"cleanup": 1, "landmarks": 1, "warp": 1, "resample": 1}
    assert res.skipped == {s: N - 1 for s in ("cleanup", "landmarks", "warp", "resample")}
    assert fb["qc"] == ["f3"] and not res.model["skipped"] and "fig_histograms" in fb["drawn"]
    assert res.quality == {"done": 1}
    assert st.dirty_scans(root) == set() and st.load_index(root).entries == _truth(root)


def test_killed_build_leaves_a_right_index(fake_build, monkeypatch):
    """The tasks' writes are seen by the next build even when the build died before
    it saved the index (here: at its first save)."""
    fb = fake_build
    calls = []
    real = st.update_index

    def die(*a, **k):
        calls.append(1)
        raise KeyboardInterrupt
    monkeypatch.setattr(st, "update_index", die)
    with pytest.raises(KeyboardInterrupt):
        fb["run"]()
    assert calls == [1]
    root = st.open_store(str(fb["tmp"] / "s.zarr"), mode="r")
    assert len(st.dirty_scans(root)) == N                     # the tasks' markers are there
    monkeypatch.setattr(st, "update_index", real)
    res = fb["run"]()
    assert res.executed == {} and fb["calls"] == [] and len(res.ok) == N
    # the QC the killed build's tasks stored is seen and kept; the model was never built
    assert fb["qc"] == [] and res.model and not res.model["skipped"]
    assert all(st.scan_attrs(root, f"f{i}")["quality"]["fingerprint"] for i in range(N))
    assert st.dirty_scans(root) == set() and st.load_index(root).entries == _truth(root)


def test_planning_fingerprint_is_the_stage_fingerprint():
    """The planner's fast fingerprint is fingerprint.stage_fingerprint, byte for byte."""
    ctx = B.BuildContext(store="memory://x",
                         params=ST.stage_params({"resample": {"method": "paper"}}))
    for stage in ("cleanup", "resample"):
        params, tail, version = B._static(ctx, ctx.stage(stage))
        for inputs in ({"file": "ab12", "units": "mm", "reference": "cd"},
                       {"file": "ab12", "units": "50.0"}, {"x\"y": "é\\n"}):
            assert B._fingerprint(tail, inputs) == B.fp.stage_fingerprint(stage, version,
                                                                           params, inputs)


def test_quality_fingerprint_is_the_hash_of_its_fields():
    """The QC step's fast per-scan fingerprint is hash_params of its fields, byte for byte
    (the signals stored by earlier builds stay valid)."""
    from dataclasses import asdict

    from stages.qc.quality import QualityThresholds

    index = st.ScanIndex({"a": {"attrs": {}, "stages": {"cleanup": {"fingerprint": "c1"},
                                                        "warp": {"fingerprint": "w\"é"}}}})
    for th in (QualityThresholds(), QualityThresholds(min_coverage=0.3),
               QualityThresholds(colour_max_z=9.0)):
        fps = {"cleanup": "c1", "landmarks": None, "warp": "w\"é", "resample": None}
        assert _qc.quality_fingerprint(None, "a", th, index) == B.fp.hash_params(
            {"stages": fps, "thresholds": {k: v for k, v in asdict(th).items()
                                           if not k.startswith("colour_")},  # the report's
             "version": _qc.QC_VERSION})


def test_status_text_is_the_pandas_layout():
    """`mfm status`'s text table (plain Python) is what pandas' to_string gave."""
    pd = pytest.importorskip("pandas")
    from pipeline.cmd_status import format_rows
    from pipeline.status import COLUMNS

    nan = float("nan")
    rows = [dict(scan_id="a", status="ok", last_stage="resample", reason=None,
                 seconds_cleanup=1.234, seconds_landmarks=12.5, seconds_warp=nan,
                 seconds_resample=123.456, seconds_total=137.19),
            dict(scan_id="bbbbbbbbbbbb", status="failed", last_stage=None,
                 reason="too_few_landmarks", seconds_cleanup=nan, seconds_landmarks=nan,
                 seconds_warp=nan, seconds_resample=nan, seconds_total=nan),
            dict(scan_id="c", status="pending", last_stage=None, reason=None,
                 seconds_cleanup=0.004, seconds_landmarks=nan, seconds_warp=nan,
                 seconds_resample=nan, seconds_total=0.004)]
    rows = [{c: r.get(c, nan if c.startswith("seconds_") else None) for c in COLUMNS}
            for r in rows]
    df = pd.DataFrame(rows, columns=COLUMNS)
    show = df[["scan_id", "status", "last_stage", "reason"]
              + [c for c in df.columns if c.startswith("seconds_")]].copy()
    show.columns = [c.replace("seconds_", "s_") for c in show.columns]
    assert format_rows(rows) == show.to_string(index=False, na_rep="-",
                                               float_format=lambda x: f"{x:.2f}")
