"""``mfm sample --model STORE --n N --out DIR [--seed S] [--sigma 1.0]``.

Draws N parameter matrices W ~ N(0, σ² Σ) (Σ: the joint covariance of the store's
training parameters, or diag(σ²_k) with ``--prior diagonal``) and writes the faces
(DIR/sample_000.ply, ..., model frame, mm), their parameters (DIR/params.npz) and a
contact sheet (DIR/contact_sheet.png).
"""
import os

import click
import numpy as np

from pipeline.appcli import draw_faces, load_model, load_prior, prior_option
from pipeline.io import write_ply
from pipeline.modelbuild._colour import sample_store_colours
from pipeline.options import model_option
from stages.applications import sample
from stages.errors import InputError


@click.command(name="sample")
@model_option
@click.option("--n", "n", type=int, default=8, show_default=True, help="Number of faces.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("--sigma", type=float, default=1.0, show_default=True,
              help="Scale of the model's standard deviations (0 = the mean face).")
@click.option("--sheet-max", type=int, default=24, show_default=True,
              help="At most this many faces on the contact sheet.")
@prior_option
def command(store, n, out, seed, sigma, sheet_max, prior):
    """Draw random plausible faces from the model."""
    if n < 1:
        raise InputError(f"--n must be at least 1, got {n}")
    if not (np.isfinite(sigma) and sigma >= 0):
        raise InputError(f"--sigma must be finite and >= 0, got {sigma}")
    model = load_model(store)
    prior_cov, prior = load_prior(prior, store, model)
    faces, W = sample(model, n, seed=seed, sigma=sigma, prior_cov=prior_cov)
    colour = sample_store_colours(store, n, seed=seed, sigma=sigma)   # None: no colour model
    os.makedirs(out, exist_ok=True)
    width = max(3, len(str(n - 1)))
    for i, f in enumerate(faces):
        write_ply(os.path.join(out, f"sample_{i:0{width}d}.ply"), f, model.faces,
                  vertex_colors=None if colour is None else colour[0][i],
                  comment=f"mfm sample {i} (seed {seed}, sigma {sigma:g}), model frame, mm")
    extra = {} if colour is None else {"colour_params": colour[1]}
    np.savez_compressed(os.path.join(out, "params.npz"), params=W, seed=seed, sigma=sigma,
                        prior=prior, regions=np.asarray([str(r) for r in model.region_names]),
                        **extra)
    k = min(n, max(1, sheet_max))
    draw_faces(os.path.join(out, "contact_sheet.png"), faces[:k], model.faces,
               titles=[f"sample {i}" for i in range(k)], ncols=min(k, 6),
               suptitle=f"{n} samples, seed {seed}, sigma {sigma:g}")
    click.echo(f"{n} faces (seed {seed}, sigma {sigma:g}, {prior} prior) -> {out}")
