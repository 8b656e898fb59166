"""The report's colour flags (issue 27 item 5) on synthetic coloured databases: the
signals of clean scans against injected bad colours, to choose the thresholds.

Databases: ``--n`` per-vertex-coloured PLY scans and ``--n`` textured OBJ scans
(``mfm synth --colour vertex|texture``, optional ``--exposure``), plus copies of a few of
them with bad colour:

- ``bad_grey_vertex``: the PLY's colours made greyscale (luma);
- ``bad_grey_texture``: the texture PNG made greyscale;
- ``bad_bgr_vertex``: the PLY's colour channels swapped (RGB -> BGR, a classic bug);
- ``bad_flipped_texture``: the texture image turned upside down (colours in the wrong places);
- ``bad_other_texture``: a non-skin image (a colourful gradient) as the texture.

Built through the real pipeline (``pipeline.build.build``: registration, colour stage,
QC, shape and colour models, the colour step), then the report's table
(``pipeline.report.scan_rows``) gives each scan's colour signals and flags; printed as a
table and written as JSON.

    python benchmarks/colour_qc.py [--n 30] [--exposure 0.0] [--out /tmp/mfm-colour-qc]
        [--json benchmarks/results/colour_qc.json]
"""
import argparse
import json
import os
import shutil
import sys
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or ".") != _HERE]

BAD = ("bad_grey_vertex", "bad_grey_texture", "bad_bgr_vertex", "bad_flipped_texture",
       "bad_other_texture")


def _copy_scan(src_dir, sid, dst_dir, new):
    """Copy scan ``sid`` (PLY, or OBJ + MTL + PNG) from ``src_dir`` as ``new``; returns
    the new mesh path."""
    ply = os.path.join(src_dir, f"{sid}.ply")
    if os.path.exists(ply):
        shutil.copy(ply, os.path.join(dst_dir, f"{new}.ply"))
        return os.path.join(dst_dir, f"{new}.ply")
    obj = open(os.path.join(src_dir, f"{sid}.obj")).read().replace(f"{sid}.mtl", f"{new}.mtl")
    open(os.path.join(dst_dir, f"{new}.obj"), "w").write(obj)
    mtl = open(os.path.join(src_dir, f"{sid}.mtl")).read().replace(f"{sid}.png", f"{new}.png")
    open(os.path.join(dst_dir, f"{new}.mtl"), "w").write(mtl)
    shutil.copy(os.path.join(src_dir, f"{sid}.png"), os.path.join(dst_dir, f"{new}.png"))
    return os.path.join(dst_dir, f"{new}.obj")


def _recolour_ply(path, fn):
    from pipeline.io import read_colour, read_mesh, write_ply

    v, f = read_mesh(path)
    c = read_colour(path, len(v)).colours              # (n, 3) sRGB in [0, 1]
    write_ply(path, v, f, vertex_colors=np.round(np.clip(fn(c), 0, 1) * 255).astype(np.uint8))


def _inject(scans, src):
    """The bad scans, copies of clean ones with their colour spoilt."""
    from PIL import Image

    vtx = sorted(s[:-4] for s in os.listdir(src["vertex"]) if s.endswith(".ply"))
    tex = sorted(s[:-4] for s in os.listdir(src["texture"]) if s.endswith(".obj"))
    p = _copy_scan(src["vertex"], vtx[0], scans, "bad_grey_vertex")
    _recolour_ply(p, lambda c: (c @ [0.2126, 0.7152, 0.0722])[:, None].repeat(3, 1))
    p = _copy_scan(src["vertex"], vtx[1], scans, "bad_bgr_vertex")
    _recolour_ply(p, lambda c: c[:, ::-1])
    _copy_scan(src["texture"], tex[0], scans, "bad_grey_texture")
    png = os.path.join(scans, "bad_grey_texture.png")
    Image.open(png).convert("L").save(png)
    _copy_scan(src["texture"], tex[1], scans, "bad_flipped_texture")
    png = os.path.join(scans, "bad_flipped_texture.png")
    Image.open(png).transpose(Image.FLIP_TOP_BOTTOM).save(png)
    _copy_scan(src["texture"], tex[2], scans, "bad_other_texture")
    png = os.path.join(scans, "bad_other_texture.png")
    w, h = Image.open(png).size
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x / w, y / h, 0.5 + 0.5 * np.sin(x / 9.0)], -1)
    Image.fromarray(np.round(img * 255).astype(np.uint8)).save(png)


def _plain(x):
    """JSON-ready: NaN -> None, numpy scalars -> floats, recursively."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if x != x else float(x)
    if isinstance(x, np.integer):
        return int(x)
    return x


def _make_and_build(a, scans, cat_path):
    import data_synth as ds
    from pipeline.build import build
    from pipeline.catalog import load_catalog

    shutil.rmtree(a.out, ignore_errors=True)
    os.makedirs(scans)
    src = {}
    for kind, seed in (("vertex", 11), ("texture", 12)):
        d = os.path.join(a.out, kind)
        ds.write_database(d, a.n, seed=seed, progress=False,
                          colour={"kind": kind, "exposure": a.exposure})
        src[kind] = os.path.join(d, "scans")
        for f in os.listdir(src[kind]):
            shutil.copy(os.path.join(src[kind], f), os.path.join(scans, f))
    _inject(scans, src)
    with open(cat_path, "w") as fh:
        fh.write(f"database: {{scans: '{scans}'}}\nstore: '{a.out}/colour.zarr'\n"
                 "scheduler: {kind: synchronous}\n")
    return build(load_catalog(cat_path), echo=lambda m: None, progress=False, no_report=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=30)
    ap.add_argument("--exposure", type=float, default=0.0)
    ap.add_argument("--out", default="/tmp/mfm-colour-qc")
    ap.add_argument("--json", default=None)
    ap.add_argument("--reuse", action="store_true",
                    help="only tabulate the store --out holds (thresholds changed)")
    a = ap.parse_args(argv)

    from pipeline.catalog import load_catalog
    from pipeline.report import scan_rows, thresholds
    from pipeline import store as S

    scans = os.path.join(a.out, "scans")
    cat_path = os.path.join(a.out, "catalog.yaml")
    t0 = time.perf_counter()
    res = None
    if not a.reuse:
        res = _make_and_build(a, scans, cat_path)
    cat = load_catalog(cat_path)
    t_build = time.perf_counter() - t0

    root = S.open_store(f"{a.out}/colour.zarr", mode="r")
    df = scan_rows(root, cat)
    th = thresholds(cat)
    cols = ["scan_id", "status", "colour_source", "colour_coverage", "colour_L", "colour_a",
            "colour_b", "colour_chroma", "colour_z", "colour_p", "colour_flags"]
    clean = df[~df.scan_id.isin(BAD) & df.colour_L.notna()]
    bad = df[df.scan_id.isin(BAD)]

    def dist(x):
        x = np.asarray(x, float)
        x = x[np.isfinite(x)]
        return {"min": float(x.min()), "median": float(np.median(x)),
                "p99": float(np.percentile(x, 99)), "max": float(x.max())} if len(x) else None

    out = {
        "command": f"python benchmarks/colour_qc.py --n {a.n} --exposure {a.exposure}",
        "n_clean": int(len(clean)), "exposure": a.exposure,
        "thresholds": {k: getattr(th, k) for k in th.__dataclass_fields__
                       if k.startswith("colour_")},
        "clean": {"colour_z": dist(clean.colour_z), "colour_chroma": dist(clean.colour_chroma),
                  "colour_p": dist(clean.colour_p),
                  "colour_coverage": dist(clean.colour_coverage),
                  "log10_colour_p": dist(np.log10(np.maximum(clean.colour_p, 1e-300)))},
        "clean_flagged": clean.colour_flags.dropna().to_dict(),
        "bad": {r.scan_id: {"status": r.status, "colour_reason": r.colour_reason,
                            "colour_z": r.colour_z, "colour_chroma": r.colour_chroma,
                            "colour_p": r.colour_p, "colour_coverage": r.colour_coverage,
                            "colour_flags": r.colour_flags}
                for r in bad.itertuples()},
        "shape_failed": sorted(res.failed) if res else None,
        "seconds_build": round(t_build, 1) if res else None,
    }
    import pandas as pd

    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(df[cols].sort_values("colour_z").to_string(index=False))
    out = _plain(out)
    print(json.dumps({k: out[k] for k in ("clean", "clean_flagged", "bad")}, indent=1))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
            fh.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
