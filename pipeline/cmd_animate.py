"""``mfm animate FACE.ply --expression NAME=WEIGHT ... --out OUT.ply [--strip PNG]``.

Applies the 53 ICT expression blendshapes (shipped with the reference) to any face
on the reference topology (a registered face, a fit reconstruction, a model
sample), scaled and turned by the similarity reference -> face. ``--list`` prints
the names.
"""
import click


def _parse(specs):
    from stages.errors import InputError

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
def command(face, expressions, out, strip, frames, units, list_):
    """Apply ICT expression blendshapes to FACE (a face on the reference topology)."""
    import numpy as np

    from pipeline.io import read_mesh, units_scale, write_ply
    from pipeline.reference import builtin_reference, load_blendshapes
    from stages.applications import animate, expression_weights
    from stages.errors import InputError

    names, modes = load_blendshapes()
    if list_:
        click.echo("\n".join(str(n) for n in names))
        return
    if face is None:
        raise InputError("FACE.ply is required (or use --list)")
    if out is None:
        raise InputError("--out OUT.ply is required")
    if not expressions:
        raise InputError("give at least one --expression NAME=WEIGHT (`mfm animate --list`)")
    w = expression_weights(names, _parse(expressions))
    ref = builtin_reference()           # the blendshapes are on the ICT topology
    scale = units_scale(units)
    v, f = read_mesh(face, units=units)
    if len(v) != ref.n_vertices or (len(f) and (f.shape != ref.faces.shape
                                                or not np.array_equal(f, ref.faces))):
        raise InputError(f"{face}: mfm animate needs a face on the ICT topology of the built-in "
                         f"reference ({ref.n_vertices} vertices, {len(ref.faces)} triangles: the "
                         f"blendshapes are defined on it), not one with {len(v)} vertices and "
                         f"{len(f)} triangles (a face on your own template cannot be animated)")
    tri = f if len(f) else ref.faces
    moved = animate(v, ref.vertices, modes, w)
    write_ply(out, moved / scale, tri, comment="mfm animate: " + " ".join(expressions))
    msg = f"{face}: {int(np.count_nonzero(w))} expression(s) applied -> {out}"
    if strip:
        from pipeline.appcli import draw_faces, to_reference_frame

        ts = np.linspace(0.0, 1.0, frames)
        seq = np.stack([animate(v, ref.vertices, modes, t * w) for t in ts])
        seq = np.stack([to_reference_frame(x, ref.vertices) for x in seq])
        draw_faces(strip, seq, tri, titles=[f"t = {t:.2f}" for t in ts],
                   suptitle=", ".join(expressions))
        msg += f", strip of {frames} frames -> {strip}"
    click.echo(msg)
