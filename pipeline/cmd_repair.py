"""``mfm repair SCAN --model STORE --out OUT.ply``: complete a defective scan.

The scan is registered as far as it goes; the model is fitted to the valid
vertices only with the prior (β by spatial cross-validation over the valid
vertices unless ``--beta`` is given), the whole face is reconstructed in the
scan's frame, and the valid part keeps its measured positions with a smooth
transition to the model. OUT.json beside OUT.ply records β, coverage and the
parameters.

Registration uses parameters for partial scans (``pipeline.appcli.
partial_registration_params``; ``--full-scan-checks`` restores the defaults of
``mfm register``): a scan with ~20% of the face fails the full-scan checks by
construction. ``--passes 2`` (default) repairs once from the registration, then
re-measures the valid part on the scan from the repaired (complete, better posed)
face and repairs again. A scan that still cannot be registered (no face, nothing
left) exits with status 2 and one line naming the failed check.
"""
import json
import os

import click

from pipeline.appcli import prior_option
from pipeline.options import model_option, units_option


@click.command(name="repair")
@click.argument("scan", type=click.Path(dir_okay=False))
@model_option
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="Repaired face (PLY, reference topology, scan frame and units).")
@units_option
@click.option("--beta", type=float, default=None,
              help="Prior weight β in mm² [default: chosen by cross-validation].")
@prior_option
@click.option("--min-inlier-fraction", type=float, default=0.05, show_default=True,
              help="Landmarks: least fraction of the reference face matched by the scan "
                   "(mfm register: 0.2).")
@click.option("--max-residual", type=float, default=2.0, show_default=True,
              help="Resample: largest median ray distance of the hit vertices, mm (mfm register: 1.05).")
@click.option("--passes", type=click.IntRange(1, 5), default=2, show_default=True,
              help="Repair passes; from the 2nd the valid part is re-measured on the scan from "
                   "the previous repaired face.")
@click.option("--full-scan-checks", is_flag=True,
              help="Register with the full-scan defaults of `mfm register` instead.")
@click.option("--model-only", is_flag=True,
              help="Output the model face alone (valid vertices do not keep their measurement).")
def command(scan, store, out, units, beta, prior, min_inlier_fraction, max_residual, passes,
            full_scan_checks, model_only):
    """Repair SCAN from its valid part with the model prior and write the whole face."""
    from pipeline.appcli import (load_model, load_prior, partial_registration_params,
                                 register_file, scan_stem)
    from pipeline.io import write_ply
    from stages.applications import repair_scan
    from stages.errors import InputError, ScanError

    if beta is not None and not (beta >= 0):
        raise InputError(f"--beta must be >= 0, got {beta}")
    if not (0 <= min_inlier_fraction <= 1):
        raise InputError(f"--min-inlier-fraction must be in [0, 1], got {min_inlier_fraction}")
    if not (max_residual >= 0):
        raise InputError(f"--max-residual must be >= 0, got {max_residual}")
    params = None if full_scan_checks else partial_registration_params(
        min_inlier_fraction=min_inlier_fraction, max_residual=max_residual)
    model = load_model(store)
    prior_cov, prior = load_prior(prior, store, model)
    stem = scan_stem(scan)
    try:
        reg, reference, scale = register_file(scan, units, params)
    except ScanError as exc:
        raise ScanError(exc.stage, exc.reason, "registration failed, so the scan cannot be "
                        f"repaired: {exc.message}", exc.scan)
    try:
        res, valid, pass_info = repair_scan(
            model, reg.registered, reg.valid, reg.cleaned_vertices, passes=passes, beta=beta,
            keep_measured=not model_only, prior_cov=prior_cov)
    except ScanError as exc:
        raise exc.with_scan(stem)
    out_dir = os.path.dirname(os.path.abspath(out))
    os.makedirs(out_dir, exist_ok=True)
    write_ply(out, res.vertices / scale, model.faces,
              comment=f"mfm repair of {stem}: reference topology, scan frame and units")
    cov = float(valid.mean())
    doc = {"scan": stem, "coverage": cov, "n_valid": int(valid.sum()),
           "registration_coverage": float(reg.valid.mean()), "passes": pass_info,
           "registration_params": "full-scan defaults" if full_scan_checks else "partial scan",
           "beta_mm2": res.beta, "beta_chosen_by": "given" if beta is not None else
           "spatial cross-validation over the valid vertices",
           "transition": res.transition, "prior": prior, "iterations": res.iterations,
           "regions": [str(n) for n in model.region_names],
           "parameter_matrix": res.params.tolist()}
    with open(os.path.splitext(out)[0] + ".json", "w") as fh:
        json.dump(doc, fh, indent=1)
    click.echo(f"{stem}: {100 * cov:.1f}% of the face valid, beta {res.beta:.3g} mm^2, "
               f"{prior} prior, transition {res.transition} -> {out}")
