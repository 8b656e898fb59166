"""``mfm regions``: show the five model regions (and their overlaps) on the reference."""
import json

import click
import numpy as np

from pipeline.reference import read_reference, store_reference
from stages.errors import InputError
from stages.template.regions import regions_from_reference

PALETTE = {"eyes": (0.12, 0.47, 0.71), "nose": (1.0, 0.5, 0.05), "mouth": (0.84, 0.15, 0.16),
           "chin": (0.17, 0.63, 0.17), "rest": (0.78, 0.78, 0.78)}


def draw_regions(reference, regions, path):
    """Write a PNG: frontal and side views coloured by the blended region colours, and
    the overlap bands (number of regions with weight > 0 per vertex). A path that cannot
    be written raises InputError."""
    import matplotlib  # lazy: matplotlib, only pictures
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib, as above
    from matplotlib.collections import PolyCollection  # lazy: matplotlib, as above
    from matplotlib.patches import Patch  # lazy: matplotlib, as above

    X, F = reference.vertices, reference.faces
    col = regions.weights @ np.array([PALETTE.get(n, (0.5, 0.5, 0.5)) for n in regions.names])
    nreg = (regions.weights > 0).sum(axis=1)
    fig, axes = plt.subplots(1, 3, figsize=(15, 6.2))
    views = [("front", (0, 1), 2, col), ("side (right)", (2, 1), 0, col),
             ("overlap bands", (0, 1), 2, None)]
    for ax, (title, (a, b), depth, c) in zip(axes, views):
        order = np.argsort(X[F, depth].mean(axis=1) * (-1 if depth == 0 else 1))
        tri = X[F[order]][:, :, [a, b]]
        if depth == 0:
            tri[:, :, 0] *= -1
        if c is not None:
            fc = c[F[order]].mean(axis=1)
        else:
            cmap = plt.get_cmap("viridis", 3)
            fc = cmap((nreg[F[order]].max(axis=1) - 1).clip(0, 2) / 2.0)[:, :3]
        ax.add_collection(PolyCollection(tri, facecolors=fc, edgecolors="none"))
        ax.autoscale()
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.axis("off")
        if c is not None:
            lm = np.asarray(reference.landmark_points)
            ax.plot(-lm[:, a] if depth == 0 else lm[:, a], lm[:, b], "k.", ms=2)
    axes[0].legend(handles=[Patch(color=PALETTE.get(n, (0.5,) * 3), label=n) for n in regions.names],
                   loc="lower left", fontsize=8)
    cmap = plt.get_cmap("viridis", 3)
    axes[2].legend(handles=[Patch(color=cmap(i / 2.0), label=f"{i + 1} region(s)") for i in range(3)],
                   loc="lower left", fontsize=8)
    fig.suptitle("mfm regions: blend weights on the reference (colours mixed by weight)")
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}")
    finally:
        plt.close(fig)


@click.command(name="regions")
@click.option("--png", "png", type=click.Path(dir_okay=False), default=None,
              help="Write a PNG of the regions and their overlap bands.")
@click.option("--json", "as_json", is_flag=True, help="Print the per-region vertex counts as JSON.")
@click.option("--reference", "reference", default="builtin", show_default=True,
              help="The reference: `builtin`, or a REF.npz (`mfm reference`, `mfm calibrate`).")
@click.option("--store", "store", default=None, metavar="PATH_OR_URL",
              help="Show the regions of the reference this build's store was made with.")
def command(png, as_json, reference, store):
    """Show the five model regions (eyes, nose, mouth, chin, rest) on the reference face:
    vertex counts per region and in overlaps; optionally a PNG."""
    ref = store_reference(store) if store else read_reference(reference)
    regions = regions_from_reference(ref)
    rows = {}
    for k, n in enumerate(regions.names):
        w = regions.weights[:, k]
        rows[n] = {"vertices": int((w > 0).sum()), "core": int((w >= 0.999).sum()),
                   "blend": int(((w > 0) & (w < 0.999)).sum())}
    overlap = int(((regions.weights > 0).sum(axis=1) > 1).sum())
    if png:
        draw_regions(ref, regions, png)
    if as_json:
        click.echo(json.dumps({"regions": rows, "overlap_vertices": overlap,
                               "n_vertices": int(ref.n_vertices), "png": png}, indent=2))
        return
    click.echo(f"{'region':<8} {'vertices':>9} {'core':>7} {'blend':>7}")
    for n, r in rows.items():
        click.echo(f"{n:<8} {r['vertices']:>9} {r['core']:>7} {r['blend']:>7}")
    click.echo(f"{overlap} of {ref.n_vertices} vertices lie in an overlap band"
               + (f"; wrote {png}" if png else ""))
