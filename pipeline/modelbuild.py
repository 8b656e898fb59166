"""Building the regional model over the store (DESIGN.md §2.5–2.6): generalised
Procrustes, missing-vertex filling, the incremental PCA as a Dask tree reduction
over chunks of scans, the LSFM-style χ² quality control, the ``model/`` group.

Every pass over the data is a ``dask.bag`` over chunks of scan ids split into P
partitions (P = the workers' threads): inside a partition each chunk is loaded,
aligned, filled and summarised in turn and merged into the partition's running
summary at once; the P partials are combined by ``Bag.reduction(..., split_every=2)``
(a binary tree). Memory is O(chunk · V + P · r · 3V_k), independent of the number of
scans. Passes:

1. Procrustes means (``procrustes_rounds``): align every face (valid vertices) to
   the current target (round 0: the reference), sum and count → new mean,
   re-aligned to the reference (frame and scale stay the reference's).
2. PCA (``fill_rounds``): align to the final mean; fill the missing vertices —
   round 0 from the warp (``registered`` already holds the warp fills), later rounds
   from the previous model (``project_partial`` on the valid vertices); per region
   ``summarize`` at rank r; ``merge`` pairwise.
3. QC: project every face; score its whitened parameters (Mahalanobis over the K·c
   values, χ²_{Kc}-type p-value, see ``stages.model_quality``); flag p < ``outlier_p``
   (at most ``outlier_max_fraction`` of the scans, the worst first), rebuild
   without them, score again with the clean model.
"""
import contextlib
import functools
import os

import numpy as np

from stages import pca
from stages.errors import InputError
from stages.model_quality import outlier_scores, select_outliers, whitened_parameters
from stages.procrustes import apply_similarity, similarity_procrustes

VERSION = "1"
MODEL_FLAG = "model_outlier"
DEFAULTS = {
    "components": 5,            # c per region
    "rank": 64,                 # r of the incremental SVD summaries
    "chunk": 32,                # scans per leaf of the tree reduction
    "procrustes_rounds": 3,     # rounds of generalised Procrustes
    "fill_rounds": 2,           # PCA passes (1 = warp fills only)
    "beta": 1.0,                # mm², prior weight of the model fill
    "outlier_p": 1e-4,          # flag faces with χ² upper-tail p below this
    "outlier_max_fraction": 0.1,
    "qc": True,
    "min_scans": 3,
    "partitions": None,         # P folds merged by the tree (None: the workers' threads)
}


def model_params(catalog):
    """The ``model:`` section of the catalog merged with the defaults (InputError if bad)."""
    sec = dict((catalog or {}).get("model") or {})
    bad = set(sec) - set(DEFAULTS)
    if bad:
        raise InputError(f"catalog model: unknown key(s) {', '.join(sorted(bad))} "
                         f"(known: {', '.join(DEFAULTS)})")
    p = {**DEFAULTS, **sec}
    if p["partitions"] is not None and (isinstance(p["partitions"], bool)
                                        or not isinstance(p["partitions"], int)
                                        or p["partitions"] < 1):
        raise InputError(f"catalog model.partitions must be null or an integer >= 1, "
                         f"not {p['partitions']!r}")
    for k in ("components", "rank", "chunk", "procrustes_rounds", "fill_rounds", "min_scans"):
        if isinstance(p[k], bool) or not isinstance(p[k], int) or p[k] < (0 if k.endswith("rounds") else 1):
            raise InputError(f"catalog model.{k} must be a positive integer, not {p[k]!r}")
    if p["fill_rounds"] < 1:
        raise InputError("catalog model.fill_rounds must be >= 1")
    if p["rank"] < p["components"]:
        raise InputError(f"catalog model.rank ({p['rank']}) must be >= components "
                         f"({p['components']})")
    for k in ("beta", "outlier_p", "outlier_max_fraction"):
        if isinstance(p[k], bool) or not isinstance(p[k], (int, float)) or p[k] < 0:
            raise InputError(f"catalog model.{k} must be a number >= 0, not {p[k]!r}")
    p["beta"], p["outlier_p"] = float(p["beta"]), float(p["outlier_p"])
    p["outlier_max_fraction"] = float(p["outlier_max_fraction"])
    p["qc"] = bool(p["qc"])
    return p


# ---------------------------------------------------------------------------
# Face sources (picklable: they travel to Dask workers)


class StoreFaces:
    """Loads (registered (n, V, 3) mm, valid (n, V) bool) of scans from the store's
    resample stage; invalid vertices hold the warp fills. Pickled with ``url`` (for
    Dask worker processes) it reopens the store there."""

    def __init__(self, root, url=None):
        self.root, self.url = root, url

    def __getstate__(self):
        return {"root": None if self.url else self.root, "url": self.url}

    def __setstate__(self, state):
        self.root, self.url = state["root"], state["url"]

    def __call__(self, ids):
        from .store import open_store, read_stage

        if self.root is None:
            self.root = open_store(self.url, mode="r")
        regs, vals = [], []
        for sid in ids:
            arrays, _ = read_stage(self.root, sid, "resample", names=["registered", "valid"])
            regs.append(np.asarray(arrays["registered"], dtype=np.float64))
            vals.append(np.asarray(arrays["valid"], dtype=bool))
        return np.stack(regs), np.stack(vals)


class ArrayFaces:
    """Faces held in memory: ids are row indices of faces (N, V, 3), valid (N, V)."""

    def __init__(self, faces, valid=None):
        self.faces = np.asarray(faces, dtype=np.float64)
        self.valid = (np.ones(self.faces.shape[:2], bool) if valid is None
                      else np.asarray(valid, dtype=bool))

    def __call__(self, ids):
        ids = np.asarray(list(ids), dtype=np.int64)
        return self.faces[ids], self.valid[ids]


# ---------------------------------------------------------------------------
# Per-chunk work (runs in Dask tasks)


def _one_blas_thread(fn):
    """Run ``fn`` with BLAS limited to one thread (threadpoolctl, when installed): the
    parallelism is Dask's; a multi-threaded OpenBLAS on a busy 2-core machine was
    measured 10x slower."""
    @functools.wraps(fn)
    def wrapper(*args, **kw):
        try:
            from threadpoolctl import threadpool_limits
            ctx = threadpool_limits(limits=1, user_api="blas")
        except ImportError:
            ctx = contextlib.nullcontext()
        with ctx:
            return fn(*args, **kw)
    return wrapper


def _align(faces, valid, target, target_w=None):
    """Similarity-align each face (valid vertices) to target (V, 3): (n, V, 3)."""
    out = np.empty_like(faces)
    for i, (f, v) in enumerate(zip(faces, valid)):
        w = v if target_w is None else v & target_w
        out[i] = apply_similarity(f, *similarity_procrustes(f, target, w))
    return out


def _fill(aligned, valid, model, beta):
    """Replace invalid vertices by the model fit to the valid ones (in place)."""
    for f, v in zip(aligned, valid):
        if model is not None and not v.all():
            g = pca.reconstruct(model, pca.project_partial(model, f, v, beta))
            f[~v] = g[~v]
    return aligned


def _prepared(load, ids, target, model, beta):
    faces, valid = load(ids)
    A = _align(faces, valid, target)
    return _fill(A, valid, model, beta), valid


@_one_blas_thread
def _mean_task(ids, load, target):
    faces, valid = load(ids)
    A = _align(faces, valid, target)
    vf = valid.astype(np.float64)
    return np.einsum("nv,nvk->vk", vf, A), vf.sum(axis=0)


@_one_blas_thread
def _pca_task(ids, load, target, model, beta, vertex_ids, rank, exclude):
    ids = [i for i in ids if i not in exclude]
    if not ids:
        return [pca.summarize(np.zeros((0, 3 * len(v))), rank) for v in vertex_ids]
    A, _ = _prepared(load, ids, target, model, beta)
    return pca.summarize_regions(A, vertex_ids, rank)


@_one_blas_thread
def _score_task(ids, load, target, model, beta):
    A, valid = _prepared(load, ids, target, model, beta)
    Z = whitened_parameters(model, A)
    return [(i, z, int((~v).sum())) for i, z, v in zip(ids, Z, valid)]


def _sum_pairs(items):
    items = list(items)
    s, c = items[0]
    s, c = s.copy(), c.copy()
    for a, b in items[1:]:
        s += a
        c += b
    return s, c


class _Merge:
    """Tree-merge of a sequence of region-summary lists (picklable callable)."""

    def __init__(self, rank):
        self.rank = rank

    @_one_blas_thread
    def __call__(self, items):
        items = list(items)
        while len(items) > 1:
            nxt = [pca.merge_regions(items[i], items[i + 1], self.rank)
                   for i in range(0, len(items) - 1, 2)]
            if len(items) % 2:
                nxt.append(items[-1])
            items = nxt
        return items[0]


def _compute(obj, client):
    if client is not None:
        return client.compute(obj).result()
    return obj.compute(scheduler="synchronous")


class _Fold:
    """Per-partition work of a reduction: run ``task`` on each chunk of the partition in
    turn and combine each result into the running one at once (one partial in memory)."""

    def __init__(self, task, combine):
        self.task, self.combine = task, combine

    def __call__(self, chunks):
        acc = None
        for ch in chunks:
            r = self.task(ch)
            acc = r if acc is None else self.combine([acc, r])
        return acc


def _partitions(n_chunks, client, parts=None):
    if parts is None:
        parts = 2
        if client is not None:
            try:
                parts = max(1, sum(client.nthreads().values()))
            except Exception:
                parts = 2
    return max(1, min(n_chunks, int(parts)))


def _reduce(chunks, task, combine, client, parts=None):
    """Tree reduction (``Bag.reduction``, ``split_every=2``) over P partitions of the chunk
    list, each partition folded chunk by chunk: memory O(P · partial), independent of
    the number of chunks; P = the workers' threads (2 without a client)."""
    import dask.bag as db

    bag = db.from_sequence(chunks, npartitions=_partitions(len(chunks), client, parts))
    return _compute(bag.reduction(_Fold(task, combine), combine, split_every=2), client)


def _bag(chunks):
    import dask.bag as db

    return db.from_sequence(chunks, npartitions=max(1, len(chunks)))


# ---------------------------------------------------------------------------
# The reduction (arrays or store)


def reduce_model(load, ids, regions, reference, params=None, client=None, log=None):
    """Build the regional model from the faces ``load(ids)`` gives, chunk by chunk.

    Parameters
    ----------
    load : callable(list of ids) -> (faces (n, V, 3) mm, valid (n, V) bool)
    ids : list of scan ids (or row indices)
    regions : stages.regions.Regions
    reference : stages.reference.Reference
    params : dict (see ``DEFAULTS``)
    client : dask.distributed.Client, optional (default: the synchronous scheduler; BLAS
        threads give the parallelism)

    Returns
    -------
    dict: model (RegionalModel), target (V, 3) the Procrustes mean, scores {id:
    (chi2, p, n_filled)}, flagged (list of ids), used (list of ids), dof.
    """
    p = {**DEFAULTS, **(params or {})}
    ids = list(ids)
    if len(ids) < p["min_scans"]:
        raise InputError(f"the model needs at least {p['min_scans']} usable scans, "
                         f"got {len(ids)}")
    say = log or (lambda msg: None)
    chunks = [ids[i:i + p["chunk"]] for i in range(0, len(ids), p["chunk"])]
    ref = np.asarray(reference.vertices, dtype=np.float64)
    target = ref
    for it in range(p["procrustes_rounds"]):
        s, c = _reduce(chunks, functools.partial(_mean_task, load=load, target=target),
                       _sum_pairs, client, p.get("partitions"))
        new = target.copy()
        has = c > 0
        new[has] = s[has] / c[has, None]
        new = apply_similarity(new, *similarity_procrustes(new, ref, has))
        say(f"procrustes round {it + 1}: mean moved "
            f"{np.sqrt(np.mean(np.sum((new - target) ** 2, axis=1))):.4f} mm")
        target = new
    merge = _Merge(p["rank"])

    def build(model, exclude):
        task = functools.partial(_pca_task, load=load, target=target, model=model,
                                 beta=p["beta"], vertex_ids=regions.vertex_ids,
                                 rank=p["rank"], exclude=frozenset(exclude))
        summ = _reduce(chunks, task, merge, client, p.get("partitions"))
        return pca.model_from_summaries(summ, regions.names, regions.vertex_ids,
                                        regions.weights, reference.faces, p["components"])

    model = None
    for r in range(p["fill_rounds"]):
        model = build(model, ())
        say(f"PCA pass {r + 1} on {len(ids)} scans")

    def score(m, exclude):
        rows = _compute(_bag(chunks).map(_score_task, load, target, m, p["beta"]).flatten(),
                        client)
        Z = np.stack([z for _, z, _ in rows])
        d2, pv, dof = outlier_scores(Z, [i not in exclude for i, _, _ in rows])
        return {i: (float(s), float(q), n) for (i, _, n), s, q in zip(rows, d2, pv)}, dof

    flagged = []
    scores = {}
    dof = int(model.n_components * model.n_regions)
    if p["qc"]:
        scores, dof = score(model, set())
        pv = np.array([scores[i][1] for i in ids])
        mask = select_outliers(pv, p["outlier_p"], p["outlier_max_fraction"])
        flagged = [i for i, m in zip(ids, mask) if m]
        if flagged:
            say(f"QC: {len(flagged)} model outlier(s), rebuilding without them")
            model = build(model, flagged)
            scores, dof = score(model, set(flagged))
    used = [i for i in ids if i not in set(flagged)]
    return {"model": model, "target": target, "scores": scores, "flagged": flagged,
            "used": used, "dof": dof, "params": p}


def build_from_arrays(faces, valid, regions, reference, params=None, client=None):
    """:func:`reduce_model` on in-memory faces (N, V, 3) mm and valid (N, V); ids are
    the row indices."""
    faces = np.asarray(faces)
    return reduce_model(ArrayFaces(faces, valid), list(range(len(faces))), regions,
                        reference, params, client)


# ---------------------------------------------------------------------------
# The store


def _regions_hash(regions):
    from .fingerprint import hash_arrays

    return hash_arrays({"names": np.asarray(regions.names), "weights": regions.weights})


def usable_scans(root, scan_ids):
    """(id, resample fingerprint) of scans with a committed resample stage, no
    failure and no flag other than the model's own: list of pairs."""
    from .store import scan_attrs, stage_fingerprint

    out = []
    for sid in scan_ids:
        fp = stage_fingerprint(root, sid, "resample")
        if fp is None:
            continue
        a = scan_attrs(root, sid)
        if a.get("failure"):
            continue
        other = [f for f in (a.get("flags") or []) if not str(f).startswith(MODEL_FLAG)]
        if other:
            continue
        out.append((sid, fp))
    return out


def model_fingerprint(usable, params, regions):
    """Hash of the usable scans' resample fingerprints, the model params, the regions
    and the code version."""
    from .fingerprint import hash_params

    return hash_params({"version": VERSION, "params": params, "regions": _regions_hash(regions),
                        "scans": sorted(usable)})


def _write_array(grp, name, a):
    a = np.ascontiguousarray(np.asarray(a))
    grp.create_array(name, shape=a.shape, dtype=a.dtype,
                     chunks=tuple(max(1, n) for n in a.shape) if a.ndim else "auto",
                     overwrite=True)
    if a.size:
        grp[name][...] = a


def write_model(root, result, fingerprint):
    """Write the ``model/`` group: arrays first, the commit marker last."""
    from .store import _jsonable

    m = result["model"]
    grp = root.require_group("model")
    grp.attrs.put({"committed": False})
    _write_array(grp, "weights", m.weights.astype(np.float64))
    _write_array(grp, "faces", np.asarray(m.faces, dtype=np.int64))
    _write_array(grp, "procrustes_mean", result["target"])
    for k, name in enumerate(m.region_names):
        g = grp.require_group(f"regions/{name}")
        _write_array(g, "vertex_ids", m.vertex_ids[k])
        _write_array(g, "mean", m.means[k])
        _write_array(g, "components", m.components[k])
        _write_array(g, "variances", m.variances[k])
    p = result["params"]
    grp.attrs.put(_jsonable({
        "c": p["components"], "r": p["rank"], "chunk": p["chunk"], "params": p,
        "region_names": [str(n) for n in m.region_names], "n_vertices": m.n_vertices,
        "scans_used": result["used"], "n_used": len(result["used"]),
        "flagged": result["flagged"], "dof": result["dof"], "version": VERSION,
        "fingerprint": fingerprint, "committed": True}))


def _update_flags(root, result, ids):
    from .store import scan_attrs, update_scan_attrs

    flagged = set(result["flagged"])
    for sid in ids:
        flags = [f for f in (scan_attrs(root, sid).get("flags") or [])
                 if not str(f).startswith(MODEL_FLAG)]
        vals = {}
        if sid in result["scores"]:
            chi, pv, nfill = result["scores"][sid]
            vals = {"outlier_chi2": chi, "outlier_p": pv, "model_filled": nfill,
                    "outlier_dof": result["dof"]}
            if sid in flagged:
                flags.append(f"{MODEL_FLAG}: chi2={chi:.1f} on {result['dof']} dof, p={pv:.2e}")
        update_scan_attrs(root, sid, flags=flags, **vals)


def build_model(root, catalog, scan_ids, client=None, reference=None, log=None):
    """Build (or skip, when up to date) the model of the store's usable scans.

    Parameters
    ----------
    root : zarr.Group (the store, writable)
    catalog : Catalog or dict (its ``model:`` section)
    scan_ids : iterable of str (the scans of the build)
    client : dask.distributed.Client, optional

    Returns
    -------
    dict: skipped (bool), fingerprint, n_used, flagged, c, r.
    """
    from pipeline.reference import load_reference
    from stages.regions import regions_from_reference

    params = model_params(catalog)
    reference = reference or load_reference()
    regions = regions_from_reference(reference)
    usable = usable_scans(root, list(scan_ids))
    fp = model_fingerprint(usable, params, regions)
    old = _model_attrs(root)
    if old and old.get("fingerprint") == fp:
        return {"skipped": True, "fingerprint": fp, "n_used": old.get("n_used"),
                "flagged": old.get("flagged", []), "c": old.get("c"), "r": old.get("r")}
    ids = [sid for sid, _ in usable]
    url = (catalog or {}).get("store") if client is not None else None
    if url is not None and "://" in str(url) and str(url).startswith("memory://"):
        url = None
    result = reduce_model(StoreFaces(root, url), ids, regions, reference, params, client, log)
    write_model(root, result, fp)
    _update_flags(root, result, ids)
    return {"skipped": False, "fingerprint": fp, "n_used": len(result["used"]),
            "flagged": result["flagged"], "c": params["components"], "r": params["rank"]}


def _model_attrs(root):
    try:
        a = root["model"].attrs.asdict()
    except (KeyError, Exception):
        return None
    return a if a.get("committed") is True else None


def load_model(store_url_or_root):
    """The :class:`stages.pca.RegionalModel` stored in a build's ``model/`` group.

    Raises InputError when the store, or a complete model in it, is missing."""
    from .store import open_store

    root = store_url_or_root
    if isinstance(root, (str, os.PathLike)):
        root = open_store(root, mode="r")
    a = _model_attrs(root)
    if a is None:
        raise InputError("the store holds no complete model (run `mfm build` first)")
    try:
        g = root["model"]
        names = [str(n) for n in a["region_names"]]
        ids, means, comps, variances = [], [], [], []
        for name in names:
            r = g[f"regions/{name}"]
            ids.append(np.asarray(r["vertex_ids"][...], dtype=np.int64))
            means.append(np.asarray(r["mean"][...], dtype=np.float64))
            comps.append(np.asarray(r["components"][...], dtype=np.float64))
            variances.append(np.asarray(r["variances"][...], dtype=np.float64))
        weights = np.asarray(g["weights"][...], dtype=np.float64)
        faces = np.asarray(g["faces"][...], dtype=np.int64)
    except KeyError as exc:
        raise InputError(f"the store's model is incomplete (missing {exc}); rebuild it")
    return pca.RegionalModel(np.asarray(names), ids, weights, means, comps, variances, faces,
                             int(a["n_vertices"]), int(a.get("n_used", 0)))


def model_info(store_url_or_root):
    """The ``model/`` attrs (c, r, scans_used, flagged, fingerprint, ...) or None."""
    from .store import open_store

    root = store_url_or_root
    if isinstance(root, (str, os.PathLike)):
        root = open_store(root, mode="r")
    return _model_attrs(root)


def export_model(root, out_dir):
    """Write ``model.npz`` and PLY meshes (mean; ±3σ of every component of every region).

    model.npz: faces (F, 3), region_names (K,), weights (V, K), and per region k
    ``vertex_ids_<name>``, ``mean_<name>`` (V_k, 3), ``components_<name>`` (3V_k, c),
    ``variances_<name>`` (c,), plus ``mean_face`` (V, 3). Returns the written paths."""
    from .io import write_ply

    m = load_model(root)
    os.makedirs(out_dir, exist_ok=True)
    arrays = {"faces": m.faces, "region_names": np.asarray(m.region_names),
              "weights": m.weights, "mean_face": m.mean_face()}
    for k, name in enumerate(m.region_names):
        arrays[f"vertex_ids_{name}"] = m.vertex_ids[k]
        arrays[f"mean_{name}"] = m.means[k]
        arrays[f"components_{name}"] = m.components[k]
        arrays[f"variances_{name}"] = m.variances[k]
    paths = [os.path.join(out_dir, "model.npz")]
    np.savez_compressed(paths[0], **arrays)
    paths.append(os.path.join(out_dir, "mean.ply"))
    write_ply(paths[-1], m.mean_face(), m.faces)
    c = m.n_components
    for k, name in enumerate(m.region_names):
        for j in range(c):
            for sign, tag in ((3.0, "plus3sd"), (-3.0, "minus3sd")):
                W = np.zeros((c, m.n_regions))
                W[j, k] = sign * np.sqrt(m.variances[k][j])
                paths.append(os.path.join(out_dir, f"{name}_pc{j + 1}_{tag}.ply"))
                write_ply(paths[-1], pca.reconstruct(m, W), m.faces)
    return paths


def load_training_faces(root, ids, model=None, beta=1.0, target=None):
    """Aligned, filled faces of scans (for the evaluation): (faces (n, V, 3) mm in the
    model frame, valid (n, V)). Aligned to the stored Procrustes mean; missing
    vertices from the warp, then from ``model`` when given."""
    if target is None:
        target = np.asarray(root["model/procrustes_mean"][...], dtype=np.float64)
    return _prepared(StoreFaces(root), list(ids), target, model, beta)


# ---------------------------------------------------------------------------
# Evaluation (DESIGN.md §4): C(c), G(c), S(c), regional vs global


def evaluate_faces(train, test, regions, triangles, c_max=10, test_valid=None,
                   n_samples=100, seed=0):
    """Compactness, generalisation and specificity of the regional model (c = 1..c_max
    per region, 5c parameters) beside a global PCA with the same number of parameters.

    Parameters
    ----------
    train : (N, V, 3) float, mm — aligned, complete training faces
    test : (M, V, 3) float, mm — aligned held-out faces (not in ``train``)
    regions : stages.regions.Regions
    triangles : (F, 3) int
    test_valid : (M, V) bool, optional — vertices where the error is measured

    Returns
    -------
    dict (JSON-able): c, params, regional {C, G, S, C_region, G_region, S_region},
    global {components, C, G, S}.
    """
    from stages.model_quality import compactness, generalisation, specificity

    train = np.asarray(train, dtype=np.float64)
    K = len(regions.names)
    cs = list(range(1, c_max + 1))
    rank = min(len(train) - 1, max(K * c_max, 64))
    reg = pca.fit_model(train, regions.names, regions.vertex_ids, regions.weights, triangles,
                        n_components=c_max, rank=rank)
    glo = pca.global_model(train, triangles, n_components=K * c_max, rank=rank)
    # compactness: variance kept / total variance (per region, and pooled over regions)
    tot = [float(np.sum(X.var(axis=0, ddof=1))) for X in pca.region_data(train, regions.vertex_ids)]
    Ck = np.stack([compactness(v, t, c_max) for v, t in zip(reg.variances, tot)], axis=1)
    Cpool = (Ck * np.asarray(tot)).sum(axis=1) / sum(tot)
    gtot = float(np.sum(train.reshape(len(train), -1).var(axis=0, ddof=1)))
    Cg = compactness(glo.variances[0], gtot, K * c_max)
    Gr = generalisation(reg, test, test_valid, cs, regions=regions.vertex_ids)
    Gg = generalisation(glo, test, test_valid, [K * c for c in cs], regions=regions.vertex_ids)
    Sr = specificity(reg, train, cs, n_samples, seed, regions=regions.vertex_ids)
    Sg = specificity(glo, train, [K * c for c in cs], n_samples, seed, regions=regions.vertex_ids)
    names = [str(n) for n in regions.names]

    def per_region(A):
        return {n: [float(x) for x in A[:, k]] for k, n in enumerate(names)}

    return {
        "c": cs, "params": [K * c for c in cs], "n_train": int(len(train)),
        "n_test": int(len(test)), "regions": names,
        "regional": {"C": Cpool.tolist(), "G": Gr["G"].tolist(), "S": Sr["S"].tolist(),
                     "C_region": per_region(Ck), "G_region": per_region(Gr["G_region"]),
                     "S_region": per_region(Sr["S_region"])},
        "global": {"components": [K * c for c in cs], "C": Cg[[K * c - 1 for c in cs]].tolist(),
                   "G": Gg["G"].tolist(), "S": Sg["S"].tolist(),
                   "G_region": per_region(Gg["G_region"])},
    }


def split_train_test(ids, test_fraction=0.2):
    """Deterministic split: every ⌈1/test_fraction⌉-th id is held out. (train, test)."""
    ids = list(ids)
    step = max(2, int(round(1.0 / test_fraction)))
    test = ids[step - 1::step]
    held = set(test)
    return [i for i in ids if i not in held], test


def split_model(load, train_ids, test_ids, regions, reference, params=None, client=None,
                log=None):
    """Everything the evaluation of one split uses, from the training split only.

    The Procrustes mean and the fill model are built by :func:`reduce_model` (the code
    path of the build: generalised Procrustes, warp fills, then fills from the model)
    on ``train_ids`` alone, QC off (the ids are the build's QC-passed scans). The
    training faces are aligned to that mean and filled from that model; the held-out
    faces are aligned to the same mean (similarity, on their own valid vertices) and
    their missing vertices filled from the training-split model — no held-out face
    enters the mean, the fills or the model.

    Returns dict: train (n, V, 3) mm, test (m, V, 3) mm, test_valid (m, V) bool,
    target (V, 3), model (the training-split RegionalModel).
    """
    p = {**DEFAULTS, **(params or {}), "qc": False}
    held = set(test_ids)
    if held & set(train_ids):
        raise InputError("the held-out scans must not be in the training split")
    res = reduce_model(load, list(train_ids), regions, reference, p, client, log)
    target, model = res["target"], res["model"]
    train, _ = _prepared(load, list(train_ids), target, model, p["beta"])
    test, test_valid = _prepared(load, list(test_ids), target, model, p["beta"])
    return {"train": train, "test": test, "test_valid": test_valid, "target": target,
            "model": model}


def evaluate_store(root, c_max=10, test_fraction=0.2, n_samples=100, seed=0, client=None,
                   log=None):
    """:func:`evaluate_faces` on the model's scans, without leaking the held-out faces.

    The build's usable scans (``scans_used``) are split into train/test; the stored
    model (fitted on all of them) is NOT used for anything but its regions and
    parameters: :func:`split_model` rebuilds the Procrustes mean and the fill model on
    the training split, so G(c) is measured on faces that influenced nothing it uses.
    G is measured on the held-out faces' valid vertices only (fit to those vertices
    only), the same vertices for the regional and the global model."""
    from pipeline.reference import load_reference
    from stages.regions import regions_from_arrays

    info = model_info(root)
    if info is None:
        raise InputError("the store holds no complete model (run `mfm build` first)")
    model = load_model(root)
    ids = list(info["scans_used"])
    train_ids, test_ids = split_train_test(ids, test_fraction)
    if len(train_ids) < 3 or not test_ids:
        raise InputError(f"evaluation needs at least 5 scans in the model, it has {len(ids)}")
    params = {k: v for k, v in (info.get("params") or {}).items() if k in DEFAULTS}
    params["min_scans"] = min(int(params.get("min_scans", 3)), len(train_ids))
    reference = load_reference()
    regions = regions_from_arrays(model.region_names, model.weights)
    split = split_model(StoreFaces(root), train_ids, test_ids, regions, reference, params,
                        client, log)
    out = evaluate_faces(split["train"], split["test"], regions, reference.faces, c_max,
                         split["test_valid"], n_samples, seed)
    out["source"] = "store"
    out["split"] = {"train": [str(i) for i in train_ids], "test": [str(i) for i in test_ids],
                    "models_fitted_on": "training split (Procrustes mean, fills, PCA)"}
    return out


def plot_evaluation(result, path):
    """PNG of C, G, S against the number of parameters: regional (K·c) vs global."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = result["params"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for ax, key, title, unit in zip(axes, "CGS", ("compactness C", "generalisation G",
                                                 "specificity S"), ("fraction", "mm", "mm")):
        ax.plot(x, result["regional"][key], "o-", label=f"regional ({len(result['regions'])} × c)")
        ax.plot(x, result["global"][key], "s--", label="global (same parameters)")
        ax.set_xlabel("parameters (regions × c, or global components)")
        ax.set_ylabel(unit)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"mfm evaluate: {result['n_train']} training, {result['n_test']} held-out faces"
                 f" ({result.get('source', '')})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
