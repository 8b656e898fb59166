"""``mfm init [FOLDER]``: write FOLDER/catalog.yaml with the settings users change."""
import os

import click

from stages.errors import InputError

from .catalog import DEFAULT_CATALOG, init_text, load_catalog
from .io import MESH_SUFFIXES


def _guess_scans(folder):
    """The scans of a new catalog: ``scans/`` when it exists, else the folder's own mesh
    files (``*.ply`` etc., the commonest suffix), else ``scans``."""
    if os.path.isdir(os.path.join(folder, "scans")):
        return "scans"
    found = {}
    for f in os.listdir(folder):
        suffix = os.path.splitext(f)[1].lower()
        if suffix in MESH_SUFFIXES:
            found[suffix] = found.get(suffix, 0) + 1
    if found:
        return f"'*{max(found, key=found.get)}'"
    return "scans"


@click.command("init")
@click.argument("folder", required=False, default=".", type=click.Path(file_okay=False))
@click.option("--scans", metavar="GLOB", help="Folder or glob of the scans, relative to "
              "FOLDER (default: FOLDER/scans, else FOLDER's own mesh files).")
@click.option("--units", type=click.Choice(["mm", "cm", "m"]), default="mm", show_default=True,
              help="Units of the scan files.")
@click.option("--force", is_flag=True, help="Overwrite an existing catalog.yaml.")
def command(folder, scans, units, force):
    """Write FOLDER/catalog.yaml (default: here): the database, the store, the
    scheduler and the parameters users change, commented. Then `mfm build` in FOLDER
    builds it. Every other parameter keeps its default (docs/parameters.md)."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, DEFAULT_CATALOG)
    if os.path.exists(path) and not force:
        raise InputError(f"{path} exists (use --force to overwrite it)")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(init_text(scans=scans or _guess_scans(folder), store="mfm.zarr", units=units))
    cat = load_catalog(path)        # what it wrote validates
    click.echo(f"mfm init: wrote {path} (scans: {cat['database']['scans']}, "
               f"store: {cat['store']})")
    return 0
