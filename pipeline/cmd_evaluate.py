"""``mfm evaluate``: compactness, generalisation and specificity of the build's model,
regional (5 regions × c) beside a global PCA with the same number of parameters."""
import json

import click

from stages.errors import InputError

from .cmd_status import open_from
from .modelbuild import evaluate_store, plot_evaluation
from .modelbuild._colour_evaluate import evaluate_colour_store


@click.command("evaluate")
@click.argument("catalog", required=False, type=click.Path(dir_okay=False))
@click.option("--store", "store", metavar="PATH_OR_URL", help="The build's Zarr store "
              "(overrides the catalog's; without a catalog, the store alone).")
@click.option("--json", "as_json", is_flag=True, help="Print the figures as JSON.")
@click.option("--png", "png", type=click.Path(dir_okay=False), default=None,
              help="Write a PNG plot of C, G, S (regional vs global).")
@click.option("--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Also write the JSON to this file.")
@click.option("--max-components", "c_max", type=click.IntRange(1, 50), default=10,
              show_default=True, help="Evaluate c = 1..N components per region.")
@click.option("--test-fraction", type=click.FloatRange(0.05, 0.5), default=0.2,
              show_default=True, help="Fraction of the model's scans held out for G(c).")
@click.option("--samples", type=click.IntRange(1, 100000), default=100, show_default=True,
              help="Random model faces per c for the specificity S(c).")
def command(catalog, store, as_json, png, out, c_max, test_fraction, samples):
    """Compactness C(c), generalisation G(c) (held-out faces) and specificity S(c), for
    c = 1..10 per region, beside a global PCA with the same total number of parameters
    (5×c regional vs 5c global components). Errors are mean per-vertex distances in mm.

    The held-out faces influence nothing used to evaluate them: the Procrustes mean, the
    missing-vertex fills and both models are refitted on the training split (the stored
    model, fitted on all scans, only gives the regions and parameters); G is measured on
    each held-out face's valid vertices, the same for the regional and global model.

    With a colour model (DESIGN.md §2.8) also its C(c), G(c) and S(c), G and S in ΔE
    (CIEDE2000 on sRGB), the colour model refitted on the coloured scans' training split,
    G beside the mean colour's error (JSON: ``colour``)."""
    _, root = open_from(catalog, store)
    res = evaluate_store(root, c_max=c_max, test_fraction=test_fraction, n_samples=samples)
    colour = evaluate_colour_store(root, c_max=c_max, test_fraction=test_fraction,
                                   n_samples=samples)
    if colour is not None:
        res["colour"] = colour
    text = json.dumps(res, indent=1)
    for path, write in ((out, lambda p: open(p, "w").write(text)),
                        (png, lambda p: plot_evaluation(res, p))):
        if path:
            try:
                write(path)
            except OSError as exc:
                raise InputError(f"cannot write {path}: {exc.strerror or exc}")
    if as_json:
        click.echo(text)
        return 0
    click.echo(f"{res['n_train']} training / {res['n_test']} held-out faces")
    click.echo(f"{'c':>3} {'params':>6} | {'C reg':>6} {'C glob':>6} | {'G reg mm':>8} "
               f"{'G glob mm':>9} | {'S reg mm':>8} {'S glob mm':>9}")
    r, g = res["regional"], res["global"]
    for i, c in enumerate(res["c"]):
        click.echo(f"{c:>3} {res['params'][i]:>6} | {r['C'][i]:6.3f} {g['C'][i]:6.3f} | "
                   f"{r['G'][i]:8.3f} {g['G'][i]:9.3f} | {r['S'][i]:8.3f} {g['S'][i]:9.3f}")
    rs, gs = r["surface"], g["surface"]
    click.echo(f"surface error (point to surface, DESIGN.md §4) at c = {rs['c']}: G reg "
               f"{rs['G']:.3f} mm, glob {gs['G']:.3f} mm; S reg {rs['S']:.3f} mm, glob {gs['S']:.3f} mm")
    _echo_colour(colour)
    return 0


def _echo_colour(colour):
    """The colour model's C, G, S table (or why there is none)."""
    if colour is None:
        return
    if "reason" in colour:
        click.echo(f"colour model: not evaluated ({colour['reason']})")
        return
    click.echo(f"colour model ({colour['space']}): {colour['n_train']} training / "
               f"{colour['n_test']} held-out coloured faces; G, S in ΔE (CIEDE2000); mean "
               f"colour's G {colour['mean_colour_G']:.2f} (median "
               f"{colour['mean_colour_G_median']:.2f})")
    click.echo(f"{'c':>3} | {'C':>6} | {'G dE':>6} {'G med':>6} | {'S dE':>6}")
    for i, c in enumerate(colour["c"]):
        click.echo(f"{c:>3} | {colour['C'][i]:6.3f} | {colour['G'][i]:6.2f} "
                   f"{colour['G_median'][i]:6.2f} | {colour['S'][i]:6.2f}")
