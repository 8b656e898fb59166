"""Derive ``pipeline/data/regions.npz`` (the five blend regions) from the shipped reference.

Run once from the repository root after changing ``stages/template/regions.py``::

    python tools/derive_regions.py [--band MM] [--metric geodesic|euclidean]

Writes ``region_names`` (5,) str and ``region_weights`` (6706, 5) float32 (rows sum
to 1), plus the parameters used (``region_band_mm``, ``region_metric``).
``pipeline.reference.load_reference()`` puts these arrays into ``reference.extras``.
"""
import argparse
from pathlib import Path

import numpy as np

from pipeline.reference import data_path, load_reference
from stages.template.regions import define_regions


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--band", type=float, default=12.0, help="half-width of the overlap bands, mm")
    ap.add_argument("--metric", choices=("geodesic", "euclidean"), default="geodesic")
    args = ap.parse_args(argv)
    ref = load_reference()
    reg = define_regions(ref, band=args.band, metric=args.metric)
    out = Path(str(data_path("regions.npz")))
    np.savez_compressed(out, **reg.to_arrays(), region_band_mm=np.float64(args.band),
                        region_metric=np.asarray(args.metric))
    counts = ", ".join(f"{n} {len(i)}" for n, i in zip(reg.names, reg.vertex_ids))
    print(f"wrote {out}: {counts} vertices")


if __name__ == "__main__":
    main()
