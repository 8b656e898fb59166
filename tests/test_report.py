"""The data-quality report: QC flags written to the store, the schema, the HTML checked in
headless Chromium. The store is filled directly with stage outputs made from synthetic
truth (the registration itself is tested elsewhere), so this runs in seconds."""
import os
import re
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest

from data_synth import make_scan
from pipeline import store as S
from pipeline.reference import load_reference
from pipeline.report import (SCHEMA, SchemaError, apply_quality_flags, fig_model, quality_task,
                             scan_rows, thresholds, validate_table, write_report)
from pipeline.report._figures import raster_mesh
from stages.errors import ScanError

CHROMIUM = "/usr/bin/chromium"
N_GOOD = 4


def _affine_fit(target):
    """The affine (4, 4) mapping the reference onto ``target`` (stands in for T_a T_r)."""
    ref = load_reference().vertices
    X = np.c_[ref, np.ones(len(ref))]
    M = np.linalg.lstsq(X, target, rcond=None)[0]
    T = np.eye(4)
    T[:3, :] = M.T
    return T


def _write_registered(root, sid, scan, rng, offset=None):
    """Commit cleanup/landmarks/warp/resample outputs made from the scan's truth."""
    v, f = scan.vertices, scan.faces
    if offset is not None:  # a second copy of the face: a double surface
        v, f = np.vstack([v, v + offset]), np.vstack([f, f + len(v)])
    t = scan.truth
    S.write_stage(root, sid, "cleanup", {"vertices": v, "faces": f},
                  {"removed": {"spikes": 12, "small_components": 30}, "seconds": 0.5,
                   "n_vertices_read": len(v) + 30}, "fp-c")
    lm = t["landmarks"] + rng.normal(0, 0.5, t["landmarks"].shape)
    S.write_stage(root, sid, "landmarks", {"landmarks": lm,
                                           "residual": np.abs(rng.normal(0.6, 0.3, 68)),
                                           "rigid": _affine_fit(t["reference_vertices"]),
                                           "affine": np.eye(4)},
                  {"seconds": 2.0}, "fp-l")
    S.write_stage(root, sid, "warp", {"vertices": v}, {"seconds": 0.1}, "fp-w")
    valid = t["covered"]
    S.write_stage(root, sid, "resample",
                  {"registered": t["reference_vertices"], "valid": valid,
                   "distance": np.where(valid, np.abs(rng.normal(0, 0.3, len(valid))), np.nan)},
                  {"seconds": 0.7}, "fp-r")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    root = S.open_store(str(tmp / "mfm.zarr"), mode="w")
    rng = np.random.default_rng(0)
    for i in range(N_GOOD):
        _write_registered(root, f"good{i}", make_scan(i, "realistic"), rng)
    dbl = make_scan(10, "realistic")
    R = dbl.truth["pose"][:3, :3] / np.cbrt(np.linalg.det(dbl.truth["pose"][:3, :3]))
    _write_registered(root, "double", dbl, rng, offset=R @ [0.0, 0.0, 40.0])
    # the same double scan, but its registration failed: the QC flag explains the failure
    v, f = dbl.vertices, dbl.faces
    off = R @ [0.0, 0.0, 40.0]
    S.write_stage(root, "double_failed", "cleanup",
                  {"vertices": np.vstack([v, v + off]), "faces": np.vstack([f, f + len(v)])},
                  {"removed": {"spikes": 3}, "seconds": 0.4}, "fp-c")
    S.record_failure(root, "double_failed", "landmarks",
                     ScanError("landmarks", "not_a_face", "only 29% of the reference matches"))
    S.update_scan_attrs(root, "good0", flags=["model_outlier: p=1e-6"], outlier_chi2=80.0,
                        outlier_p=1e-6)
    S.record_failure(root, "truncated", "cleanup",
                     ScanError("read", "truncated", "file ends after 10 of 100 vertices"))
    S.write_stage(root, "notaface", "cleanup", {"vertices": make_scan(3, "clean").vertices[:500],
                                                "faces": np.zeros((0, 3), np.int64)},
                  {"seconds": 0.2}, "fp-c")
    S.record_failure(root, "notaface", "landmarks",
                     ScanError("landmarks", "not_a_face", "no face-like surface"))
    return tmp, root


def test_quality_flags_in_store(store):
    _, root = store
    done = apply_quality_flags(root, {"quality": {}}, S.list_scans(root))
    assert set(done) == {f"good{i}" for i in range(N_GOOD)} | {"double", "double_failed",
                                                               "notaface"}
    assert done["double"] == done["double_failed"] == ["double_surface"]
    assert done["notaface"] == []
    for i in range(N_GOOD):
        assert done[f"good{i}"] == [], (i, S.scan_attrs(root, f"good{i}")["quality"])
    a = S.scan_attrs(root, "good0")
    assert a["flags"] == ["model_outlier: p=1e-6"]          # the model's flag is kept
    assert 0.5 < a["quality"]["coverage"] < 0.9
    assert 0.6 < a["quality"]["fit_coverage"] <= 1.0
    assert a["quality"]["cleanup_removed"] == 42
    # unchanged stages and thresholds: nothing recomputed; stricter thresholds: all again
    assert apply_quality_flags(root, {"quality": {}}, S.list_scans(root)) == {}
    strict = apply_quality_flags(root, {"quality": {"min_coverage": 0.95}}, ["good1"])
    assert strict == {"good1": ["low_coverage"]}
    apply_quality_flags(root, {"quality": {}}, ["good1"])
    assert S.scan_attrs(root, "good1")["flags"] == []


def test_quality_task_is_the_qc_step(store):
    """A build's per-scan QC task stores what the driver's QC step would, and the
    step then leaves the scan alone; a scan without a cleanup is not computed."""
    _, root = store
    th, strict = thresholds({"quality": {}}), thresholds({"quality": {"min_coverage": 0.99}})
    assert quality_task(root, "double", strict) == "done"      # other thresholds: computed
    assert quality_task(root, "double", th) == "done"
    assert quality_task(root, "double", th) == "skipped"
    assert quality_task(root, "truncated", th) == "blocked"
    mine = S.scan_attrs(root, "double")
    assert mine["flags"] == ["double_surface"]
    assert "double" not in apply_quality_flags(root, {"quality": {}}, S.list_scans(root))
    apply_quality_flags(root, {"quality": {}}, ["double"], force=True)   # the driver's own
    again = S.scan_attrs(root, "double")
    assert again["quality"] == mine["quality"] and again["flags"] == mine["flags"]


def test_table_and_schema(store):
    _, root = store
    apply_quality_flags(root, None, S.list_scans(root))
    df = validate_table(scan_rows(root, None))
    st = dict(zip(df.scan_id, df.status))
    assert st == {"double": "flagged", "good0": "flagged", "good1": "ok", "good2": "ok",
                  "good3": "ok", "notaface": "failed", "truncated": "failed",
                  "double_failed": "failed"}
    r = df.set_index("scan_id")
    assert r.loc["truncated", "reasons"] == "read: truncated"
    assert r.loc["notaface", "reasons"] == "landmarks: not_a_face"
    assert r.loc["double", "reasons"] == "double_surface"
    assert r.loc["double_failed", "reasons"] == "landmarks: not_a_face; double_surface"
    assert np.isnan(r.loc["double_failed", "coverage"]) and r.loc["double_failed", "double_surface"] > 0.3
    assert r.loc["good0", "outlier_p"] == pytest.approx(1e-6)
    assert r.loc["good1", "seconds_total"] == pytest.approx(3.3)
    # a bad table is rejected, naming the column
    bad_cases = [("coverage", 1.5), ("status", "great"), ("seconds_total", -1.0),
                 ("outlier_p", float("inf"))]
    for col, value in bad_cases:
        bad = df.copy()
        bad.loc[0, col] = value
        with pytest.raises(SchemaError, match=col):
            validate_table(bad)
    with pytest.raises(SchemaError, match="lacks column"):
        validate_table(df.drop(columns=["coverage"]))
    with pytest.raises(SchemaError, match="undeclared"):
        validate_table(df.assign(extra=1))
    with pytest.raises(SchemaError, match="null"):
        validate_table(df.assign(status=None))
    with pytest.raises(SchemaError, match="numeric"):
        validate_table(df.assign(coverage="high"))
    assert set(SCHEMA) == set(df.columns)


def test_table_explains_failed_scan_without_stored_signals(store):
    _, root = store
    attrs = root["scans/double_failed"].attrs
    for k in ("quality", "flags"):
        if k in attrs:
            del attrs[k]
    r = scan_rows(root, None).set_index("scan_id")
    assert r.loc["double_failed", "reasons"] == "landmarks: not_a_face; double_surface"
    assert "quality" not in root["scans/double_failed"].attrs    # computed, not stored


def test_model_render():
    from stages.model.pca import fit_model
    from stages.template.regions import regions_from_reference

    ref = load_reference()
    reg = regions_from_reference(ref)
    rng = np.random.default_rng(0)
    faces = ref.vertices[None] + rng.normal(0, 1.0, (8, 1, 3)) * ref.normals[None]
    model = fit_model(faces, reg.names, reg.vertex_ids, reg.weights, ref.faces, n_components=2,
                      rank=8)
    png = fig_model(model)
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10000


@pytest.mark.skipif(not os.path.exists(CHROMIUM),
                    reason=f"{CHROMIUM} absent (apt-get install chromium; .ci/run installs it)")
def test_report_renders_in_chromium(store, tmp_path):
    tmp, root = store
    apply_quality_flags(root, None, S.list_scans(root))
    out = write_report(root, {"quality": {}}, tmp / "out" / "report.html")
    assert out.exists()
    df = pd.read_parquet(out.with_suffix(".parquet"))
    assert len(df) == 8 and list(df.columns) == list(SCHEMA)
    assert len(pd.read_csv(out.with_suffix(".csv"))) == 8
    text = out.read_text()
    assert "http://" not in text and "https://" not in text      # self-contained
    shot = tmp / "report.png"
    flags = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}"]
    dom = subprocess.run(flags + ["--dump-dom", out.as_uri()], capture_output=True, text=True,
                         timeout=120).stdout
    rows = re.findall(r'<tr class="(ok|flagged|failed|pending)"', dom)
    assert sorted(rows) == sorted(["flagged"] * 2 + ["ok"] * 3 + ["failed"] * 3)
    imgs = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,', dom)
    for name in ("histograms", "missing", "landmarks", "failures"):
        assert name in imgs
    assert sum(a.startswith("thumbnail") for a in imgs) == 5
    assert "4 ok" not in dom and re.search(r"<b>3</b> ok, <b>2</b> flagged,\s*<b>3</b> failed", dom)
    subprocess.run(flags + [f"--screenshot={shot}", "--window-size=1400,3000",
                            "--hide-scrollbars", out.as_uri()], capture_output=True,
                   timeout=120, check=True)
    assert shot.stat().st_size > 50000
    keep = os.environ.get("MFM_REPORT_SCREENSHOT")
    if keep:
        shutil.copy(shot, keep)


def test_report_cli(store, tmp_path):
    import sys

    tmp, _ = store
    run = lambda *a: subprocess.run([sys.executable, "-m", "pipeline.cli", "report", *a],  # noqa
                                    capture_output=True, text=True, cwd=tmp_path, timeout=300)
    p = run("--store", str(tmp / "absent.zarr"))
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "no store" in p.stderr
    assert not (tmp / "absent.zarr").exists()
    out = tmp_path / "r" / "report.html"
    p = run("--store", str(tmp / "mfm.zarr"), "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert out.exists() and (tmp_path / "r" / "report.parquet").exists()
    assert "<table" in out.read_text()
    # without --out: beside the store, named after it (not in the current folder)
    p = run("--store", str(tmp / "mfm.zarr"), "--no-flags")
    assert p.returncode == 0, p.stderr
    assert (tmp / "mfm.report.html").exists() and (tmp / "mfm.report.csv").exists()
    assert str(tmp / "mfm.report.html") in p.stdout
    assert not (tmp_path / "report.html").exists()


def test_default_report_path(tmp_path):
    from pipeline.catalog import validate
    from pipeline.report import default_report_path, report_path

    assert default_report_path(tmp_path / "db" / "faces.zarr") == tmp_path / "db" / "faces.report.html"
    assert default_report_path(f"{tmp_path}/db/faces.zarr/") == tmp_path / "db" / "faces.report.html"
    assert default_report_path("s3://bucket/x/faces.zarr", tmp_path) == tmp_path / "faces.report.html"
    # two stores of one folder: two reports
    cat = validate({"database": {"scans": "s/*.ply"}, "store": "st/a.zarr"}, folder=tmp_path)
    assert report_path(cat) == tmp_path / "st" / "a.report.html"
    assert report_path(cat, str(tmp_path / "b.zarr")) == tmp_path / "b.report.html"
    cat = validate({"database": {"scans": "s/*.ply"}, "store": "memory://m",
                    "quality": {"report": "out/r.html"}}, folder=tmp_path)
    assert report_path(cat) == tmp_path / "out" / "r.html"       # the catalog's own path
    cat = validate({"database": {"scans": "s/*.ply"}, "store": "memory://m"}, folder=tmp_path)
    assert report_path(cat) == tmp_path / "m.report.html"        # a URL: the catalog's folder


def test_build_steps_fail_on_bugs_and_record_input_errors(monkeypatch):
    """The QC, model and report steps are plain calls: an MfmError (bad data or input) is
    one recorded line and the build goes on; any other exception is a bug and propagates."""
    from pipeline.build import BuildResult, _step

    res = BuildResult([], {}, [], None, None, [], [], 0.0, {})
    said = []

    def too_few():
        raise ScanError("model", "too_few", "the model needs at least 3 usable scans")

    assert _step(res, said.append, "pipeline.modelbuild.build_model", too_few) is None
    assert len(res.hook_errors) == 1 and said == [f"mfm build: {res.hook_errors[0]}"]
    assert "at least 3 usable scans" in res.hook_errors[0]

    def bug():
        raise ZeroDivisionError("a bug")

    with pytest.raises(ZeroDivisionError):
        _step(res, said.append, "pipeline.report.write_report", bug)
    assert len(res.hook_errors) == 1

    def unwritable(root, catalog, out, **kwargs):
        raise PermissionError(13, "Permission denied")

    from pipeline import build as B

    monkeypatch.setattr(B, "write_report", unwritable)     # a report path we cannot write
    _step(res, said.append, "pipeline.report.write_report", B._write_report, None, {}, "/r.html")
    assert "cannot write the report to '/r.html': Permission denied" in res.hook_errors[-1]


def test_report_is_a_step_with_a_fingerprint(store, tmp_path, monkeypatch):
    """A report whose inputs did not change is not redrawn; a change redraws it. (The
    pictures are stubbed: what is tested is when they are drawn.)"""
    from pipeline.report import _html

    tmp, root = store
    drawn = []
    for name in ("fig_histograms", "fig_missing", "fig_landmarks", "fig_failures", "fig_model",
                 "fig_thumbnail"):
        monkeypatch.setattr(_html, name, lambda *a, _n=name, **k: drawn.append(_n) or b"png")
    out = tmp_path / "fp" / "mfm.report.html"
    write_report(root, {"quality": {}}, out)
    assert "fig_thumbnail" in drawn
    html, drawn[:] = out.read_bytes(), []
    write_report(root, {"quality": {}}, out)                 # nothing changed: nothing drawn
    assert drawn == [] and out.read_bytes() == html
    write_report(root, {"quality": {}}, out, force=True)
    assert "fig_thumbnail" in drawn and out.read_bytes() == html   # the same report
    drawn[:] = []
    write_report(root, {"quality": {}, "model": {"outlier_p": 1e-3}}, out)  # the catalog changed
    assert "fig_histograms" in drawn and out.read_bytes() != html
    drawn[:] = []
    out.with_suffix(".csv").unlink()                         # a table missing: rewritten
    write_report(root, {"quality": {}, "model": {"outlier_p": 1e-3}}, out)
    assert out.with_suffix(".csv").exists() and drawn


def _dump(url, profile):
    flags = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", f"--user-data-dir={profile}", "--dump-dom", url]
    return subprocess.run(flags, capture_output=True, text=True, timeout=120).stdout


def _shown(dom):
    """(status, [data-v of each cell]) of the table rows the page shows."""
    body = dom.split('<table id="scans">', 1)[1].split("</table>", 1)[0]
    return [(c, re.findall(r'<td data-v="([^"]*)"', cells))
            for c, cells in re.findall(r'<tr class="(\w+)">(.*?)</tr>', body)]


@pytest.mark.skipif(not os.path.exists(CHROMIUM),
                    reason=f"{CHROMIUM} absent (apt-get install chromium; .ci/run installs it)")
def test_report_of_10000_rows_pages_sorts_and_filters(store, tmp_path):
    """A report of 10,000 rows (the 8 real rows repeated under new ids, with a shuffled
    column to sort by), 30 thumbnails: at most 20 MB; Chromium shows one page of it,
    sorted and filtered as the URL's fragment asks."""
    from pipeline.report import MAX_THUMBNAILS, thresholds
    from pipeline.report._html import report_html

    tmp, root = store
    real = scan_rows(root, {"quality": {}})
    n = 10_000
    df = pd.concat([real] * (n // len(real) + 1), ignore_index=True).iloc[:n].copy()
    df["scan_id"] = [f"scan{i:05d}" for i in range(n)]
    rng = np.random.default_rng(0)
    df["landmark_median"] = rng.permutation(n) / 1000.0          # distinct, to sort by
    validate_table(df)
    # stand-ins for the pictures, larger than the real ones (benchmarks/store_scale.py
    # measures a real report): 4 figures of 300 kB, the most thumbnails, 80 kB each
    figs = [(name, rng.bytes(300_000)) for name in ("histograms", "missing", "landmarks",
                                                     "failures")]
    thumbs = [(s, rng.bytes(80_000)) for s in df.scan_id[:MAX_THUMBNAILS]]
    doc = report_html(df, {"quality": {}}, thresholds(None), "test", figures=figs,
                      thumbnails=thumbs)
    out = tmp_path / "big.html"
    out.write_text(doc, encoding="utf-8")
    assert out.stat().st_size <= 20e6
    assert "http://" not in doc and "https://" not in doc
    col = list(SCHEMA).index("landmark_median")

    # one page of the failed rows, sorted by a column, descending: filter, sort, paginate
    failed = df[df.status == "failed"].sort_values("landmark_median", ascending=False)
    dom = _dump(out.as_uri() + "#status=failed&sort=-landmark_median&page=3&size=25",
                tmp_path / "p")
    rows = _shown(dom)
    assert len(rows) == 25 and {c for c, _ in rows} == {"failed"}
    assert [cells[0] for _, cells in rows] == list(failed.scan_id[50:75])
    assert [float(cells[col]) for _, cells in rows] == list(failed.landmark_median[50:75])
    pages = -(-len(failed) // 25)
    assert f"rows 51–75 of {len(failed)} (filtered from 10000), page 3 of {pages}" in dom
    assert '<th data-asc="0">landmark_median</th>' in dom          # the sorted column's arrow


def test_raster_mesh_keeps_the_nearest_surface_and_leaves_no_holes():
    """Two squares, the red one 10 mm in front of the blue one and overlapping it by
    half: the overlap is red, the rest of each its own colour, every pixel inside a
    square drawn, nothing outside them."""
    sq = np.array([[0, 0], [40, 0], [40, 40], [0, 40]], float)
    back = np.c_[sq, np.zeros(4)]
    front = np.c_[sq + [20, 0], np.full(4, 10.0)]
    f = np.array([[0, 1, 2], [0, 2, 3]])
    red, blue = [1.0, 0, 0], [0, 0, 1.0]
    for order in (0, 1):        # drawing order does not matter
        parts = [(front, red), (back, blue)][:: 1 if order else -1]
        v = np.vstack([p for p, _ in parts])
        faces = np.vstack([f, f + 4])
        colors = np.array([parts[0][1]] * 2 + [parts[1][1]] * 2)
        img, (x0, x1, y0, y1) = raster_mesh(v, faces, colors, size=121)
        assert (x0, y0) == (0, 0) and np.isclose(x1, 60) and np.isclose(y1, 40)
        h, w = img.shape[:2]
        x = np.linspace(x0, x1, w)[None, :].repeat(h, 0)
        inner = (np.linspace(y0, y1, h)[:, None] > 1) & (np.linspace(y0, y1, h)[:, None] < 39)
        assert (img[..., 3] == 1).all()                       # the union fills the frame
        assert np.allclose(img[inner & (x > 21)], [1, 0, 0, 1])
        assert np.allclose(img[inner & (x < 19)], [0, 0, 1, 1])
    # a single triangle: drawn inside, empty outside
    img, ext = raster_mesh(np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0.0]]), f[:1],
                           np.array([[0, 1.0, 0]]), size=101)
    yy, xx = np.meshgrid(np.linspace(ext[2], ext[3], img.shape[0]),
                         np.linspace(ext[0], ext[1], img.shape[1]), indexing="ij")
    assert (img[..., 3][xx + yy < 9.7] == 1).all() and (img[..., 3][xx + yy > 10.3] == 0).all()


def test_thumbnails_drawn_on_a_cluster_are_the_ones_drawn_here(store):
    """With a Dask client the thumbnails are tasks on its workers, which open the store
    at its URL: the same PNG bytes as drawn in this process."""
    from distributed import Client, LocalCluster

    from pipeline.report._html import _thumbnails

    tmp, root = store
    rows = [("double", "double\nflagged: double_surface", None),
            ("truncated", "truncated\nfailed", "file ends after 10 of 100 vertices")]
    ref = load_reference()
    here = _thumbnails(root, rows, ref)
    with LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        there = _thumbnails(root, rows, ref, client, str(tmp / "mfm.zarr"))
    assert all(p.startswith(b"\x89PNG") for p in here) and len(here) == 2
    assert there == here


def test_pictures_of_a_large_database_read_a_fixed_random_subset(store, tmp_path, monkeypatch):
    """Above MAX_FIGURE_SCANS registered scans the missing-data and landmark pictures
    read that many (the same ones each time), and say so in their titles."""
    from pipeline.report import _html

    _, root = store
    monkeypatch.setattr(_html, "MAX_FIGURE_SCANS", 2)
    seen, titles = [], []
    real = _html._per_scan
    monkeypatch.setattr(_html, "_per_scan", lambda r, ids, ref: seen.append(ids) or
                        real(r, ids, ref))
    monkeypatch.setattr(_html, "fig_missing", lambda ref, rate, of="": titles.append(of) or b"")
    for k in range(2):
        write_report(root, None, tmp_path / f"r{k}.html", force=True)
    assert len(seen[0]) == 2 and seen[0] == seen[1] and set(seen[0]) <= set(S.list_scans(root))
    m = re.fullmatch(r" \(2 of (\d+) scans, at random\)", titles[0])
    assert m and int(m.group(1)) > 2 and titles[1] == titles[0], titles
