"""``mfm status``: one row per scan of a build."""
import click


def open_from(catalog, store, mode="r"):
    """(catalog or None, root) from the command line's CATALOG and --store.

    - CATALOG given: that catalog (``--store`` replaces its store);
    - ``--store`` alone: that store, and the catalog its last build recorded
      (:func:`pipeline.status.store_catalog`; None for a store without one),
      never the ``catalog.yaml`` of the current folder;
    - neither: ``./catalog.yaml`` and its store."""
    from .catalog import load_catalog
    from .status import store_catalog
    from .store import open_store

    if catalog is not None or store is None:
        cat = load_catalog(catalog, overrides=dict(store=store))
        return cat, open_store(cat["store"], mode=mode)
    root = open_store(store, mode=mode)
    return store_catalog(root, store), root


@click.command("status")
@click.argument("catalog", required=False, type=click.Path(dir_okay=False))
@click.option("--store", "store", metavar="PATH_OR_URL", help="The build's Zarr store. "
              "Alone: that store and the scans it was built from, whatever the current "
              "folder; with CATALOG: replaces the catalog's store.")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list of rows.")
def command(catalog, store, as_json):
    """One row per scan of the build of CATALOG (default ./catalog.yaml), or of the
    store --store alone (the scans it was built from, whatever the current folder):
    scan_id, status (ok / failed / flagged / pending), the last stage done, the
    reason, seconds per stage."""
    import json

    import pandas as pd

    from .status import counts, scan_table

    if catalog is None and store is not None:
        # the store alone: the catalog its build recorded adds no rows (its scans are the
        # store's ``scans`` attrs), so it is not read (nor the catalog code imported)
        from .store import open_store
        cat, root = None, open_store(store, mode="r")
    else:
        cat, root = open_from(catalog, store)
    table = scan_table(root, cat)
    if as_json:
        rows = [{k: (None if (isinstance(v, float) and pd.isna(v)) or v is pd.NA else v)
                 for k, v in r.items()} for r in table.to_dict(orient="records")]
        click.echo(json.dumps(rows, indent=1))
        return 0
    show = table[["scan_id", "status", "last_stage", "reason"]
                 + [c for c in table.columns if c.startswith("seconds_")]].copy()
    show.columns = [c.replace("seconds_", "s_") for c in show.columns]
    with pd.option_context("display.max_rows", None, "display.width", 200):
        click.echo(show.to_string(index=False, na_rep="-", float_format=lambda x: f"{x:.2f}")
                   if len(show) else "no scans in the store")
    c = counts(table)
    click.echo(", ".join(f"{v} {k}" for k, v in c.items()))
    return 0
