"""The colour model over the store (DESIGN.md §2.8, issue 27 item 3): a per-region
colour PCA with the shape model's regions and blending, over the shape model's
scans that have colour, stored beside the shape model in ``colour_model/``.

The shape model is not touched: it is built first, from the resample stage only;
this module reads the shape model's ``scans_used`` and each scan's ``colour`` stage
(``colour`` (V, 3) sRGB, ``valid`` (V,)). The same incremental machinery as shape
(:mod:`stages.model.pca` summaries, the Dask tree reduction of ``_reduce``) on
(V, 3) colours in the model's colour space (CIELAB by default: the held-out
generalisation figures of benchmarks/results/colour.json) instead of mm; no
Procrustes (colour has no pose). Missing colour is filled as missing shape is:
first pass from the mean colour, later passes from the previous colour model
(``project_partial``).
"""
import functools
import os

import numpy as np

from stages.errors import ScanError
from stages.model import colour as MC
from stages.model import pca
from stages.registration.colour import colour_at_points

from ..fingerprint import hash_arrays, hash_params
from ..io import read_colour, read_mesh, write_ply
from ..store import _jsonable, open_store, read_stage, stage_attrs, write_array
from ._colour_params import SPACE_NAMES, ColourModelParams, colour_model_params  # noqa: F401
from ._reduce import _Merge, _one_blas_thread, _reduce

VERSION = "1"
GROUP = "colour_model"
STAGE = "colour"


class StoreColours:
    """Loads (colour (n, V, 3) in the model space, valid (n, V)) of scans' colour stage."""

    def __init__(self, root, space, url=None):
        self.root, self.space, self.url = root, space, url

    def __getstate__(self):
        return {"root": None if self.url else self.root, "url": self.url, "space": self.space}

    def __setstate__(self, state):
        self.root, self.url, self.space = state["root"], state["url"], state["space"]

    def __call__(self, ids):
        if self.root is None:
            self.root = open_store(self.url, mode="r")
        cols, vals = [], []
        for sid in ids:
            a, _ = read_stage(self.root, sid, STAGE, names=["colour", "valid"])
            cols.append(MC.to_space(stored_srgb(a["colour"]), self.space))
            vals.append(np.asarray(a["valid"], bool))
        return np.stack(cols), np.stack(vals)


class ArrayColours:
    """Colours in memory (sRGB (N, V, 3), valid (N, V)); ids are row indices."""

    def __init__(self, srgb, valid, space):
        self.data = MC.to_space(np.asarray(srgb, np.float64), space)
        self.valid = np.asarray(valid, bool)

    def __call__(self, ids):
        ids = np.asarray(list(ids), np.int64)
        return self.data[ids], self.valid[ids]


class _OneBlasThread:
    """``fn`` with BLAS limited to one thread (as ``_reduce._one_blas_thread``), picklable
    for Dask workers."""

    def __init__(self, fn):
        self.fn = fn

    def __call__(self, *args, **kw):
        return _one_blas_thread(self.fn)(*args, **kw)


def stored_srgb(a):
    """A colour stage's stored ``colour`` (uint16 sRGB codes, or float) as sRGB in [0, 1]."""
    a = np.asarray(a)
    return a.astype(np.float64) / 65535.0 if a.dtype == np.uint16 else a.astype(np.float64)


def _mean_task(ids, load):
    c, v = load(ids)
    vf = v.astype(np.float64)
    return np.einsum("nv,nvk->vk", vf, c), vf.sum(axis=0)


def _sum_pairs(items):
    items = list(items)
    s, c = items[0][0].copy(), items[0][1].copy()
    for a, b in items[1:]:
        s += a
        c += b
    return s, c


def _filled(load, ids, mean, model, beta):
    c, v = load(ids)
    for x, ok in zip(c, v):
        if ok.all():
            continue
        fill = mean if model is None else pca.reconstruct(
            model, pca.project_partial(model, x, ok, beta))
        x[~ok] = fill[~ok]
    return c, v


def _pca_task(ids, load, mean, model, beta, vertex_ids, rank):
    c, _ = _filled(load, ids, mean, model, beta)
    return pca.summarize_regions(c, vertex_ids, rank)


def reduce_colour(load, ids, regions, faces, params=ColourModelParams(), client=None,
                  parts=None):
    """The per-region colour model of the colours ``load(ids)`` gives.

    Returns dict: model (RegionalModel in the colour space's units), mean (V, 3) the
    per-vertex mean of the valid colours (model space), used (ids), params."""
    ids = list(ids)
    chunks = [ids[i:i + params.chunk] for i in range(0, len(ids), params.chunk)]
    s, n = _reduce(chunks, _OneBlasThread(functools.partial(_mean_task, load=load)),
                   _sum_pairs, client, parts)
    mean = np.zeros_like(s)
    has = n > 0
    mean[has] = s[has] / n[has, None]
    if (~has).any():                     # a vertex no scan coloured: the mean of the others
        mean[~has] = mean[has].mean(0) if has.any() else 0.0
    merge = _Merge(params.rank)
    model = None
    for _ in range(params.fill_rounds):
        task = _OneBlasThread(functools.partial(
            _pca_task, load=load, mean=mean, model=model, beta=params.beta,
            vertex_ids=regions.vertex_ids, rank=params.rank))
        summ = _reduce(chunks, task, merge, client, parts)
        model = pca.model_from_summaries(summ, regions.names, regions.vertex_ids,
                                         regions.weights, faces, params.components)
    return {"model": model, "mean": mean, "used": ids, "params": params.to_dict(),
            "coverage": n / max(len(ids), 1)}


def coloured_scans(root, scan_ids):
    """(id, colour fingerprint) of the scans with a committed colour stage that coloured
    at least one vertex (a file without colour commits an empty one): list."""
    out = []
    for sid in scan_ids:
        a = stage_attrs(root, sid, STAGE)
        if a is not None and a.get("fingerprint") and (a.get("n_coloured") or 0) > 0:
            out.append((sid, a["fingerprint"]))
    return out


def write_colour_model(root, result, fingerprint):
    """The ``colour_model/`` group: arrays first, the commit marker last."""
    m = result["model"]
    grp = root.require_group(GROUP)
    grp.attrs.put({"committed": False})
    write_array(grp, "vertex_mean", result["mean"])
    write_array(grp, "vertex_coverage", result["coverage"])
    for k, name in enumerate(m.region_names):
        g = grp.require_group(f"regions/{name}")
        write_array(g, "mean", m.means[k])
        write_array(g, "components", m.components[k])
        write_array(g, "variances", m.variances[k])
    grp.attrs.put(_jsonable({
        "space": result["params"]["space"], "c": result["params"]["components"],
        "params": result["params"], "region_names": [str(n) for n in m.region_names],
        "scans_used": result["used"], "n_used": len(result["used"]), "version": VERSION,
        "fingerprint": fingerprint, "committed": True}))


def colour_model_info(root):
    """The ``colour_model/`` attrs, or None when there is no committed colour model."""
    try:
        a = root[GROUP].attrs.asdict()
    except Exception:
        return None
    return a if a.get("committed") is True else None


def build_colour_model(root, shape_used, regions, faces, params=ColourModelParams(),
                       client=None, url=None, log=None):
    """Build (or skip when up to date) the colour model over the shape model's scans
    ``shape_used`` that have colour; fewer than ``params.min_scans``: no colour model
    (an old one is marked not committed). Returns a summary dict."""
    have = coloured_scans(root, shape_used)
    fp = hash_params({"version": VERSION, "params": params.to_dict(), "scans": sorted(have),
                      "regions": hash_arrays({"names": np.asarray(regions.names),
                                              "weights": regions.weights})})
    old = colour_model_info(root)
    if old and old.get("fingerprint") == fp:
        return {"skipped": True, "n_used": old.get("n_used"), "fingerprint": fp}
    if len(have) < params.min_scans:
        if old:
            root[GROUP].attrs.put({"committed": False})
        return {"skipped": False, "n_used": len(have), "fingerprint": None,
                "reason": f"{len(have)} coloured scan(s), at least {params.min_scans} needed"}
    ids = [sid for sid, _ in have]
    result = reduce_colour(StoreColours(root, params.space, url), ids, regions, faces,
                           params, client)
    write_colour_model(root, result, fp)
    if log:
        log(f"colour model ({params.space}) on {len(ids)} coloured scans")
    return {"skipped": False, "n_used": len(ids), "fingerprint": fp}


def load_colour_model(root):
    """(RegionalModel in the stored space's units, space) of ``colour_model/``, or None."""
    a = colour_model_info(root)
    if a is None:
        return None
    g = root[GROUP]
    shape = root["model"]
    names = [str(n) for n in a["region_names"]]
    ids, means, comps, variances = [], [], [], []
    for name in names:
        r = g[f"regions/{name}"]
        ids.append(np.asarray(shape[f"regions/{name}/vertex_ids"][...], np.int64))
        means.append(np.asarray(r["mean"][...], np.float64))
        comps.append(np.asarray(r["components"][...], np.float64))
        variances.append(np.asarray(r["variances"][...], np.float64))
    weights = np.asarray(shape["weights"][...], np.float64)
    model = pca.RegionalModel(np.asarray(names), ids, weights, means, comps, variances,
                              np.asarray(shape["faces"][...], np.int64), weights.shape[0],
                              int(a.get("n_used", 0)))
    return model, a["space"]


def mean_colour_u8(model, space):
    """The colour model's blended mean as (V, 3) uint8 sRGB (PLY vertex colours)."""
    return np.round(MC.from_space(model.mean_face(), space) * 255).astype(np.uint8)


def export_colour_model(root, out_dir, shape_mean, faces):
    """``colour_model.npz`` and the colour modes as PLYs on the mean shape
    (``colour_<region>_pc<j>_plus3sd.ply`` / ``minus3sd``, and ``colour_mean.ply``);
    nothing without a colour model. Returns the written paths.

    colour_model.npz: space, region_names, and per region ``mean_<name>`` (V_k, 3),
    ``components_<name>`` (3V_k, c), ``variances_<name>`` (c,) in the space's units,
    plus ``mean_colour`` (V, 3) sRGB in [0, 1]."""
    got = load_colour_model(root)
    if got is None:
        return []
    m, space = got
    arrays = {"space": np.asarray(space), "region_names": np.asarray(m.region_names),
              "mean_colour": MC.from_space(m.mean_face(), space)}
    for k, name in enumerate(m.region_names):
        arrays[f"mean_{name}"] = m.means[k]
        arrays[f"components_{name}"] = m.components[k]
        arrays[f"variances_{name}"] = m.variances[k]
    paths = [os.path.join(out_dir, "colour_model.npz")]
    np.savez_compressed(paths[0], **arrays)
    paths.append(os.path.join(out_dir, "colour_mean.ply"))
    write_ply(paths[-1], shape_mean, faces, vertex_colors=mean_colour_u8(m, space))
    c = m.n_components
    for k, name in enumerate(m.region_names):
        for j in range(c):
            if not m.variances[k][j] > 0:
                continue
            for sign, tag in ((3.0, "plus3sd"), (-3.0, "minus3sd")):
                W = np.zeros((c, m.n_regions))
                W[j, k] = sign * np.sqrt(m.variances[k][j])
                col = MC.from_space(pca.reconstruct(m, W), space)
                paths.append(os.path.join(out_dir, f"colour_{name}_pc{j + 1}_{tag}.ply"))
                write_ply(paths[-1], shape_mean, faces,
                          vertex_colors=np.round(col * 255).astype(np.uint8))
    return paths


def sample_store_colours(store, n, seed=0, sigma=1.0):
    """``n`` random colours from a store's colour model, (sRGB (n, V, 3) uint8, parameters
    (n, c, K)), or None without a colour model: W ~ N(0, σ²_k) per region column times
    ``sigma`` (``stages.model.pca.sample_parameters``), from their own random stream
    (``seed`` + 1), so the shape samples of the same seed are unchanged."""
    root = open_store(store, mode="r") if isinstance(store, (str, bytes)) or hasattr(
        store, "__fspath__") else store
    got = load_colour_model(root)
    if got is None:
        return None
    m, space = got
    W = pca.sample_parameters(m, n, np.random.default_rng([int(seed), 1])) * sigma
    cols = np.stack([MC.from_space(pca.reconstruct(m, w), space) for w in W])
    return np.round(cols * 255).astype(np.uint8), W


def fit_scan_colour(store, scan_path, units, face_mm, max_distance=2.0, beta=1.0):
    """The colour of a fitted or repaired face (``face_mm`` (V, 3), the scan's frame, mm)
    from a scan file and a store's colour model: the scan's colour at the closest surface
    point of every face vertex within ``max_distance`` mm
    (``stages.registration.colour.colour_at_points``), the colour model fitted to it
    (``stages.model.colour.fit_colour``).

    Returns None (no colour model, or a scan without colour: then ``reason``) or a dict:
    measured (V, 3) sRGB and measured_valid (V,), model (V, 3) sRGB (the model's colour on
    every vertex), combined (V, 3) (measured where read, the model elsewhere, with a
    transition: ``stages.model.colour.blend_measured``), weight (V,) of the measured colour,
    params (c, K), space."""
    root = open_store(store, mode="r") if isinstance(store, (str, bytes)) or hasattr(
        store, "__fspath__") else store
    got = load_colour_model(root)
    if got is None:
        return None
    m, space = got
    try:
        v, f = read_mesh(scan_path, units=units)
        src = read_colour(scan_path, n_vertices=len(v))
    except ScanError as exc:
        return {"reason": f"{exc.reason}: {exc.message}"}
    kw = (dict(vertex_colours=src.colours) if src.kind == "vertex"
          else dict(uv=src.uv, image=src.image))
    col, ok = colour_at_points(face_mm, v, f, max_distance, **kw)
    W, model_col = MC.fit_colour(m, space, col, ok, beta)
    combined, weight = MC.blend_measured(col, ok, model_col, m.faces)
    return {"measured": col, "measured_valid": ok, "model": model_col, "combined": combined,
            "weight": weight, "params": W, "space": space}
