"""``mfm export``: registered faces or the model out of a build's store."""
import os

import click
import numpy as np

from stages.register import STAGES, Registration

from .cmd_status import open_from
from .modelbuild import export_model
from .scheduler import Progress
from .status import scan_table
from .store import read_stage, stage_attrs


def registration_from_store(root, scan_id):
    """The scan's :class:`stages.register.Registration` rebuilt from its store arrays."""
    c, ca = read_stage(root, scan_id, "cleanup", ["vertices", "faces"])
    lm, la = read_stage(root, scan_id, "landmarks")
    r, ra = read_stage(root, scan_id, "resample")
    secs = {s: float(a.get("seconds", np.nan)) for s, a in
            (("cleanup", ca), ("landmarks", la), ("resample", ra))}
    secs["warp"] = float((stage_attrs(root, scan_id, "warp") or {}).get("seconds", np.nan))
    return Registration(
        registered=r["registered"], valid=r["valid"], triangle=r["triangle"],
        barycentric=r["barycentric"], distance=r["distance"], landmarks=lm["landmarks"],
        landmark_residual=lm["residual"], landmark_confidence=lm["confidence"],
        rigid=lm["rigid"], affine=lm["affine"], local=lm["local"],
        cleaned_vertices=c["vertices"], cleaned_faces=c["faces"],
        removed=dict(ca.get("removed") or {}), timings={s: secs[s] for s in STAGES})


def export_registered(root, out, progress=None):
    """Write ``<out>/<scan_id>.npz`` (the keys of ``mfm register``'s registration.npz)
    for every finished (ok or flagged) scan; returns the ids written."""
    table = scan_table(root)
    ids = table.loc[table["status"].isin(["ok", "flagged"]), "scan_id"].tolist()
    os.makedirs(out, exist_ok=True)
    bar = Progress(len(ids), label="mfm export", enabled=progress, unit="scan")
    for sid in ids:
        arrays = registration_from_store(root, sid).arrays()
        tmp = os.path.join(out, f".{sid}.{os.getpid()}.npz")
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, os.path.join(out, f"{sid}.npz"))
        bar.update()
    bar.close()
    return ids


@click.command("export")
@click.argument("catalog", required=False, type=click.Path(dir_okay=False))
@click.option("--store", "store", metavar="PATH_OR_URL", help="The build's Zarr store.")
@click.option("--what", type=click.Choice(["registered", "model"]), required=True,
              help="registered: one <scan_id>.npz per finished scan; model: model.npz and "
                   "PLY meshes of the mean and modes.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Output folder (created).")
def command(catalog, store, what, out):
    """Export registered faces or the model from the build of CATALOG."""
    _, root = open_from(catalog, store)
    if what == "registered":
        ids = export_registered(root, out)
        click.echo(f"wrote {len(ids)} registered face(s) to {out}")
        return 0
    written = export_model(root, out)
    click.echo(f"wrote the model to {out}" + (f" ({len(written)} files)"
                                                if isinstance(written, (list, tuple)) else ""))
    return 0
