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

With the store's expression model (``model/expression``, built from scans with metadata),
identity and expression are fitted together (:func:`stages.applications.fit_scan_expression`):
reconstruction.ply is the face with its expression, DIR/neutral.ply the same face without
it (identity only, the same pose), params.json's ``expression`` the coefficients and the
weight of each named expression; ``--no-expression`` fits the identity model alone.

With the store's application model (``model/application``, catalog ``model:
application:``; :mod:`pipeline.appmodel`) the face is fitted with it (or, ``role: pose``,
its pose refined by it); params.json's ``parameter_matrix`` stays the c × K descriptor
(the projection of the fitted face) and ``application_model`` holds the larger model's
own parameters. ``--descriptor-only`` fits the descriptor model alone. The joint
identity + expression fit takes the application model (``role: application``) as its
identity part, under its prior; ``parameter_matrix`` is then the descriptor of the neutral
face (the projection of the identity part) and ``application_model`` its parameters
(``role: pose`` or ``--descriptor-only``: the descriptor model is the identity part).
"""
import json
import os
from dataclasses import replace

import click
import numpy as np

from pipeline.appcli import (check_topology, draw_fit, fit_document, fit_prepared, load_model,
                             load_prior, prepare_scan, prior_option, start_pose)
from pipeline.appmodel import descriptor_params, fit_application, load_application
from pipeline.cmd_register import write_outputs
from pipeline.io import write_ply
from pipeline.modelbuild._colour import fit_scan_colour
from pipeline.modelbuild._expression import load_expression_model
from pipeline.options import model_option, units_option
from stages.applications import fit_scan_expression, joint_basis, model_basis
from stages.errors import ScanError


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
@click.option("--expression/--no-expression", "use_expression", default=True, show_default=True,
              help="With the store's expression model (built from scans with metadata): fit "
                   "identity and expression together and also write DIR/neutral.ply, the face "
                   "without its expression (identity only).")
@click.option("--descriptor-only", is_flag=True,
              help="Fit the c x K descriptor model alone, not the store's application model "
                   "(catalog model: application:).")
def command(scan, store, out, units, prior, search, png, use_expression, descriptor_only):
    """Fit the model's pose and parameters to the surface of SCAN and write the face."""
    model = load_model(store)
    reference = check_topology(model, store)
    sc = prepare_scan(scan, units, reference=reference)
    stem = sc["stem"]
    out = out or f"{stem}_fit"
    prior_cov, prior = load_prior(prior, store, model)
    expr = _expression_model(store) if use_expression else None
    joint, app_doc = None, None
    app = None if descriptor_only else load_application(store, model)
    if expr is not None:
        joint = fit_prepared_expression(model, expr, sc, prior_cov=prior_cov, search=search,
                                        app=app)
        res, app_doc = joint.fit, _joint_application_document(app, joint)
    elif app is not None:
        res, app_doc = fit_application(model, app, sc, prior_cov=prior_cov, search=search)
    else:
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
    doc["application_model"] = app_doc
    colour = fit_scan_colour(store, scan, units, res.face)      # None: no colour model
    if colour is not None and "params" in colour:
        write_ply(os.path.join(out, "reconstruction_colour.ply"), res.face / sc["scale"],
                  model.faces, vertex_colors=np.round(colour["combined"] * 255).astype(np.uint8),
                  comment=f"mfm fit of {stem}: the scan's colour where it is within 2 mm, the "
                          "colour model's fit elsewhere")
        np.savez_compressed(os.path.join(out, "colour.npz"), **colour)
        doc["colour"] = {"space": colour["space"],
                         "measured_share": float(colour["measured_valid"].mean())}
    elif colour is not None:
        doc["colour"] = {"reason": colour["reason"]}
    if joint is not None:
        write_ply(os.path.join(out, "neutral.ply"), joint.neutral / sc["scale"], model.faces,
                  comment=f"mfm fit of {stem}: the neutral face (identity only, the expression "
                          "removed), scan frame and units")
        np.savez_compressed(os.path.join(out, "fit.npz"), face=res.face, measured=res.measured,
                            params=res.params, neutral=joint.neutral,
                            expression=joint.expression)
        doc["expression"] = expression_document(expr, joint)
    with open(os.path.join(out, "params.json"), "w") as fh:
        json.dump(doc, fh, indent=1)
    if png:
        draw_fit(os.path.join(out, "fit.png"), sc["vertices"], sc["faces"], res.face, model.faces,
                 res.measured, res.pose, f"mfm fit of {stem}")
    if joint is not None:
        click.echo(f"{stem}: identity + expression ({doc['expression']['nearest']}); neutral "
                   f"face -> {os.path.join(out, 'neutral.ply')}")
    click.echo(f"{stem}: {res.chosen} pose, scale {res.pose[0]:.3f}, robust residual "
               f"{doc['robust_residual_mm']:.3f} mm, {100 * doc['measured_share']:.1f}% of the "
               f"face measured, chi2 p {doc['chi2_p']:.3g} -> {out}")


def _expression_model(store):
    """The store's expression model or None (:mod:`pipeline.modelbuild._expression`)."""
    return load_expression_model(store)


def _joint_identity(model, app, prior_cov):
    """(identity model, its ModelBasis, its prior) of the joint fit: the application model
    ``app`` with its own prior when its role is ``application``, else the descriptor."""
    if app is not None and app.role == "application":
        return app.model, app.basis, app.prior_cov
    return model, model_basis(model), prior_cov


def fit_prepared_expression(model, expr, sc, prior_cov=None, search="auto", app=None):
    """:func:`stages.applications.fit_scan_expression` of a scan read by
    :func:`pipeline.appcli.prepare_scan`, started from its registration (the pose of the
    model mean on it); a ScanError names the scan. With ``app``
    (:class:`pipeline.appmodel.ApplicationModel`, role ``application``) the identity part
    is the application model: the ExpressionFit's ``params`` are its own, its ScanFit's
    ``params`` the descriptor of the neutral face (:func:`pipeline.appmodel.descriptor_params`)."""
    ident, mb, cov = _joint_identity(model, app, prior_cov)
    jb, _ = joint_basis(ident, expr, mb)
    try:
        f = fit_scan_expression(ident, expr, sc["vertices"], sc["faces"],
                                start_pose(sc["registration"], jb), prior_cov=cov,
                                search=search, basis=mb)
    except ScanError as exc:
        raise exc.with_scan(sc["stem"])
    if ident is model:
        return f
    return replace(f, fit=replace(f.fit, params=descriptor_params(model, ident, f.params)))


def _joint_application_document(app, joint):
    """params.json's ``application_model`` of a joint fit (None: the descriptor was its
    identity part)."""
    if app is None or app.role != "application":
        return None
    return {"kind": app.kind, "role": app.role, "components": app.components,
            "regions": [str(n) for n in app.model.region_names],
            "parameter_matrix": np.asarray(joint.params).tolist(),
            "parameter_matrix_layout": "rows = components, columns = regions (mm)",
            "descriptor": "parameter_matrix above: the projection W = P_k^T (m_k - phi_k) of "
                          "the neutral face (the identity part) onto the descriptor model"}


def expression_document(expr, joint):
    """params.json's ``expression``: the coefficients (mm), the weight of each named
    expression (the least-squares weight of its mean offset in the fitted offset) and the
    nearest one, the RMS of the offset (mm)."""
    D = joint.offset.reshape(-1)
    weights = {}
    for lab in expr.labels:
        M = expr.label_offset(lab).reshape(-1)
        weights[lab] = float(D @ M / max(M @ M, 1e-12))
    rms = float(np.sqrt(np.mean(np.sum(joint.offset ** 2, axis=1))))
    near = max(weights, key=weights.get) if weights and rms > 0.5 else "neutral"
    return {"coefficients_mm": joint.expression.tolist(), "label_weights": weights,
            "nearest": near, "offset_rms_mm": rms, "labels": list(expr.labels)}
