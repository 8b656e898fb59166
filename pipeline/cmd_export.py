"""``mfm export``: registered faces or the model out of a build's store.

``--what registered`` writes ``<scan_id>.npz`` per finished scan with the keys of
``mfm register``'s ``registration.npz`` (mm, scan frame); with a reference that carries
the user's own points (``mfm calibrate``) also their ``user_landmarks`` /
``user_landmark_names`` and ``<scan_id>.landmarks.csv`` (the 68, then the own points). ``triangle`` +
``barycentric`` locate each valid registered vertex on a mesh, which depends on how
the scan was cleaned:

- a scan of at most ``cleanup.max_vertices`` vertices: the cleaned scan (the store's
  ``cleanup/vertices``/``faces``), ``triangle`` -1 exactly where ``valid`` is False;
- a scan above it (cleaned as its working copy, ``stages.registration.workcopy``): the scan *file*
  as read (its faces in file order). A valid vertex whose point was not found on the
  full-resolution scan within ``cleanup.scan_tolerance_mm`` keeps the working copy's
  position in ``registered`` and has ``triangle`` -1, ``barycentric`` 0; such an npz
  has three more keys: ``on_scan`` (V,) bool (``triangle`` >= 0), and
  ``work_triangle`` (V,) / ``work_barycentric`` (V,3), the hit on the cleaned working
  copy (``cleanup/faces``; -1 where not valid).
"""
import os

import click
import numpy as np

from stages.registration.register import STAGES, Registration
from stages.template.reference import user_landmark_points

from .cmd_register import write_landmarks_csv
from .cmd_status import open_from
from .modelbuild import export_model
from .reference import store_reference
from .scheduler import Progress
from .status import scan_table
from .store import read_stage, stage_attrs

def registration_from_store(root, scan_id):
    """The scan's :class:`stages.registration.register.Registration` rebuilt from its store arrays.

    Its ``triangle``/``barycentric`` index ``cleaned_faces`` (the store's
    ``cleanup/faces``; -1 where not valid) for every scan: for a working-copy scan
    they are the working copy's hit (``resample/work_triangle``), while
    ``registered`` is that point moved onto the full-resolution scan (within
    ``cleanup.scan_tolerance_mm``) and ``scan_triangle``/``scan_barycentric``/
    ``on_scan`` locate it in the scan file's faces (as :func:`stages.registration.register.register`)."""
    c, ca = read_stage(root, scan_id, "cleanup", ["vertices", "faces"])
    lm, la = read_stage(root, scan_id, "landmarks")
    r, ra = read_stage(root, scan_id, "resample")
    secs = {s: float(a.get("seconds", np.nan)) for s, a in
            (("cleanup", ca), ("landmarks", la), ("resample", ra))}
    secs["warp"] = float((stage_attrs(root, scan_id, "warp") or {}).get("seconds", np.nan))
    work = "work_triangle" in r          # working copy: resample/triangle is into the file
    return Registration(
        registered=r["registered"], valid=r["valid"],
        triangle=r["work_triangle"] if work else r["triangle"],
        barycentric=r["work_barycentric"] if work else r["barycentric"],
        distance=r["distance"], landmarks=lm["landmarks"],
        landmark_residual=lm["residual"], landmark_confidence=lm["confidence"],
        rigid=lm["rigid"], affine=lm["affine"], local=lm["local"],
        cleaned_vertices=c["vertices"], cleaned_faces=c["faces"],
        removed=dict(ca.get("removed") or {}), timings={s: secs[s] for s in STAGES},
        scan_triangle=r["triangle"] if work else None,
        scan_barycentric=r["barycentric"] if work else None,
        on_scan=r["on_scan"] if work else None)


def registered_arrays(root, scan_id):
    """The arrays of ``<scan_id>.npz`` (module docstring): the Registration's
    :meth:`~stages.registration.register.Registration.arrays` (for a working-copy scan
    ``triangle``/``barycentric`` into the scan file's faces, -1 / 0 where ``on_scan``
    is False, and ``on_scan``, ``work_triangle``, ``work_barycentric``)."""
    return registration_from_store(root, scan_id).arrays()


def export_registered(root, out, progress=None):
    """Write ``<out>/<scan_id>.npz`` (:func:`registered_arrays`) for every finished (ok
    or flagged) scan; returns the ids written. With a reference of ``mfm calibrate``
    that carries the user's own points, each npz also has them as ``user_landmarks``
    (U,3) mm and ``user_landmark_names`` (U,), taken on the registered face (each
    point's reference triangle + barycentric), and ``<out>/<scan_id>.landmarks.csv``
    (as ``mfm register``'s landmarks.csv, mm) lists them after the 68."""
    table = scan_table(root)
    ids = table.loc[table["status"].isin(["ok", "flagged"]), "scan_id"].tolist()
    os.makedirs(out, exist_ok=True)
    ref = store_reference(root)
    bar = Progress(len(ids), label="mfm export", enabled=progress, unit="scan")
    for sid in ids:
        arrays = registered_arrays(root, sid)
        names, own = user_landmark_points(ref, arrays["registered"])
        if len(names):
            arrays.update(user_landmarks=own, user_landmark_names=names)
            write_landmarks_csv(os.path.join(out, f"{sid}.landmarks.csv"), ref.landmark_names,
                                arrays["landmarks"], arrays["landmark_residual"], names, own)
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
                   "PLY meshes of the mean and modes (and the colour and expression models, "
                   "when the store has them).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Output folder (created).")
def command(catalog, store, what, out):
    """Export registered faces or the model from the build of CATALOG.

    \b
    --what registered: OUT/<scan_id>.npz, the keys of `mfm register`'s
    registration.npz (mm, scan frame). triangle + barycentric index the
    cleaned scan's faces (store cleanup/faces; -1 = not valid), except for a
    scan above cleanup.max_vertices (cleaned as its working copy): there they
    index the scan FILE's faces, and a valid vertex not found on the file within
    cleanup.scan_tolerance_mm has triangle -1 (its `registered` is the working
    copy's point); its npz adds on_scan (V,) bool and work_triangle /
    work_barycentric into cleanup/faces."""
    _, root = open_from(catalog, store)
    if what == "registered":
        ids = export_registered(root, out)
        click.echo(f"wrote {len(ids)} registered face(s) to {out}")
        return 0
    written = export_model(root, out)
    click.echo(f"wrote the model to {out}" + (f" ({len(written)} files)"
                                                if isinstance(written, (list, tuple)) else ""))
    return 0
