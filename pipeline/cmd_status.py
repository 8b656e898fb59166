"""``mfm status``: one row per scan of a build."""
import json

import click


def open_from(catalog, store, mode="r", metadata=False):
    """(catalog or None, root) from the command line's CATALOG and --store.

    - CATALOG given: that catalog (``--store`` replaces its store);
    - ``--store`` alone: that store, and the catalog its last build recorded
      (:func:`pipeline.status.store_catalog`; None for a store without one),
      never the ``catalog.yaml`` of the current folder;
    - neither: ``./catalog.yaml`` and its store.

    ``metadata``: the store read-only for its attrs and index only
    (:func:`pipeline.store.open_metadata`: a local one without importing zarr)."""
    from .catalog import load_catalog  # lazy: catalog -> scipy (1 s), not for --store
    from .status import store_catalog  # lazy: numpy (0.2 s), not for `--help`
    from .store import open_metadata, open_store  # lazy: numpy, as above

    def opened(url):
        return open_metadata(url) if metadata else open_store(url, mode=mode)
    if catalog is not None or store is None:
        cat = load_catalog(catalog, overrides=dict(store=store))
        return cat, opened(cat["store"])
    root = opened(store)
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
    from .status import counts, scan_records  # lazy: numpy (0.2 s), not for `--help`

    if catalog is None and store is not None:
        # the store alone: the catalog its build recorded adds no rows (its scans are the
        # store's ``scans`` attrs), so it is not read (nor the catalog code imported)
        from .store import open_metadata  # lazy: numpy, as above
        cat, root = None, open_metadata(store)
    else:
        cat, root = open_from(catalog, store, metadata=True)
    rows = scan_records(root, cat)
    if as_json:
        click.echo(json.dumps([{k: (None if isinstance(v, float) and v != v else v)
                                for k, v in r.items()} for r in rows], indent=1))
        return 0
    click.echo(format_rows(rows) if rows else "no scans in the store")
    c = counts(rows)
    click.echo(", ".join(f"{v} {k}" for k, v in c.items()))
    return 0


def format_rows(rows):
    """The text table of ``mfm status``: scan_id, status, last_stage, reason (subject
    and expression when any scan has them) and the seconds per stage (``s_<stage>``, two
    decimals), right-justified columns one space apart, ``-`` for a blank: the text
    pandas' ``to_string(index=False)`` gave, without importing pandas (10,000 rows in a
    few hundredths of a second)."""
    meta = [k for k in ("subject", "expression") if any(r.get(k) for r in rows)]
    keys = ["scan_id", "status", "last_stage", "reason"] + meta + [
        k for k in rows[0] if k.startswith("seconds_")]
    cols = []
    for k in keys:
        head, number = k.replace("seconds_", "s_"), k.startswith("seconds_")
        if number:
            cells = ["-" if v != v else f"{v:.2f}" for v in (r[k] for r in rows)]
        else:
            cells = ["-" if v is None or v != v else str(v) for v in (r[k] for r in rows)]
        # a number column's header gets one more space (pandas' room for a sign)
        width = max(len(head) + number, max(map(len, cells)))
        cols.append([head.rjust(width)] + [c.rjust(width) for c in cells])
    return "\n".join(" ".join(line) for line in zip(*cols))
