"""The application model in ``mfm fit`` / ``mfm repair`` (issue 30 item 1): the store's
``model/application`` (:mod:`pipeline.modelbuild._application`, catalog ``model:
application:``) fitted beside the c × K descriptor model.

``role: application``: the application model's pose and parameters are fitted to the
scan (:func:`stages.applications.fit_scan`); the descriptor W = [P_kᵀ(m_k − φ_k)] is the
projection of the fitted face (model frame: both models are of the same faces aligned to
the same Procrustes mean) onto the descriptor model. ``role: pose``: the descriptor
model is fitted, its pose refined by the application model (``fit_scan(pose_model=)``).
"""
from dataclasses import dataclass, replace

import numpy as np

from pipeline.appcli import start_pose
from pipeline.modelbuild._application import load_application_model
from pipeline.store import open_store
from stages.applications import fit_scan, model_basis
from stages.errors import ScanError
from stages.model import pca


@dataclass(frozen=True, eq=False)
class ApplicationModel:
    """model (RegionalModel), basis (ModelBasis), prior_cov (or None), kind, role,
    components."""

    model: object
    basis: object
    prior_cov: object
    kind: str
    role: str
    components: int


def load_application(store, model):
    """The store's application model for ``model`` (the descriptor, for its triangles),
    or None (none stored, or one of another descriptor build)."""
    root = open_store(store, mode="r") if not hasattr(store, "attrs") else store
    got = load_application_model(root, model.faces)
    if got is None:
        return None
    app, cov, a = got
    return ApplicationModel(app, model_basis(app), cov, str(a["kind"]),
                            str(a.get("role", "application")), int(app.n_components))


def descriptor_params(model, app_model, W):
    """The descriptor (c, K) mm of a face the application model gives with parameters W:
    W₅ = [P_kᵀ(m_k − φ_k)] of g = reconstruct(app, W) (model frame)."""
    return pca.project(model, pca.reconstruct(app_model, W))


def fit_application(model, app, sc, prior_cov=None, search="auto", basis=None):
    """:func:`stages.applications.fit_scan` of a scan read by
    :func:`pipeline.appcli.prepare_scan` with the application model ``app``
    (:class:`ApplicationModel`) in its role, started from the registration. Returns
    (ScanFit whose ``params`` are the descriptor's (c, K), dict for the JSON:
    kind, role, components, parameters of the application model). A ScanError names the
    scan."""
    mb = model_basis(model) if basis is None else basis
    try:
        if app.role == "pose":
            res = fit_scan(model, sc["vertices"], sc["faces"], start_pose(sc["registration"], mb),
                           basis=mb, prior_cov=prior_cov, search=search,
                           pose_model=(app.basis, app.prior_cov))
            return res, {"kind": app.kind, "role": app.role, "components": app.components}
        res = fit_scan(app.model, sc["vertices"], sc["faces"],
                       start_pose(sc["registration"], app.basis), basis=app.basis,
                       prior_cov=app.prior_cov, search=search)
    except ScanError as exc:
        raise exc.with_scan(sc["stem"])
    W = descriptor_params(model, app.model, res.params)
    doc = {"kind": app.kind, "role": app.role, "components": app.components,
           "regions": [str(n) for n in app.model.region_names],
           "parameter_matrix": np.asarray(res.params).tolist(),
           "parameter_matrix_layout": "rows = components, columns = regions (mm)",
           "descriptor": "parameter_matrix above: the projection W = P_k^T (m_k - phi_k) of "
                         "the fitted face onto the descriptor model"}
    return replace(res, params=W), doc
