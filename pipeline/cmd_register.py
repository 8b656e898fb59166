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
- ``DIR/landmarks.csv``: index, name, x, y, z (scan units), residual.

Every stage parameter is an option ``--<stage>-<parameter>`` generated from the
stage's parameter dataclass, with the same default as the catalog.
"""
import csv
import dataclasses
import os
import time

import click
import numpy as np
from pipeline.options import reference_option, units_option


def _attribute_docs(cls):
    """{field: first sentence} from the numpydoc ``Attributes`` section of a dataclass."""
    import inspect
    import re

    doc = inspect.getdoc(cls) or ""
    out, name = {}, None
    for line in doc.splitlines():
        m = re.match(r"^(\w+) : ", line)
        if m:
            name = m.group(1)
            out[name] = ""
        elif name and line.startswith("    ") and line.strip():
            out[name] = (out[name] + " " + line.strip()).strip()
        elif not line.strip():
            name = None
    return {k: v.split(". ")[0].rstrip(".") for k, v in out.items() if v}


def _option_specs():
    """(option name, stage, field, click kwargs) for every stage parameter."""
    from stages.registration.register import PARAM_CLASSES, STAGES

    specs = []
    for stage in STAGES:
        cls = PARAM_CLASSES[stage]
        docs = _attribute_docs(cls)
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
            name = f"--{stage}-{f.name.replace('_', '-')}"
            what = docs.get(f.name, f.name)
            help_ = f"{stage}: {what} [default: {default!r}]"
            if isinstance(default, bool):
                kw = dict(default=default, show_default=False, help=help_)
                decl = f"{name}/--{stage}-no-{f.name.replace('_', '-')}"
            elif isinstance(default, (tuple, list)):
                kw = dict(default=tuple(default), nargs=len(default),
                          type=type(default[0]) if default else float, help=help_)
                decl = name
            elif isinstance(default, (int, float, str)):
                kw = dict(default=default, type=type(default), help=help_)
                decl = name
            else:  # None or other types: a YAML value
                kw = dict(default=None, type=str, help=help_ + " YAML value.")
                decl = name
            specs.append((decl, stage, f.name, kw))
    return specs


def _add_stage_options(fn):
    for decl, stage, fname, kw in reversed(_option_specs()):
        fn = click.option(decl, f"{stage}__{fname}", **kw)(fn)
    return fn


def write_outputs(out, reg, reference, scale, stem):
    """Write registered.ply, registration.npz and landmarks.csv into ``out``.

    ``scale`` converts the scan's units to mm (outputs in scan units are divided by it)."""
    from pipeline.io import write_ply

    os.makedirs(out, exist_ok=True)
    write_ply(os.path.join(out, "registered.ply"), reg.registered / scale, reference.faces,
              comment=f"mfm registration of {stem}: reference topology, scan frame and units")
    tmp = os.path.join(out, f".registration.{os.getpid()}.npz")
    np.savez_compressed(tmp, **reg.arrays())
    os.replace(tmp, os.path.join(out, "registration.npz"))
    with open(os.path.join(out, "landmarks.csv"), "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["index", "name", "x", "y", "z", "residual"])
        for i, (name, p, r) in enumerate(zip(reference.landmark_names, reg.landmarks / scale,
                                             reg.landmark_residual)):
            w.writerow([i, str(name), f"{p[0]:.6f}", f"{p[1]:.6f}", f"{p[2]:.6f}", f"{r:.6f}"])


@click.command(name="register")
@click.argument("scan", type=click.Path(dir_okay=False))
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Output folder (created).")
@units_option
@reference_option
@_add_stage_options
def command(scan, out, units, reference, **stage_options):
    """Register one scan (PLY, OBJ, STL, OFF, GLB) to the reference topology.

    Writes OUT/registered.ply, OUT/registration.npz and OUT/landmarks.csv."""
    import yaml

    from pipeline.io import read_mesh, units_scale
    from pipeline.reference import read_reference
    from stages.errors import InputError, ScanError
    from stages.registration.register import RegistrationParams, register

    stem = os.path.splitext(os.path.basename(scan))[0]
    d = {}
    yaml_fields = {(s, f) for decl, s, f, kw in _option_specs() if kw["default"] is None}
    for key, value in stage_options.items():
        stage, name = key.split("__", 1)
        if value is None:
            continue  # keep the dataclass default
        if (stage, name) in yaml_fields:
            value = yaml.safe_load(value)
        d.setdefault(stage, {})[name] = list(value) if isinstance(value, tuple) else value
    try:
        params = RegistrationParams.from_dict(d)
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
