"""``mfm build``: register every scan of the catalog's database (Dask + Zarr),
then build the model and write the report."""
import click

from .build import build
from .catalog import load_catalog
from .options import stage_options, stage_overrides
from .report import report_outputs


@click.command("build")
@click.argument("catalog", required=False, type=click.Path(dir_okay=False))
@click.option("--scans", "scans", metavar="GLOB",
              help="Folder or glob of scan files (overrides database.scans).")
@click.option("--store", "store", metavar="PATH_OR_URL",
              help="Zarr store: a local path or an fsspec URL (s3://..., memory://...).")
@click.option("--scheduler", "scheduler", metavar="KIND",
              help="synchronous | threads | processes | distributed (default: a local "
                   "cluster) | tcp://HOST:PORT (an existing Dask cluster).")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Worker processes/threads (default: one per core).")
@click.option("--strict", is_flag=True, help="Exit with status 1 when any scan failed or "
                                             "was flagged, or the model/report step failed.")
@click.option("--no-report", is_flag=True, help="Do not write the data-quality report "
              "(default: catalog quality.report, else <store>.report.html beside the store).")
@click.option("--quiet", "-q", is_flag=True, help="No progress display.")
@click.option("--reference", default=None,
              help="A REF.npz from `mfm calibrate` or `mfm reference` (your own template; "
                   "overrides the catalog's reference:; "
                   "`builtin` = the shipped template). Changing it reruns landmarks onwards.")
@stage_options(with_defaults=False)
def command(catalog, scans, store, scheduler, workers, strict, no_report, quiet, reference,
            **options):
    """Build the database of CATALOG (default ./catalog.yaml) into its store.

    Without a catalog file, `mfm build --scans GLOB` builds with the defaults into
    <the scans' folder>/mfm.zarr (or --store). Every stage parameter of the catalog
    can be overridden here as --<stage>-<parameter> (docs/parameters.md lists them).

    Every scan goes through cleanup -> landmarks -> warp -> resample as Dask tasks;
    each (scan, stage) output is kept in the Zarr store with a fingerprint of its
    inputs, parameters and code version, so a rerun redoes only what changed. A
    scan that fails is recorded (see `mfm status`) and the build goes on. Ends
    with a one-line summary; exit status 0 unless --strict (1 when a scan failed
    or was flagged) or the build cannot run (2). The paths of the outputs (the
    store; the report, by default beside the store, and its CSV / Parquet table) are
    printed at the end."""
    cat = load_catalog(catalog, overrides=dict(scans=scans, store=store, scheduler=scheduler,
                                               workers=workers, reference=reference,
                                               stages=stage_overrides(options)))
    res = build(cat, echo=lambda m: click.echo(m, err=True),
                progress=False if quiet else None, no_report=no_report)
    for sid, reason in sorted(res.failed.items()):
        click.echo(f"failed: {sid} [{reason}]", err=True)
    for rej in res.rejected:
        click.echo(f"failed: {rej['scan_id']} ({rej['path']}) [{rej['reason']}]", err=True)
    if res.removed:
        click.echo(f"removed from the store: {len(res.removed)} scan(s) no longer in the "
                   "database", err=True)
    click.echo(f"store: {cat['store']}", err=True)
    if res.report:
        html, csv, parquet = report_outputs(res.report)
        click.echo(f"report: {html}", err=True)
        click.echo(f"report table: {csv}, {parquet}", err=True)
    click.echo(res.summary())
    if strict and (res.failed or res.rejected or res.flagged or res.hook_errors):
        return 1
    return 0
