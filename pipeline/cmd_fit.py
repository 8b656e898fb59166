"""``mfm fit SCAN --model STORE [--out DIR] [--png]``: fit the model to a scan's surface.

The scan is registered (the landmark stage gives the start pose); the model's pose and
its c × K parameters are then fitted to the scan's surface
(:func:`stages.applications.fit_scan`: robust point-to-plane in both directions under
the model's prior). Where the landmark stage fails or its pose is implausible, a
model-based pose search from the scan's shape gives the hypotheses.

Writes DIR/reconstruction.ply (the model face in the scan's frame and units; vertex
colours: grey measured by the scan, orange filled by the model), DIR/params.json
(pose, parameters, robust residual, share of the scan used, χ² and p, the hypotheses
tried with the chosen one and the runner-up, the filled vertices), DIR/fit.npz
(face, measured mask, parameters) and, when the registration succeeded,
DIR/registration.npz, registered.ply, landmarks.csv (as ``mfm register`` writes them).
"""
import json
import os

import click
import numpy as np

from pipeline.appcli import prior_option
from pipeline.options import model_option, units_option


@click.command(name="fit")
@click.argument("scan", type=click.Path(dir_okay=False))
@model_option
@click.option("--out", "out", default=None, type=click.Path(file_okay=False),
              help="Output folder (default: SCAN_STEM_fit beside the current folder).")
@units_option
@prior_option
@click.option("--search", type=click.Choice(["auto", "always", "never"]), default="auto",
              show_default=True,
              help="Model-based pose search: when the landmark start fails or is implausible "
                   "(auto), always, or never.")
@click.option("--png", is_flag=True, help="Also write DIR/fit.png: the scan, the result and its "
                                          "distance to the scan.")
def command(scan, store, out, units, prior, search, png):
    """Fit the model's pose and parameters to the surface of SCAN and write the face."""
    from pipeline.appcli import (check_topology, draw_fit, fit_document, fit_prepared,
                                 load_model, load_prior, prepare_scan)
    from pipeline.cmd_register import write_outputs
    from pipeline.io import write_ply

    model = load_model(store)
    reference = check_topology(model, store)
    sc = prepare_scan(scan, units, reference=reference)
    stem = sc["stem"]
    out = out or f"{stem}_fit"
    prior_cov, prior = load_prior(prior, store, model)
    res = fit_prepared(model, sc, prior_cov=prior_cov, search=search)
    os.makedirs(out, exist_ok=True)
    if sc["registration"] is not None:
        write_outputs(out, sc["registration"], reference, sc["scale"], stem)
    col = np.where(res.measured[:, None], [[200, 200, 200]], [[240, 140, 40]]).astype(np.uint8)
    write_ply(os.path.join(out, "reconstruction.ply"), res.face / sc["scale"], model.faces,
              vertex_colors=col, comment=f"mfm fit of {stem}: model face, scan frame and units; "
                                         "grey measured, orange filled by the model")
    np.savez_compressed(os.path.join(out, "fit.npz"), face=res.face, measured=res.measured,
                        params=res.params)
    doc = fit_document(stem, res, model, prior, sc["why"], sc["scale"])
    doc["units"] = units
    with open(os.path.join(out, "params.json"), "w") as fh:
        json.dump(doc, fh, indent=1)
    if png:
        draw_fit(os.path.join(out, "fit.png"), sc["vertices"], sc["faces"], res.face, model.faces,
                 res.measured, res.pose, f"mfm fit of {stem}")
    click.echo(f"{stem}: {res.chosen} pose, scale {res.pose[0]:.3f}, robust residual "
               f"{doc['robust_residual_mm']:.3f} mm, {100 * doc['measured_share']:.1f}% of the "
               f"face measured, chi2 p {doc['chi2_p']:.3g} -> {out}")
