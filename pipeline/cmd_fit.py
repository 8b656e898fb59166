"""``mfm fit SCAN --model STORE [--out DIR]``: register a new scan and fit the model.

Writes DIR/params.json (the c × K parameter matrix W per region with the model's
component variances, the similarity scan -> model frame and the fit residual),
DIR/reconstruction.ply (the model face in the scan's frame and units) and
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
def command(scan, store, out, units, prior):
    """Register SCAN, project it into the model and write its parameters and reconstruction."""
    from pipeline.appcli import load_model, load_prior, register_file, scan_stem
    from pipeline.cmd_register import write_outputs
    from pipeline.io import write_ply
    from stages.applications import fit

    model = load_model(store)
    stem = scan_stem(scan)
    out = out or f"{stem}_fit"
    reg, reference, scale = register_file(scan, units)
    prior_cov, prior = (None, "diagonal") if reg.valid.all() else load_prior(prior, store, model)
    res = fit(model, reg.registered, reg.valid, prior_cov=prior_cov)
    os.makedirs(out, exist_ok=True)
    write_outputs(out, reg, reference, scale, stem)
    write_ply(os.path.join(out, "reconstruction.ply"), res.reconstruction / scale, model.faces,
              comment=f"mfm fit of {stem}: model reconstruction, scan frame and units")
    names = [str(n) for n in model.region_names]
    s, R, t = res.transform
    valid_res = res.residual[np.isfinite(res.residual)]
    doc = {
        "scan": stem,
        "units": units,
        "regions": names,
        "n_components": int(res.params.shape[0]),
        "parameters": {n: res.params[:, k].tolist() for k, n in enumerate(names)},
        "variances": {n: res.variances[:, k].tolist() for k, n in enumerate(names)},
        "parameter_matrix": res.params.tolist(),
        "parameter_matrix_layout": "rows = components, columns = regions (mm)",
        "residual_rms_mm": res.rms,
        "residual_median_mm": float(np.median(valid_res)),
        "residual_p95_mm": float(np.percentile(valid_res, 95)),
        "coverage": float(np.mean(reg.valid)),
        "n_filled": int(res.filled.sum()),
        "fill_prior": prior,
        "scan_to_model": {"scale": s, "rotation": R.tolist(), "translation_mm": t.tolist()},
    }
    with open(os.path.join(out, "params.json"), "w") as fh:
        json.dump(doc, fh, indent=1)
    click.echo(f"{stem}: coverage {100 * doc['coverage']:.1f}%, fit residual RMS {res.rms:.3f} mm "
               f"(median {doc['residual_median_mm']:.3f} mm) over valid vertices, "
               f"{doc['n_filled']} vertices filled by the model -> {out}")
