"""The application model beside the c × K descriptor (issue 30 item 1; catalog
``model: application:``).

The 5 × 5 parameter matrix is the paper's descriptor of a face; 25 numbers leave about
half of a population's shape unexplained, so fit and repair are limited by them
(benchmarks/results/repair_*.json). The application model is a larger model of the
same training faces — ``global`` (one region, the whole face, N components) or
``regional`` (the catalog's regions with N components each) — built by one more pass of
the build's tree reduction (the incremental PCA summaries at the build's rank r, over
the same aligned faces, missing vertices filled by the descriptor model as the build
fills them, each face moved into the descriptor's correspondence first: ``resurface``) and stored in ``model/application`` with its own fingerprint (the
descriptor model's fingerprint and these parameters). ``mfm fit`` / ``mfm repair`` fit
it (``role: application``: its pose and parameters, the descriptor then the projection
W = [P_kᵀ(m_k − φ_k)] of the fitted face) or refine the descriptor fit's pose with it
(``role: pose``); the stored descriptor model is unchanged.
"""
import functools

import numpy as np

from stages.applications import model_basis, parameter_covariance, resurface
from stages.model import pca

from ..fingerprint import hash_params
from ..store import _jsonable, write_array
from ._model_group import read_regions, write_regions
from ._params import application_params, model_params
from ._reduce import StoreFaces, _bag, _compute, _Merge, _one_blas_thread, _prepared, _reduce

GROUP = "model/application"
VERSION = "2"   # 2: resurface along the model normals


def _layout(params, regions, n_vertices):
    """(names, vertex_ids, weights) of the application model."""
    if params.kind == "global":
        return np.array(["face"]), [np.arange(n_vertices)], np.ones((n_vertices, 1))
    return np.asarray(regions.names), list(regions.vertex_ids), np.asarray(regions.weights)


def _faces(ids, load, target, model, beta, surface):
    """The training faces of the application model: aligned and filled as the build does
    (``_prepared``), then, with ``surface`` = (descriptor ModelBasis, triangles), moved
    into the descriptor's correspondence (:func:`stages.applications.resurface`)."""
    A, valid = _prepared(load, ids, target, model, beta)
    if surface is None:
        return A
    mb, tri = surface
    return np.stack([resurface(mb, f, v, tri, beta)[0] for f, v in zip(A, valid)])


@_one_blas_thread
def _summary_task(ids, load, target, model, beta, surface, vertex_ids, rank):
    return pca.summarize_regions(_faces(ids, load, target, model, beta, surface), vertex_ids,
                                 rank)


@_one_blas_thread
def _project_task(ids, load, target, model, beta, surface, app):
    return [pca.project(app, f) for f in _faces(ids, load, target, model, beta, surface)]


def reduce_application(load, ids, target, descriptor, beta, params, regions, faces, rank,
                       client=None, partitions=None, chunk=32):
    """The application model of the faces ``load(ids)``: aligned to ``target`` (V, 3) mm
    (the build's Procrustes mean), missing vertices filled by ``descriptor`` (the build's
    fill, ``project_partial`` with ``beta``), summarised at ``rank`` and merged by the
    tree reduction; N = min(components, n − 1). Returns (RegionalModel, prior_cov (NK,
    NK) mm² of the training faces' parameters, or None with fewer than NK + 1 faces)."""
    names, vids, weights = _layout(params, regions, len(target))
    chunks = [ids[i:i + chunk] for i in range(0, len(ids), chunk)]
    surface = (model_basis(descriptor), np.asarray(faces)) if params.resurface else None
    task = functools.partial(_summary_task, load=load, target=target, model=descriptor,
                             beta=beta, surface=surface, vertex_ids=vids, rank=rank)
    summ = _reduce(chunks, task, _Merge(rank), client, partitions)
    n_comp = max(1, min(params.components, len(ids) - 1))
    app = pca.model_from_summaries(summ, names, vids, weights, faces, n_comp)
    if len(ids) <= n_comp * len(names):
        return app, None
    if len(names) == 1:     # one region: the training faces' parameters are its PCA's own
        return app, np.diag(app.variances[0])
    W = _compute(_bag(chunks).map(_project_task, load, target, descriptor, beta, surface,
                                  app).flatten(), client)
    cov = parameter_covariance(np.stack(W))
    return app, cov


def application_fingerprint(descriptor_fp, params, rank):
    return hash_params({"version": VERSION, "descriptor": descriptor_fp,
                        "params": params.to_dict(), "rank": rank})


def _attrs(root):
    try:
        a = root[GROUP].attrs.asdict()
    except (KeyError, Exception):
        return None
    return a if a.get("committed") is True else None


def _descriptor_attrs(root):
    try:
        a = root["model"].attrs.asdict()
    except (KeyError, Exception):
        return None
    return a if a.get("committed") is True else None


def build_application_model(root, catalog, used, descriptor, regions, reference, client=None,
                            url=None, log=None):
    """Build (or skip, when up to date) ``model/application`` beside the committed
    descriptor model ``descriptor`` (``model/``) from its training scans ``used``.
    ``kind: none`` removes a stored one. Returns a summary dict (skipped, kind,
    components, fingerprint)."""
    mp = model_params(catalog)
    p = application_params(catalog, mp.rank)
    info = _descriptor_attrs(root)
    if p.kind == "none" or info is None or not used:
        if GROUP in root:
            del root[GROUP]
        return {"kind": "none"}
    fp = application_fingerprint(info["fingerprint"], p, mp.rank)
    old = _attrs(root)
    if old and old.get("fingerprint") == fp:
        return {"skipped": True, "kind": p.kind, "components": old.get("components"),
                "fingerprint": fp}
    target = np.asarray(root["model/procrustes_mean"][...], dtype=np.float64)
    app, cov = reduce_application(StoreFaces(root, url), list(used), target, descriptor,
                                  mp.beta, p, regions, reference.faces, mp.rank, client,
                                  mp.partitions, mp.chunk)
    grp = root.require_group(GROUP)
    grp.attrs.put({"committed": False})
    write_regions(grp, app)
    if cov is not None:
        write_array(grp, "prior_cov", cov)
    elif "prior_cov" in grp:
        del grp["prior_cov"]
    grp.attrs.put(_jsonable({
        "kind": p.kind, "role": p.role, "resurface": p.resurface, "components": int(app.n_components),
        "region_names": [str(n) for n in app.region_names], "n_used": len(used),
        "rank": mp.rank, "descriptor_fingerprint": info["fingerprint"], "version": VERSION,
        "fingerprint": fp, "committed": True}))
    if log:
        log(f"application model: {p.kind} {app.n_components} components from {len(used)} scans")
    return {"skipped": False, "kind": p.kind, "components": int(app.n_components),
            "fingerprint": fp}


def application_info(root):
    """The ``model/application`` attrs, or None (absent, uncommitted, or built for another
    descriptor model)."""
    a = _attrs(root)
    info = _descriptor_attrs(root)
    if a is None or info is None or a.get("descriptor_fingerprint") != info.get("fingerprint"):
        return None
    return a


def load_application_model(root, faces):
    """(RegionalModel, prior_cov or None, attrs) of ``model/application``, or None.
    ``faces``: the descriptor model's triangles (the same topology)."""
    a = application_info(root)
    if a is None:
        return None
    g = root[GROUP]
    weights = g["weights"]
    model = read_regions(g, [str(n) for n in a["region_names"]], faces, weights.shape[0],
                         a.get("n_used", 0))
    cov = np.asarray(g["prior_cov"][...], dtype=np.float64) if "prior_cov" in g else None
    return model, cov, a
