"""The data-quality report in colour (issue 27 item 5): per-scan colour columns (coverage,
mean CIELAB, swatch) in the table, CSV and Parquet; the colour flags (a greyscale scan, a
wrong-coloured texture) decided over the database, not failures; thumbnails in the scans'
colours; the colour modes. The store is filled directly with stage outputs made from the
synthetic albedo (the colour stage itself is tested in test_colour_pipeline), so this runs
in seconds."""
import io

import numpy as np
import pandas as pd
import pytest

from data_synth import make_scan
from data_synth.albedo import albedo_lab, colour_rng, draw_traits
from pipeline import store as S
from pipeline.modelbuild import build_model
from pipeline.reference import load_reference
from pipeline.report import apply_colour_quality, colour_table, scan_rows, thresholds, write_report
from pipeline.report._html import thumbnail
from stages.model.colour import lab_to_srgb, srgb_to_lab
from stages.qc.colour import colour_flags, colour_signals, robust_z
from stages.qc.quality import QualityThresholds

N_OK = 7            # coloured scans of skin colours
GREY, TINT, PLAIN = "grey", "tint", "plain"


def _albedo_srgb(i, n):
    """The true sRGB albedo of identity ``i`` on the n reference vertices."""
    return np.clip(lab_to_srgb(albedo_lab(draw_traits(colour_rng(100 + i)))[:n]), 0, 1)


def _write(root, sid, scan, rng, srgb=None, coloured=None):
    """Commit the four registration stages (and a colour stage when ``srgb`` is given:
    ``coloured`` its vertices; None: a file without colour, source none)."""
    t = scan.truth
    reg = t["reference_vertices"] + rng.normal(0, 0.3, t["reference_vertices"].shape)
    valid = t["covered"]
    S.write_stage(root, sid, "cleanup", {"vertices": scan.vertices, "faces": scan.faces},
                  {"seconds": 0.5}, "fp-c")
    S.write_stage(root, sid, "landmarks", {"landmarks": t["landmarks"],
                                           "residual": np.full(68, 0.5)}, {"seconds": 1.0},
                  "fp-l")
    S.write_stage(root, sid, "warp", {"vertices": scan.vertices}, {"seconds": 0.1}, "fp-w")
    S.write_stage(root, sid, "resample", {"registered": reg, "valid": valid,
                                          "distance": np.where(valid, 0.2, np.nan)},
                  {"seconds": 0.7}, f"fp-r-{sid}")
    n = len(valid)
    if srgb is None:
        arrays = dict(colour=np.zeros((n, 3), np.uint16), valid=np.zeros(n, bool),
                      gain=np.ones(3))
        attrs = dict(source="none", n_coloured=0, coverage=0.0)
    else:
        cv = coloured & valid
        arrays = dict(colour=np.round(np.clip(srgb, 0, 1) * 65535).astype(np.uint16),
                      valid=cv, gain=np.ones(3))
        attrs = dict(source="vertex", n_coloured=int(cv.sum()),
                     coverage=float(cv.sum() / valid.sum()))
    S.write_stage(root, sid, "colour", arrays, dict(attrs, seconds=0.05), f"fp-k-{sid}")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report_colour")
    root = S.open_store(str(tmp / "mfm.zarr"), mode="w")
    rng = np.random.default_rng(0)
    scans = [make_scan(i, "realistic") for i in range(3)]
    n = len(scans[0].truth["covered"])
    truth = {}
    every = np.ones(n, bool)
    for i in range(N_OK):
        srgb = _albedo_srgb(i, n)
        coloured = every if i else (np.arange(n) % 10 != 0)   # scan 0: every 10th uncoloured
        truth[f"c{i}"] = (srgb, coloured)
        _write(root, f"c{i}", scans[i % 3], rng, srgb, coloured)
    grey = _albedo_srgb(20, n).mean(1, keepdims=True).repeat(3, 1)   # a greyscale image
    _write(root, GREY, scans[0], rng, grey, every)
    lab = srgb_to_lab(_albedo_srgb(21, n))
    lab[:, 1] -= 30                                                   # a green-tinted texture
    _write(root, TINT, scans[1], rng, np.clip(lab_to_srgb(lab), 0, 1), every)
    _write(root, PLAIN, scans[2], rng)                                 # no colour in the file
    return tmp, root, truth


def test_colour_columns_and_flags(store):
    tmp, root, truth = store
    df = scan_rows(root, {"quality": {}}).set_index("scan_id")
    assert set(df.status) == {"ok"}                       # a colour flag is not a failure
    # coverage: the coloured share of the valid registered vertices, a known count
    valid = S.read_stage(root, "c0", "resample", names=["valid"])[0]["valid"]
    n = len(valid)
    want = (valid & (np.arange(n) % 10 != 0)).sum() / valid.sum()
    assert df.loc["c0", "colour_coverage"] == pytest.approx(want, abs=1e-12)
    assert want < 0.95 and df.loc["c1", "colour_coverage"] == 1.0
    # the mean colour: the mean CIELAB of the coloured vertices, its sRGB swatch
    srgb, coloured = truth["c1"]
    valid = S.read_stage(root, "c1", "resample", names=["valid"])[0]["valid"]
    lab = srgb_to_lab(np.round(srgb * 65535) / 65535)[coloured & valid].mean(0)
    got = df.loc["c1", ["colour_L", "colour_a", "colour_b"]].to_numpy(float)
    assert np.abs(got - lab).max() < 1e-6
    hexa = "#" + "".join(f"{int(round(c * 255)):02x}" for c in np.clip(lab_to_srgb(lab), 0, 1))
    assert df.loc["c1", "colour_srgb"] == hexa
    # the flags: the greyscale scan and the green-tinted one, nothing else
    flagged = df.colour_flags.dropna()
    assert sorted(flagged.index) == [GREY, TINT]
    assert flagged[GREY].startswith("colour_grey")
    assert "colour_outlier: a*" in flagged[TINT] and "colour_grey" not in flagged[TINT]
    assert df.loc[GREY, "colour_chroma"] < 1.0 and df.colour_chroma.drop([GREY, PLAIN]).min() > 10
    # a scan without colour: source none, coverage 0, no mean colour, never flagged
    assert df.loc[PLAIN, "colour_source"] == "none" and df.loc[PLAIN, "colour_coverage"] == 0.0
    assert np.isnan(df.loc[PLAIN, "colour_L"]) and pd.isna(df.loc[PLAIN, "colour_srgb"])


def test_colour_in_the_report_files(store, tmp_path):
    _, root, _ = store
    out = write_report(root, {"quality": {}}, tmp_path / "r.html")
    page = out.read_text()
    for table in (pd.read_csv(out.with_suffix(".csv")), pd.read_parquet(out.with_suffix(".parquet"))):
        t = table.set_index("scan_id")
        assert {"colour_coverage", "colour_L", "colour_srgb", "colour_flags",
                "colour_reason"} <= set(t.columns)
        assert t.colour_flags.notna().sum() == 2 and t.loc[GREY, "colour_flags"].startswith(
            "colour_grey")
    assert "<h2>Colour</h2>" in page and 'alt="colour thumbnail grey"' in page
    assert 'alt="colour thumbnail tint"' in page and 'alt="colour sample"' in page
    assert "<b>0</b> flagged" in page                      # the shape status is untouched


def _chromatic_share(png):
    """Share of the drawn (non-white) pixels of a PNG with a clear chroma."""
    from matplotlib.image import imread

    img = imread(io.BytesIO(png))[..., :3]
    drawn = img.min(-1) < 0.97
    chroma = img.max(-1) - img.min(-1)
    return float((chroma[drawn] > 0.08).mean()), img[drawn & (chroma > 0.08)].mean(0)


def test_thumbnails_in_the_scans_colours(store):
    _, root, _ = store
    ref = load_reference()
    share, mean = _chromatic_share(thumbnail(root, "c1", "c1", None, ref))
    assert share > 0.6 and mean[0] > mean[1] > mean[2]    # skin: red > green > blue
    share_grey, _ = _chromatic_share(thumbnail(root, GREY, "grey", None, ref))
    share_plain, _ = _chromatic_share(thumbnail(root, PLAIN, "plain", None, ref))
    assert share_grey < 0.1 and share_plain < 0.1          # grey (only the red landmarks)


def test_stored_colour_signals_are_what_the_report_computes(store, tmp_path):
    tmp, root, _ = store
    th = thresholds({"quality": {}})
    ids = S.list_scans(root)
    before = colour_table(root, S.load_index(root), ids, th)
    assert apply_colour_quality(root, ids) == len(ids)
    index = S.load_index(root)
    assert all(index.attrs(s).get("colour_quality") for s in ids)
    assert apply_colour_quality(root, ids, index) == 0        # up to date: nothing redone
    after = colour_table(root, index, ids, th)
    assert pd.DataFrame(after).equals(pd.DataFrame(before))


def test_colour_model_modes_and_scores(store, tmp_path):
    tmp, root, _ = store
    ref = load_reference()
    ids = S.list_scans(root)
    build_model(root, {"model": {"qc": False}}, ids, reference=ref)
    assert root["colour_model"].attrs["committed"]
    df = scan_rows(root, {"quality": {}}).set_index("scan_id")
    scored = df.colour_p.dropna()
    assert PLAIN not in scored.index and len(scored) == N_OK + 2
    assert ((scored > 0) & (scored <= 1)).all()
    page = write_report(root, {"quality": {}}, tmp_path / "m.html", force=True).read_text()
    assert "<h3>Colour model</h3>" in page and 'alt="colour modes"' in page


def test_colour_flags_on_a_population():
    """The rules over signals alone: 200 synthetic skin albedos give no flag; a greyscale
    one and a tinted one are flagged; a database too small for the z-score only has the
    grey rule; scans without colour are left out."""
    th = QualityThresholds()
    n = 6706
    every = np.ones(n, bool)
    sigs = [colour_signals(_albedo_srgb(i, n), every, every) for i in range(200)]
    reasons, z = colour_flags(sigs, th)
    assert not any(reasons) and np.nanmax(z) < th.colour_max_z
    grey = colour_signals(_albedo_srgb(300, n).mean(1, keepdims=True).repeat(3, 1), every, every)
    reasons, _ = colour_flags(sigs[:20] + [grey, None, {"n_coloured": 0}], th)
    assert [bool(r) for r in reasons] == [False] * 20 + [True, False, False]
    assert reasons[20][0].startswith("colour_grey")
    few, _ = colour_flags(sigs[:3] + [grey], th)            # 4 scans: no z-score, grey rule
    assert few[3] and all(r.startswith("colour_grey") for r in few[3]) and not any(few[:3])
    assert np.allclose(robust_z(np.array([[1.0], [2.0], [3.0], [np.nan]]), 0.1)[:3, 0],
                       [1 / 1.4826, 0, 1 / 1.4826])


CHROMIUM = "/usr/bin/chromium"


@pytest.mark.skipif(not __import__("os").path.exists(CHROMIUM), reason=f"{CHROMIUM} absent")
def test_swatches_and_colour_flags_in_chromium(store, tmp_path):
    """The page's script draws each coloured row's swatch in its mean colour and marks the
    colour-flagged rows (their status stays ok)."""
    import re
    import subprocess

    _, root, _ = store
    out = write_report(root, {"quality": {}}, tmp_path / "b.html")
    df = pd.read_csv(out.with_suffix(".csv")).set_index("scan_id")
    flags = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", out.as_uri()]
    dom = subprocess.run(flags, capture_output=True, text=True, timeout=120).stdout
    rows = re.findall(r'<tr class="(\w+)"( data-colour="flag")?><td data-v="([^"]*)"', dom)
    assert {sid for _, f, sid in rows if f} == {GREY, TINT}
    assert {c for c, _, _ in rows} == {"ok"}
    swatches = re.findall(r'<span class="sw" style="background: rgb\((\d+), (\d+), (\d+)\);">'
                          r"</span>(#[0-9a-f]{6})", dom)
    assert len(swatches) == df.colour_srgb.notna().sum() == N_OK + 2
    for *rgb, hexa in swatches:
        assert hexa == "#" + "".join(f"{int(c):02x}" for c in rgb)
