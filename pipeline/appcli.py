"""Shared I/O helpers of the application commands (``mfm fit|repair|animate|sample``):
loading the model, registering one scan file, drawing faces into a PNG."""
import os

import numpy as np

from stages.errors import InputError, ScanError


def load_model(store):
    """The :class:`stages.pca.RegionalModel` of a build's store (path or URL).

    Raises InputError (one line) when the store does not exist, is not an mfm
    store, or holds no complete model."""
    from pipeline.modelbuild import load_model as _load

    if store is None:
        raise InputError("--model STORE is required (the Zarr store written by `mfm build`)")
    model = _load(store)
    if model.n_vertices <= 0 or not len(model.components):
        raise InputError(f"the model in {store!r} is empty; rebuild it")
    return model


def scan_stem(path):
    return os.path.splitext(os.path.basename(os.fspath(path)))[0]


def register_file(path, units="mm"):
    """Read and register one scan file with the default stage parameters.

    Returns (registration, reference, scale mm-per-unit). A scan that cannot be read
    or registered raises ScanError naming the scan."""
    from pipeline.io import read_mesh, units_scale
    from pipeline.reference import load_reference
    from stages.register import RegistrationParams, register

    stem = scan_stem(path)
    try:
        vertices, faces = read_mesh(path, units=units)
        reg = register(vertices, faces, load_reference(), RegistrationParams())
    except ScanError as exc:
        raise exc.with_scan(stem)
    if not np.any(reg.valid):
        raise ScanError("resample", "too_little_data",
                        "registration found 0% of the face (no reference vertex hits the scan)",
                        stem)
    return reg, load_reference(), units_scale(units)


def to_reference_frame(face, reference_vertices):
    """A face (V, 3) moved by the similarity that best takes it onto the reference,
    for drawing in the reference's view (+z towards the viewer)."""
    from stages.applications import apply_similarity, similarity

    ok = np.isfinite(face).all(1)
    return apply_similarity(similarity(face[ok], reference_vertices[ok]), face)


def draw_faces(path, faces, triangles, titles=None, values=None, ncols=None, size=2.4,
               vmax=None, suptitle=None):
    """Draw faces (n, V, 3) (reference frame, mm) side by side into a PNG.

    values : (n, V) float, optional — per-vertex colour (e.g. error in mm)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.report import draw_mesh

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
