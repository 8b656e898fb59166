"""Shared I/O helpers of the application commands (``mfm fit|repair|animate|sample``):
loading the model, registering one scan file, drawing faces into a PNG."""
import os
from dataclasses import replace

import click
import numpy as np

from pipeline.io import read_mesh, units_scale
from pipeline.modelbuild import load_model as _load_model
from pipeline.modelbuild import load_training_faces, model_info
from pipeline.reference import load_reference, store_reference
from pipeline.report import draw_mesh
from pipeline.store import open_store
from stages.applications import fit_scan, model_basis, parameter_covariance
from stages.errors import InputError, ScanError
from stages.geometry.nearest import KDTree
from stages.geometry.procrustes import apply_similarity, invert_similarity, similarity_procrustes
from stages.model import pca
from stages.registration.cleanup import cleanup
from stages.registration.register import RegistrationParams, register


def load_model(store):
    """The :class:`stages.model.pca.RegionalModel` of a build's store (path or URL).

    Raises InputError (one line) when the store does not exist, is not an mfm
    store, or holds no complete model."""
    if store is None:
        raise InputError("--model STORE is required (the Zarr store written by `mfm build`)")
    model = _load_model(store)
    if model.n_vertices <= 0 or not len(model.components):
        raise InputError(f"the model in {store!r} is empty; rebuild it")
    return model


def scan_stem(path):
    return os.path.splitext(os.path.basename(os.fspath(path)))[0]



def partial_registration_params(min_inlier_fraction=0.05, max_residual=2.0, min_size_mm=30.0,
                                size_ratio_min=0.1, max_stretch=3.0):
    """RegistrationParams for a scan with only part of the face (``mfm repair``).

    From the defaults, changed (``dataclasses.replace``): cleanup keeps every
    connected piece (``min_component_ratio=0``: the valid blobs are separate pieces)
    and accepts extents from ``min_size_mm``; landmarks fit a rigid pose (no scale:
    a small piece would shrink the reference onto itself), skip the affine stage
    (it has nothing to hold it on the missing part), and accept
    ``min_inlier_fraction`` of the reference matched, a size ratio from
    ``size_ratio_min`` and stretch up to ``max_stretch``; resample judges the
    median ray distance of the hits (the hit part only) against ``max_residual`` mm."""
    d = RegistrationParams()
    lo_r, hi_r = d.landmarks.size_ratio_range
    return RegistrationParams(
        cleanup=replace(d.cleanup, min_component_ratio=0.0,
                        size_range_mm=(float(min_size_mm), float(d.cleanup.size_range_mm[1]))),
        landmarks=replace(d.landmarks, min_inlier_fraction=float(min_inlier_fraction),
                          rigid_model="rigid", affine_iterations=0, max_stretch=float(max_stretch),
                          size_ratio_range=(float(size_ratio_min), float(hi_r)),
                          init_keep=max(6, d.landmarks.init_keep)),
        warp=d.warp,
        resample=replace(d.resample, max_residual=float(max_residual)))


def register_file(path, units="mm", params=None, reference=None):
    """Read and register one scan file (``params``: RegistrationParams, default the
    stage defaults) to ``reference`` (default the shipped one).

    Returns (registration, reference, scale mm-per-unit). A scan that cannot be read
    or registered raises ScanError naming the scan."""
    stem = scan_stem(path)
    try:
        vertices, faces = read_mesh(path, units=units)
        reference = reference or load_reference()
        reg = register(vertices, faces, reference,
                       RegistrationParams() if params is None else params)
    except ScanError as exc:
        raise exc.with_scan(stem)
    if not np.any(reg.valid):
        raise ScanError("resample", "too_little_data",
                        "registration found 0% of the face (no reference vertex hits the scan)",
                        stem)
    return reg, reference, units_scale(units)


def to_reference_frame(face, reference_vertices):
    """A face (V, 3) moved by the similarity that best takes it onto the reference,
    for drawing in the reference's view (+z towards the viewer)."""
    ok = np.isfinite(face).all(1)
    return apply_similarity(face, *similarity_procrustes(face[ok], reference_vertices[ok]))


def draw_faces(path, faces, triangles, titles=None, values=None, ncols=None, size=2.4,
               vmax=None, suptitle=None):
    """Draw faces (n, V, 3) (reference frame, mm) side by side into a PNG.

    values : (n, V) float, optional — per-vertex colour (e.g. error in mm)."""
    import matplotlib  # lazy: matplotlib, only pictures

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib, as above

    n = len(faces)
    ncols = ncols or n
    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(size * ncols, size * 1.25 * nrows),
                             squeeze=False)
    sm = None
    for i, ax in enumerate(axes.ravel()):
        if i >= n:
            ax.axis("off")
            continue
        val = None if values is None else values[i]
        m = draw_mesh(ax, faces[i], triangles, values=val, cmap="magma",
                      vmin=0.0 if val is not None else None, vmax=vmax)
        sm = m or sm
        if titles is not None:
            ax.set_title(titles[i], fontsize=8)
    if sm is not None:
        fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.6, label="mm")
    if suptitle:
        fig.suptitle(suptitle, fontsize=9)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def joint_prior(store, model, max_scans=300):
    """The joint prior Σ (cK, cK) mm² of the parameters, from the store's training faces.

    The faces the model was built from (up to ``max_scans``, evenly spread), aligned
    and filled as the model builder does, are projected (W = [P_kᵀ(m_k − φ_k)]) and
    their sample covariance returned (:func:`stages.applications.parameter_covariance`).
    None when the store holds fewer training faces than parameters + 1 (e.g. a store
    with only a model): callers then use the per-region variances."""
    root = open_store(store, mode="r")
    try:                          # written by the model build (pipeline.modelbuild v2)
        C = np.asarray(root["model/prior_cov"][...], dtype=np.float64)
    except KeyError:
        C = None
    n = model.n_components * model.n_regions
    if C is not None and C.shape == (n, n) and np.isfinite(C).all():
        return C
    info = model_info(root) or {}
    ids = list(info.get("scans_used") or [])
    need = model.n_components * model.n_regions + 1
    if len(ids) < need:
        return None
    if len(ids) > max_scans:
        ids = [ids[i] for i in np.linspace(0, len(ids) - 1, max_scans).round().astype(int)]
    try:
        beta = float((info.get("params") or {}).get("beta", 1.0))
        faces, _ = load_training_faces(root, ids, model=model, beta=beta)
    except (KeyError, FileNotFoundError):
        return None
    return parameter_covariance(np.stack([pca.project(model, f) for f in faces]))


def prior_option(fn):
    """The ``--prior joint|diagonal`` option of fit/repair/sample."""
    return click.option(
        "--prior", type=click.Choice(["joint", "diagonal"]), default="joint", show_default=True,
        help="Parameter prior: 'joint' = covariance of the store's training parameters "
             "(regions correlate; falls back to 'diagonal' when the store holds no training "
             "faces), 'diagonal' = the per-region component variances.")(fn)


def load_prior(kind, store, model):
    """(prior_cov or None, name actually used)."""
    if kind == "joint":
        C = joint_prior(store, model)
        if C is not None:
            return C, "joint"
    return None, "diagonal"


def check_topology(model, store):
    """The reference the store was built with (:func:`pipeline.reference.store_reference`);
    InputError unless the model is on its topology (vertices and triangles)."""
    ref = store_reference(store)
    if model.n_vertices != len(ref.vertices) or np.asarray(model.faces).shape != ref.faces.shape \
            or not np.array_equal(np.asarray(model.faces), ref.faces):
        raise InputError(f"the model in {store!r} has {model.n_vertices} vertices and "
                         f"{len(model.faces)} triangles, not the topology of the reference it "
                         f"was built with ({len(ref.vertices)} vertices, {len(ref.faces)} "
                         "triangles)")
    return ref


def prepare_scan(path, units="mm", params=None, reference=None):
    """Read, clean and register a scan for a surface fit (to ``reference``, default
    the shipped one: the model's, from :func:`check_topology`).

    Returns dict: stem, scale (mm per unit), vertices/faces (cleaned, mm), registration
    (or None when a stage after cleanup failed) and why (the failure, '' if none).
    A scan that cannot be read or cleaned raises ScanError naming the scan."""
    stem = scan_stem(path)
    params = RegistrationParams() if params is None else params
    try:
        vertices, faces = read_mesh(path, units=units)
    except ScanError as exc:
        raise exc.with_scan(stem)
    reg, why = None, ""
    try:
        reg = register(vertices, faces, reference or load_reference(), params)
        cv, cf = reg.cleaned_vertices, reg.cleaned_faces
    except ScanError as exc:
        why = f"{exc.stage}: {exc.message} [{exc.reason}]"
        try:
            cl = cleanup(vertices, faces, params.cleanup)
        except ScanError as exc2:
            raise exc2.with_scan(stem)
        cv, cf = cl.vertices, cl.faces
    return dict(stem=stem, scale=units_scale(units), vertices=cv, faces=cf, registration=reg,
                why=why)


def start_pose(reg, basis):
    """The landmark stage's start for the surface fit: the similarity model frame -> scan
    that takes the model mean onto the registration's valid vertices, or None."""
    if reg is None or int(np.sum(reg.valid)) < 3:
        return None
    ok = np.asarray(reg.valid, bool)
    return similarity_procrustes(basis.mean[ok], reg.registered[ok]), None


def fit_prepared(model, sc, prior_cov=None, search="auto"):
    """:func:`stages.applications.fit_scan` of a scan read by :func:`prepare_scan`,
    started from its registration; a ScanError names the scan."""
    mb = model_basis(model)
    try:
        return fit_scan(model, sc["vertices"], sc["faces"], start_pose(sc["registration"], mb),
                        basis=mb, prior_cov=prior_cov, search=search)
    except ScanError as exc:
        raise exc.with_scan(sc["stem"])


def fit_document(stem, res, model, prior, why, scale):
    """The JSON of `mfm fit` / `mfm repair` for a :class:`stages.applications.ScanFit`."""
    s, R, t = res.pose
    names = [str(n) for n in model.region_names]
    sf = res.surface
    hy = res.hypotheses
    return {
        "scan": stem,
        "regions": names,
        "n_components": int(res.params.shape[0]),
        "parameters": {n: res.params[:, k].tolist() for k, n in enumerate(names)},
        "parameter_matrix": res.params.tolist(),
        "parameter_matrix_layout": "rows = components, columns = regions (mm)",
        "model_to_scan": {"scale": float(s), "rotation": np.asarray(R).tolist(),
                          "translation_mm": (np.asarray(t) / scale).tolist(),
                          "translation_units": "scan units"},
        "robust_residual_mm": sf.robust_rms,
        "inlier_scale_mm": sf.sigma,
        "inlier_share": sf.inlier_share,
        "scan_used": sf.scan_used,
        "measured_share": float(res.measured.mean()),
        "chi2": sf.chi2, "chi2_dof": int(sf.z.size), "chi2_p": sf.p,
        "prior": prior,
        "start": "landmarks" if res.plausible_start is not None else "pose search",
        "landmark_stage": why or "ok",
        "landmark_start_plausible": res.plausible_start,
        "chosen": hy[0],
        "runner_up": hy[1] if len(hy) > 1 else None,
        "hypotheses_tried": len(hy),
        "hypotheses": hy,
        "filled_vertices": np.flatnonzero(~res.measured).tolist(),
    }


def scan_distance(face, vertices):
    """Distance (V,) mm of each face vertex to the nearest scan vertex."""
    return KDTree(vertices).query(face)[0]


def draw_fit(path, scan_vertices, scan_faces, face, triangles, measured, pose, title):
    """PNG: the scan, the result (grey measured, orange filled by the model) and the
    result coloured by its distance to the scan, all in the model frame."""
    import matplotlib  # lazy: matplotlib, only pictures

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib, as above

    inv = invert_similarity(*pose)
    sv = apply_similarity(scan_vertices, *inv)
    fv = apply_similarity(face, *inv)
    fig, axes = plt.subplots(1, 3, figsize=(8.4, 3.4))
    draw_mesh(axes[0], sv, scan_faces)
    axes[0].set_title("scan", fontsize=8)
    draw_mesh(axes[1], fv, triangles, values=(~measured).astype(float), cmap="Oranges",
              vmin=-0.5, vmax=1.5)
    axes[1].set_title("result (orange: filled by the model)", fontsize=8)
    d = scan_distance(face, scan_vertices)
    m = draw_mesh(axes[2], fv, triangles, values=np.minimum(d, 10.0), cmap="magma", vmin=0,
                  vmax=10.0)
    axes[2].set_title("distance to the scan (mm)", fontsize=8)
    fig.colorbar(m, ax=axes[2], shrink=0.7, label="mm")
    lo, hi = np.nanmin(fv, 0), np.nanmax(fv, 0)
    for ax in axes:
        ax.set_xlim(lo[0] - 10, hi[0] + 10)
        ax.set_ylim(lo[1] - 10, hi[1] + 10)
        ax.set_aspect("equal")
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
