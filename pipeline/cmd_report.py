"""``mfm report``: the data-quality report of a build (HTML, CSV, Parquet)."""
import os

import click

from stages.errors import InputError

from .cmd_status import open_from
from .reference import store_reference
from .report import apply_colour_quality, apply_quality_flags, report_path, write_report
from .store import list_scans, open_store


@click.command("report")
@click.argument("catalog", required=False, type=click.Path(dir_okay=False))
@click.option("--store", "store", metavar="PATH_OR_URL", help="The build's Zarr store "
              "(overrides the catalog's; without a catalog, the store alone).")
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="The HTML file to write; report.csv/.parquet go beside it "
                   "[default: catalog quality.report, else <store>.report.html beside the store "
                   "(data/faces.zarr -> data/faces.report.html)].")
@click.option("--flags/--no-flags", "flags", default=True, show_default=True,
              help="First compute the QC signals and flags of scans whose stored signals are "
                   "missing or stale (thresholds: catalog quality:); writes to the store.")
def command(catalog, store, out, flags):
    """Write the data-quality report of the build of CATALOG (default ./catalog.yaml):
    one self-contained HTML file (summary, per-scan table: paginated, sortable, filterable;
    histograms, the reference coloured by missing data, per-landmark residuals, failure reasons, model
    renders, thumbnails of failed and flagged scans), plus report.csv and report.parquet."""
    cat, root = open_from(catalog, store, mode="r")   # never creates a store
    if flags:
        root = open_store(cat["store"] if cat is not None else store, mode="a")
    if out is None:
        out = str(report_path(cat, None if cat is not None else store))
    if os.path.isdir(out):
        raise InputError(f"--out {out!r} is a folder; give the HTML file's path")
    ref = store_reference(root)                     # the template the store was built with
    if flags:
        apply_quality_flags(root, cat, list_scans(root), reference=ref)
        apply_colour_quality(root, list_scans(root))
    try:
        path = write_report(root, cat, out, reference=ref)
    except OSError as exc:
        raise InputError(f"cannot write the report to {out!r}: {exc.strerror or exc}")
    click.echo(f"mfm report: wrote {path} (+ {path.with_suffix('.csv').name}, "
               f"{path.with_suffix('.parquet').name})")
    return 0
