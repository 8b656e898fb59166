"""``mfm repair SCAN --model STORE --out OUT.ply [--png]``: complete a defective scan.

The model's pose and parameters are fitted to what the scan measures of the face
(:func:`stages.applications.fit_scan`: robust point-to-plane correspondences in both
directions, so a piece of a face pulls only where it has data, and an outlier scale
estimated from the data, so a scan of which only 20% is right still fits). The start
is the landmark stage's pose — registered with parameters for partial scans
(``pipeline.appcli.partial_registration_params``; ``--full-scan-checks`` restores
those of ``mfm register``) — where that succeeds and is plausible, else a model-based
pose search from the scan's shape. The whole face is reconstructed in the scan's
frame; the trusted measured part keeps its geometry with a smooth transition to the
model face (``--model-only``: the model face alone).

Writes OUT.ply (reference topology, scan frame and units; vertex colours: grey
measured, orange filled by the model), OUT.json (pose, parameters, robust residual,
share of the scan used, χ² and p, hypotheses with the chosen one and the runner-up,
the filled vertices) and, with ``--png``, OUT.png (the scan, the result, its distance
to the scan). A scan with no face, or with less than 5% of a face, exits with status 2
and one line naming the scan and the reason.

With the store's application model (``model/application``, catalog ``model:
application:``; :mod:`pipeline.appmodel`) the face is fitted with it (or, ``role: pose``,
its pose refined by it); OUT.json's ``parameter_matrix`` stays the c × K descriptor (the
projection of the fitted face), ``application_model`` the larger model's own parameters;
``--descriptor-only`` fits the descriptor model alone.
"""
import json
import os

import click
import numpy as np

from pipeline.appcli import (check_topology, draw_fit, fit_document, fit_prepared, load_model,
                             load_prior, partial_registration_params, prepare_scan,
                             prior_option)
from pipeline.appmodel import fit_application, load_application
from pipeline.io import write_ply
from pipeline.modelbuild._colour import fit_scan_colour
from pipeline.options import model_option, units_option
from stages.applications import keep_measured
from stages.errors import InputError, ScanError


@click.command(name="repair")
@click.argument("scan", type=click.Path(dir_okay=False))
@model_option
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="Repaired face (PLY, reference topology, scan frame and units).")
@units_option
@prior_option
@click.option("--search", type=click.Choice(["auto", "always", "never"]), default="auto",
              show_default=True,
              help="Model-based pose search: when the landmark start fails or is implausible "
                   "(auto), always, or never.")
@click.option("--min-inlier-fraction", type=float, default=0.05, show_default=True,
              help="Landmarks: least fraction of the reference face matched by the scan "
                   "(mfm register: 0.2).")
@click.option("--max-residual", type=float, default=2.0, show_default=True,
              help="Resample: largest median ray distance of the hit vertices, mm (mfm register: 1.05).")
@click.option("--transition-mm", type=float, default=8.0, show_default=True,
              help="Length of the smooth transition from the measured part to the model face.")
@click.option("--full-scan-checks", is_flag=True,
              help="Register with the full-scan defaults of `mfm register` instead.")
@click.option("--model-only", is_flag=True,
              help="Output the model face alone (the measured part does not keep its geometry).")
@click.option("--png", is_flag=True, help="Also write OUT.png: the scan, the result and its "
                                          "distance to the scan.")
@click.option("--descriptor-only", is_flag=True,
              help="Fit the c x K descriptor model alone, not the store's application model "
                   "(catalog model: application:).")
def command(scan, store, out, units, prior, search, min_inlier_fraction, max_residual,
            transition_mm, full_scan_checks, model_only, png, descriptor_only):
    """Repair SCAN from what it measures of the face with the model and write the whole face."""
    if not (0 <= min_inlier_fraction <= 1):
        raise InputError(f"--min-inlier-fraction must be in [0, 1], got {min_inlier_fraction}")
    if not (max_residual >= 0):
        raise InputError(f"--max-residual must be >= 0, got {max_residual}")
    if not (transition_mm > 0):
        raise InputError(f"--transition-mm must be > 0, got {transition_mm}")
    params = None if full_scan_checks else partial_registration_params(
        min_inlier_fraction=min_inlier_fraction, max_residual=max_residual)
    model = load_model(store)
    reference = check_topology(model, store)
    prior_cov, prior = load_prior(prior, store, model)
    sc = prepare_scan(scan, units, params, reference=reference)
    stem = sc["stem"]
    if full_scan_checks and sc["registration"] is None:
        raise ScanError("register", "failed", f"registration failed with the full-scan checks: "
                        f"{sc['why']}", stem)
    app = None if descriptor_only else load_application(store, model)
    app_doc = None
    if app is not None:
        res, app_doc = fit_application(model, app, sc, prior_cov=prior_cov, search=search)
    else:
        res = fit_prepared(model, sc, prior_cov=prior_cov, search=search)
    vertices = res.face if model_only else keep_measured(res.face, res.measured,
                                                         res.surface.foot, transition_mm,
                                                         max_points=1000)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    col = np.where(res.measured[:, None], [[200, 200, 200]], [[240, 140, 40]]).astype(np.uint8)
    write_ply(out, vertices / sc["scale"], model.faces, vertex_colors=col,
              comment=f"mfm repair of {stem}: reference topology, scan frame and units; grey "
                      "measured, orange filled by the model")
    doc = fit_document(stem, res, model, prior, sc["why"], sc["scale"])
    doc.update(units=units, transition="model face only" if model_only else
               f"measured geometry kept, Gaussian-process transition {transition_mm:g} mm",
               registration_params="full-scan defaults" if full_scan_checks else "partial scan",
               application_model=app_doc,
               registration_coverage=(float(sc["registration"].valid.mean())
                                      if sc["registration"] is not None else None))
    base = os.path.splitext(out)[0]
    colour = fit_scan_colour(store, scan, units, vertices)     # None: no colour model
    if colour is not None and "params" in colour:
        write_ply(base + "_colour.ply", vertices / sc["scale"], model.faces,
                  vertex_colors=np.round(colour["combined"] * 255).astype(np.uint8),
                  comment=f"mfm repair of {stem}: the scan's colour where it is within 2 mm "
                          "(a transition into) the colour model's fit elsewhere")
        doc["colour"] = {"space": colour["space"],
                         "measured_share": float(colour["measured_valid"].mean()),
                         "file": os.path.basename(base) + "_colour.ply"}
    elif colour is not None:
        doc["colour"] = {"reason": colour["reason"]}
    with open(base + ".json", "w") as fh:
        json.dump(doc, fh, indent=1)
    if png:
        draw_fit(base + ".png", sc["vertices"], sc["faces"], vertices, model.faces, res.measured,
                 res.pose, f"mfm repair of {stem}")
    click.echo(f"{stem}: {res.chosen} pose ({len(res.hypotheses)} hypotheses), "
               f"{100 * doc['measured_share']:.1f}% of the face measured, robust residual "
               f"{doc['robust_residual_mm']:.3f} mm, chi2 p {doc['chi2_p']:.3g} -> {out}")
