"""``mfm register SCAN --out DIR``: register one scan file to the reference topology.

Runs cleanup -> landmarks -> warp -> resample (:func:`stages.registration.register.register`)
and writes

- ``DIR/registered.ply``: the registered vertices in reference order (6706 for the
  built-in reference, the template's own with ``--reference REF.npz``), in the
  scan's own frame and units, with the reference triangles (missing vertices
  filled from the inverse warp, flagged in the npz);
- ``DIR/registration.npz`` (arrays in **mm**, scan frame): ``registered`` (V,3),
  ``valid`` (V,), ``triangle`` (V,) (into the *cleaned* scan's faces, -1 = missing),
  ``barycentric`` (V,3), ``landmarks`` (68,3), ``landmark_residual`` (68,),
  ``transforms`` (70,4,4) = [rigid, affine, 68 local affines], and the same as
  ``rigid`` (4,4), ``affine`` (4,4), ``local`` (68,4,4); ``timings`` (4,) seconds
  of cleanup, landmarks, warp, resample. A scan above ``cleanup.max_vertices`` is
  registered on its working copy and its points are then moved onto the scan
  itself: ``triangle``/``barycentric`` index the scan file's own faces (-1 / 0 for
  a valid vertex not within ``cleanup.scan_tolerance_mm`` of it, which keeps the
  working copy's point), with ``on_scan`` (V,), ``work_triangle`` (V,) and
  ``work_barycentric`` (V,3) (the hit on the cleaned working copy), as ``mfm export``;
- ``DIR/landmarks.csv``: index, name, x, y, z (scan units), residual; with a reference
  of ``mfm calibrate`` that carries the user's own points, those follow the 68 with
  their names (no index, no residual), and ``registration.npz`` has them as
  ``user_landmarks`` (U,3) mm and ``user_landmark_names`` (U,).

Every stage parameter is an option ``--<stage>-<parameter>`` generated from the
stage table's parameter classes (:func:`pipeline.options.stage_options`), with the same
default as the catalog.
"""
import csv
import os
import time

import click
import numpy as np

from pipeline.io import read_mesh, units_scale, write_ply
from pipeline.options import reference_option, stage_options, stage_overrides, units_option
from pipeline.reference import read_reference
from stages.errors import InputError, ScanError
from stages.registration.register import RegistrationParams, register
from stages.template.reference import user_landmark_points


def write_outputs(out, reg, reference, scale, stem):
    """Write registered.ply, registration.npz and landmarks.csv into ``out``.

    ``scale`` converts the scan's units to mm (outputs in scan units are divided by it)."""
    os.makedirs(out, exist_ok=True)
    write_ply(os.path.join(out, "registered.ply"), reg.registered / scale, reference.faces,
              comment=f"mfm registration of {stem}: reference topology, scan frame and units")
    own_names, own = user_landmark_points(reference, reg.registered)
    arrays = reg.arrays()
    if len(own_names):          # the user's own points (mfm calibrate), mm, scan frame
        arrays.update(user_landmarks=own, user_landmark_names=own_names)
    tmp = os.path.join(out, f".registration.{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, os.path.join(out, "registration.npz"))
    write_landmarks_csv(os.path.join(out, "landmarks.csv"), reference.landmark_names,
                        reg.landmarks / scale, reg.landmark_residual, own_names, own / scale)


def write_landmarks_csv(path, names, points, residual, own_names=(), own_points=None):
    """``index,name,x,y,z,residual``: the 68 (index 0-67), then the user's own points of a
    calibrated reference (:func:`stages.template.reference.user_landmark_points`: no
    index, no residual; taken on the registered face), in the points' units."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["index", "name", "x", "y", "z", "residual"])
        for i, (name, p, r) in enumerate(zip(names, points, residual)):
            w.writerow([i, str(name), f"{p[0]:.6f}", f"{p[1]:.6f}", f"{p[2]:.6f}", f"{r:.6f}"])
        for name, p in zip(own_names, np.zeros((0, 3)) if own_points is None else own_points):
            w.writerow(["", str(name), f"{p[0]:.6f}", f"{p[1]:.6f}", f"{p[2]:.6f}", ""])


@click.command(name="register")
@click.argument("scan", type=click.Path(dir_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Output folder (created).")
@units_option
@reference_option
@stage_options(with_defaults=True)
def command(scan, out, units, reference, **options):
    """Register one scan (PLY, OBJ, STL, OFF, GLB) to the reference topology.

    Writes OUT/registered.ply, OUT/registration.npz and OUT/landmarks.csv."""
    stem = os.path.splitext(os.path.basename(scan))[0]
    d = stage_overrides(options)
    try:
        params = RegistrationParams.from_dict({k: v for k, v in d.items()
                                               if k in RegistrationParams.__dataclass_fields__})
    except (ValueError, TypeError) as exc:
        raise InputError(f"bad stage parameter: {exc}")
    ref = read_reference(reference)
    t0 = time.perf_counter()
    try:
        vertices, faces = read_mesh(scan, units=units)
        reg = register(vertices, faces, ref, params)
    except ScanError as exc:
        raise exc.with_scan(stem)
    write_outputs(out, reg, ref, units_scale(units), stem)
    t = reg.timings
    click.echo(f"{stem}: {int(reg.valid.sum())}/{len(reg.valid)} vertices valid "
               f"({100 * reg.coverage:.1f}%), landmark residual median "
               f"{np.median(reg.landmark_residual):.2f} mm; "
               + ", ".join(f"{s} {t[s]:.2f}s" for s in t)
               + f"; total {time.perf_counter() - t0:.2f}s -> {out}")
