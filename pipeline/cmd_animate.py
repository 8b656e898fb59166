"""``mfm animate FACE.ply --expression NAME=WEIGHT ... --out OUT.ply [--strip PNG]``.

Applies the 53 ICT expression blendshapes (shipped with the reference) to any face
on the reference topology (a registered face, a fit reconstruction, a model
sample), scaled and turned by the similarity reference -> face. ``--list`` prints
the names.

With ``--model STORE`` the expressions are the store's expression model (learned from
its scans with metadata, on its own template): ``--expression smile=1`` adds the mean
smile offset of its subjects; ``--from SCAN`` adds the expression of another scan (a scan
id of the store, a face on its template, or a scan file), found by the joint fit of
identity + expression (:mod:`stages.applications._expression`).
"""
import difflib
import os

import click
import numpy as np

from pipeline.appcli import (check_topology, draw_faces, load_model, prepare_scan,
                             to_reference_frame)
from pipeline.cmd_fit import fit_prepared_expression
from pipeline.io import read_mesh, units_scale, vertex_colours_u8, write_ply
from pipeline.modelbuild._expression import load_expression_model
from pipeline.reference import builtin_reference, load_blendshapes
from pipeline.store import open_store, read_stage
from stages.applications import animate, apply_offset, expression_weights, fit_expression
from stages.errors import InputError


def _parse(specs):
    out = []
    for s in specs:
        name, sep, w = s.partition("=")
        if not sep or not name.strip():
            raise InputError(f"--expression {s!r}: expected NAME=WEIGHT, e.g. jawOpen=0.5")
        try:
            out.append((name.strip(), float(w)))
        except ValueError:
            raise InputError(f"--expression {s!r}: weight {w!r} is not a number")
    return out



def _need(face, out):
    """InputError unless FACE and --out are given (the --list path needs neither)."""
    if face is None:
        raise InputError("FACE.ply is required (or use --list)")
    if out is None:
        raise InputError("--out OUT.ply is required")


def _read_face_on(face, units, n_vertices, faces, need, why, hint):
    """The face file's (vertices (V, 3) mm, faces) when it is on the topology of
    ``n_vertices`` / ``faces`` (a vertex-only file passes); else one InputError line."""
    v, f = read_mesh(face, units=units)
    if len(v) != n_vertices or (len(f) and (f.shape != faces.shape
                                            or not np.array_equal(f, faces))):
        raise InputError(f"{face}: {need} ({n_vertices} vertices, {len(faces)} triangles"
                         f"{': ' + why if why else ''}), not one with {len(v)} vertices and "
                         f"{len(f)} triangles ({hint})")
    return v, f

@click.command(name="animate")
@click.argument("face", required=False, type=click.Path(dir_okay=False))
@click.option("--expression", "-e", "expressions", multiple=True, metavar="NAME=WEIGHT",
              help="Blendshape and weight in [0, 1]; repeat for several.")
@click.option("--out", "out", type=click.Path(dir_okay=False), help="Animated face (PLY).")
@click.option("--strip", "strip", type=click.Path(dir_okay=False), default=None,
              help="Also draw a row of frames (weights ramped from 0 to the given ones) into this PNG.")
@click.option("--frames", type=click.IntRange(2, 12), default=5, show_default=True,
              help="Frames in the --strip row.")
@click.option("--units", type=click.Choice(["mm", "cm", "m"]), default="mm", show_default=True,
              help="Units of FACE's coordinates (OUT is written in the same units).")
@click.option("--list", "list_", is_flag=True, help="List the expression names and exit.")
@click.option("--model", "store", default=None,
              help="The store of `mfm build` with an expression model (from scans with "
                   "metadata): --expression takes its named expressions (smile=1 is the mean "
                   "smile of its subjects) on the store's own template, not the ICT blendshapes.")
@click.option("--from", "source", default=None, metavar="SCAN",
              help="With --model: transfer the expression of SCAN (a scan id of the store, a face "
                   "on its template, or a scan file, fitted with identity + expression) onto FACE.")
def command(face, expressions, out, strip, frames, units, list_, store, source):
    """Apply ICT expression blendshapes to FACE (a face on the reference topology), or with
    --model the expressions learned from the store's scans (any template)."""
    if store is not None or source is not None:
        return _learned(face, expressions, out, strip, frames, units, list_, store, source)
    names, modes = load_blendshapes()
    if list_:
        click.echo("\n".join(str(n) for n in names))
        return
    _need(face, out)
    if not expressions:
        raise InputError("give at least one --expression NAME=WEIGHT (`mfm animate --list`)")
    w = expression_weights(names, _parse(expressions))
    ref = builtin_reference()           # the blendshapes are on the ICT topology
    scale = units_scale(units)
    v, f = _read_face_on(face, units, ref.n_vertices, ref.faces,
                         "mfm animate needs a face on the ICT topology of the built-in "
                         "reference", "the blendshapes are defined on it",
                         "a face on your own template: use --model STORE")
    tri = f if len(f) else ref.faces
    moved = animate(v, ref.vertices, modes, w)
    write_ply(out, moved / scale, tri, vertex_colors=vertex_colours_u8(face, len(v)),
              comment="mfm animate: " + " ".join(expressions))
    msg = f"{face}: {int(np.count_nonzero(w))} expression(s) applied -> {out}"
    if strip:
        ts = np.linspace(0.0, 1.0, frames)
        seq = np.stack([animate(v, ref.vertices, modes, t * w) for t in ts])
        seq = np.stack([to_reference_frame(x, ref.vertices) for x in seq])
        draw_faces(strip, seq, tri, titles=[f"t = {t:.2f}" for t in ts],
                   suptitle=", ".join(expressions))
        msg += f", strip of {frames} frames -> {strip}"
    click.echo(msg)


MAX_WEIGHT = 3.0   # a learned expression's weight: 1 = its mean, within +-3 of it


def _learned_weights(expr, specs):
    """{label: weight} of the learned model's labels (InputError: unknown, not finite,
    |w| > MAX_WEIGHT)."""
    out = {}
    for name, w in _parse(specs):
        if name not in expr.labels:
            close = difflib.get_close_matches(name, expr.labels, n=3, cutoff=0.5)
            raise InputError(f"unknown expression {name!r}: the store's expression model has "
                             f"{', '.join(expr.labels)}"
                             + (f" (did you mean {', '.join(close)}?)" if close else ""))
        if not (np.isfinite(w) and abs(w) <= MAX_WEIGHT):
            raise InputError(f"expression {name}: weight {w:g} is outside "
                             f"[-{MAX_WEIGHT:g}, {MAX_WEIGHT:g}]")
        out[name] = out.get(name, 0.0) + w
    return out


def _source_offset(source, store, model, expr, reference, units):
    """The expression offset (V, 3) of SCAN (model frame) and a one-line description."""
    if not os.path.exists(source):
        try:
            a, _ = read_stage(open_store(store, mode="r"), source, "resample",
                              names=["registered", "valid"])
        except Exception:
            raise InputError(f"--from {source!r}: neither a file nor a registered scan of "
                             f"{store!r}")
        f = fit_expression(model, expr, np.asarray(a["registered"], float),
                           np.asarray(a["valid"], bool))
        return f.offset, f"registered scan {source}"
    v, tri = read_mesh(source, units=units)
    if len(v) == model.n_vertices and (not len(tri) or np.array_equal(tri, model.faces)):
        return fit_expression(model, expr, v).offset, f"face {source}"
    sc = prepare_scan(source, units, reference=reference)
    return fit_prepared_expression(model, expr, sc).offset, f"scan {source} (surface fit)"


def _learned(face, expressions, out, strip, frames, units, list_, store, source):
    """``mfm animate --model STORE``: the store's learned expressions on its template."""
    if store is None:
        raise InputError("--from SCAN needs --model STORE (its expression model)")
    model = load_model(store)
    reference = check_topology(model, store)
    expr = load_expression_model(store)
    if expr is None:
        raise InputError(f"the store {store!r} has no expression model (build it from scans "
                         "with metadata: database.metadata with subject and expression, a "
                         "neutral and an expression scan of a subject)")
    if list_:
        click.echo("\n".join(f"{lab} ({n} scans)" for lab, n in
                              zip(expr.labels, expr.label_counts)))
        return
    _need(face, out)
    if not expressions and source is None:
        raise InputError("give --expression NAME=WEIGHT (`mfm animate --model STORE --list`) "
                         "or --from SCAN")
    weights = _learned_weights(expr, expressions)
    scale = units_scale(units)
    v, f = _read_face_on(face, units, model.n_vertices, model.faces,
                         "a face on the store's template is needed", None, "e.g. from mfm fit")
    offset = np.zeros((model.n_vertices, 3))
    for lab, w in weights.items():
        offset += w * expr.label_offset(lab)
    what = [f"{lab}={w:g}" for lab, w in weights.items()]
    if source is not None:
        d, desc = _source_offset(source, store, model, expr, reference, units)
        offset += d
        what.append(f"the expression of {desc}")
    frame = model.mean_face()
    moved = apply_offset(v, offset, frame)
    tri = f if len(f) else model.faces
    write_ply(out, moved / scale, tri, vertex_colors=vertex_colours_u8(face, len(v)),
              comment="mfm animate (learned): " + "; ".join(what))
    msg = f"{face}: {', '.join(what)} applied -> {out}"
    if strip:
        ts = np.linspace(0.0, 1.0, frames)
        seq = np.stack([to_reference_frame(apply_offset(v, offset, frame, strength=t),
                                           reference.vertices) for t in ts])
        draw_faces(strip, seq, tri, titles=[f"t = {t:.2f}" for t in ts], suptitle="; ".join(what))
        msg += f", strip of {frames} frames -> {strip}"
    click.echo(msg)
