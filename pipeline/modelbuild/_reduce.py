"""Face sources and the Dask tree reduction that builds the regional model."""
import contextlib
import functools

import numpy as np

from stages.applications import parameter_covariance
from stages.model import pca
from stages.errors import InputError
from stages.model.model_quality import outlier_scores, select_outliers, whitened_parameters
from stages.geometry.procrustes import apply_similarity, similarity_procrustes

from ..store import open_store, read_stage
from ._params import as_model_params

try:  # optional: limits BLAS to one thread inside the Dask tasks
    from threadpoolctl import threadpool_limits
except ImportError:  # pragma: no cover
    threadpool_limits = None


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
        ctx = (contextlib.nullcontext() if threadpool_limits is None
               else threadpool_limits(limits=1, user_api="blas"))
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
    import dask.bag as db  # lazy: `mfm fit`/`repair` load a model without importing dask

    bag = db.from_sequence(chunks, npartitions=_partitions(len(chunks), client, parts))
    return _compute(bag.reduction(_Fold(task, combine), combine, split_every=2), client)


def _bag(chunks):
    import dask.bag as db  # lazy: as in _reduce

    return db.from_sequence(chunks, npartitions=max(1, len(chunks)))


# ---------------------------------------------------------------------------
# The reduction (arrays or store)


def reduce_model(load, ids, regions, reference, params=None, client=None, log=None):
    """Build the regional model from the faces ``load(ids)`` gives, chunk by chunk.

    Parameters
    ----------
    load : callable(list of ids) -> (faces (n, V, 3) mm, valid (n, V) bool)
    ids : list of scan ids (or row indices)
    regions : stages.template.regions.Regions
    reference : stages.template.reference.Reference
    params : ModelParams, or a dict of its fields (the others: defaults)
    client : dask.distributed.Client, optional (default: the synchronous scheduler; BLAS
        threads give the parallelism)

    Returns
    -------
    dict: model (RegionalModel), target (V, 3) the Procrustes mean, scores {id:
    (chi2, p, n_filled)}, flagged (list of ids), used (list of ids), dof, params (the
    ModelParams as a plain dict).
    """
    p = as_model_params(params)
    ids = list(ids)
    if len(ids) < p.min_scans:
        raise InputError(f"the model needs at least {p.min_scans} usable scans, "
                         f"got {len(ids)}")
    say = log or (lambda msg: None)
    chunks = [ids[i:i + p.chunk] for i in range(0, len(ids), p.chunk)]
    ref = np.asarray(reference.vertices, dtype=np.float64)
    target = ref
    for it in range(p.procrustes_rounds):
        s, c = _reduce(chunks, functools.partial(_mean_task, load=load, target=target),
                       _sum_pairs, client, p.partitions)
        new = target.copy()
        has = c > 0
        new[has] = s[has] / c[has, None]
        new = apply_similarity(new, *similarity_procrustes(new, ref, has))
        say(f"procrustes round {it + 1}: mean moved "
            f"{np.sqrt(np.mean(np.sum((new - target) ** 2, axis=1))):.4f} mm")
        target = new
    merge = _Merge(p.rank)

    def build(model, exclude):
        task = functools.partial(_pca_task, load=load, target=target, model=model,
                                 beta=p.beta, vertex_ids=regions.vertex_ids,
                                 rank=p.rank, exclude=frozenset(exclude))
        summ = _reduce(chunks, task, merge, client, p.partitions)
        return pca.model_from_summaries(summ, regions.names, regions.vertex_ids,
                                        regions.weights, reference.faces, p.components)

    model = None
    for r in range(p.fill_rounds):
        model = build(model, ())
        say(f"PCA pass {r + 1} on {len(ids)} scans")

    def score(m, exclude):
        rows = _compute(_bag(chunks).map(_score_task, load, target, m, p.beta).flatten(),
                        client)
        Z = np.stack([z for _, z, _ in rows])
        d2, pv, dof = outlier_scores(Z, [i not in exclude for i, _, _ in rows])
        zs.clear()
        zs.update({i: z for i, z, _ in rows})
        return {i: (float(s), float(q), n) for (i, _, n), s, q in zip(rows, d2, pv)}, dof

    flagged = []
    scores = {}
    zs = {}                     # id -> whitened parameters under the last scored model
    dof = int(model.n_components * model.n_regions)
    if p.qc:
        scores, dof = score(model, set())
        pv = np.array([scores[i][1] for i in ids])
        mask = select_outliers(pv, p.outlier_p, p.outlier_max_fraction)
        flagged = [i for i, m in zip(ids, mask) if m]
        if flagged:
            say(f"QC: {len(flagged)} model outlier(s), rebuilding without them")
            model = build(model, flagged)
            scores, dof = score(model, set(flagged))
    used = [i for i in ids if i not in set(flagged)]
    if not zs:
        score(model, set())
    return {"model": model, "target": target, "scores": scores, "flagged": flagged,
            "used": used, "dof": dof, "params": p.to_dict(),
            "prior_cov": _prior_covariance(model, [zs[i] for i in used])}


def _prior_covariance(model, Z):
    """The joint prior Σ (cK, cK) mm² of the parameters W (flattened i·K + k): the sample
    covariance of the training faces' parameters (:func:`stages.applications.parameter_covariance`),
    from their whitened parameters Z (n, K·c) region-major (z[k·c + j] = W[j, k] / σ_kj);
    None with fewer than cK + 1 faces (fit / repair / sample then use the per-region
    variances)."""
    c, K = model.n_components, model.n_regions
    if len(Z) < c * K + 1:          # too few faces for a covariance of full rank: none
        return None
    sd = np.sqrt(np.maximum(np.stack([np.asarray(v[:c], float) for v in model.variances],
                                     axis=1), 0.0))            # (c, K)
    W = np.stack([np.asarray(z, float).reshape(K, c).T * sd for z in Z])
    return parameter_covariance(W)


def build_from_arrays(faces, valid, regions, reference, params=None, client=None):
    """:func:`reduce_model` on in-memory faces (N, V, 3) mm and valid (N, V); ids are
    the row indices."""
    faces = np.asarray(faces)
    return reduce_model(ArrayFaces(faces, valid), list(range(len(faces))), regions,
                        reference, params, client)
