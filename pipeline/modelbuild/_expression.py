"""The expression model over the store (DESIGN.md §2.9, issue 28 item 4), beside the
identity model in ``model/expression``.

Pairs: every usable expression scan (declared subject, non-neutral expression) with its
subject's neutral scan (the first usable one by id). Each pair's offset (expression
minus neutral, aligned on what does not move: :mod:`stages.model.expression`) is read
from the resample stage of both scans; the offsets are summarised chunk by chunk and the
summaries merged by the Dask tree reduction of the identity model (``_reduce``). The
group is rebuilt only when its fingerprint changes (the pairs' resample fingerprints and
labels, the parameters, the regions, the version); no metadata or no subject with a
neutral and an expression scan: no expression model (an old one is marked not
committed, so fit and animate do not use a model of other scans).
"""
import functools
import os
from dataclasses import asdict, dataclass

import numpy as np

from stages.model import expression as EX
from stages.model import pca
from stages.template.regions import regions_from_reference

from ..fingerprint import hash_arrays, hash_params
from ..io import write_ply
from ..reference import store_reference
from ..store import _jsonable, open_store, read_stage
from ._reduce import _one_blas_thread, _reduce
from ._store import usable_scans

VERSION = "1"
GROUP = "model/expression"


@dataclass(frozen=True)
class ExpressionModelParams:
    """components m (global PCA of the offsets); rank r of the summaries; keep / rounds
    of the trimmed alignment on the stable vertices; fill_rounds (>= 1; later passes fill
    missing offsets from the previous model); beta (mm²) of that fill; chunk: pairs per
    task; min_pairs: fewer pairs -> no model."""

    components: int = 10
    rank: int = 64
    keep: float = 0.5
    rounds: int = 4
    fill_rounds: int = 2
    beta: float = 1.0
    chunk: int = 16
    min_pairs: int = 2

    def to_dict(self):
        return asdict(self)


def expression_pairs(metadata, usable):
    """(neutral id, expression id, label, subject) of every usable expression scan whose
    subject has a usable neutral scan: sorted list. ``usable``: scan ids."""
    by_subject = {}
    for sid in sorted(usable):
        row = (metadata.rows or {}).get(sid) or {}
        subject = (row.get("subject") or "").strip()
        if subject:
            by_subject.setdefault(subject, []).append(sid)
    pairs = []
    for subject, sids in sorted(by_subject.items()):
        neutral = [s for s in sids if metadata.is_neutral(s)]
        if not neutral:
            continue
        for s in sids:
            if not metadata.is_neutral(s):
                pairs.append((neutral[0], s, metadata.rows[s]["expression"].strip(), subject))
    return pairs


class StoreOffsets:
    """Loads the offsets (n, V, 3) and valid (n, V) of pairs from the store's resample
    stage (picklable with ``url`` for Dask worker processes)."""

    def __init__(self, root, frame, stable, keep, rounds, url=None):
        self.root, self.url = root, url
        self.frame, self.stable, self.keep, self.rounds = frame, stable, keep, rounds

    def __getstate__(self):
        d = dict(self.__dict__)
        d["root"] = None if self.url else self.root
        return d

    def __setstate__(self, state):
        self.__dict__.update(state)

    def _face(self, sid):
        a, _ = read_stage(self.root, sid, "resample", names=["registered", "valid"])
        return np.asarray(a["registered"], np.float64), np.asarray(a["valid"], bool)

    def __call__(self, pairs):
        if self.root is None:
            self.root = open_store(self.url, mode="r")
        D, V = [], []
        for neutral, expr, _, _ in pairs:
            n, nv = self._face(neutral)
            x, xv = self._face(expr)
            d, v = EX.expression_offset(n, nv, x, xv, self.frame, self.stable, self.keep,
                                        self.rounds)
            D.append(d)
            V.append(v)
        return np.stack(D), np.stack(V)


@_one_blas_thread
def _summary_task(pairs, load, labels, model, beta, rank):
    D, valid = load(pairs)
    if model is not None:
        D = EX.fill_offsets(model, D, valid, beta)
    sums = np.zeros((len(labels),) + D.shape[1:])
    counts = np.zeros(len(labels), np.int64)
    for d, (_, _, lab, _) in zip(D, pairs):
        sums[labels.index(lab)] += d
        counts[labels.index(lab)] += 1
    return pca.summarize(D.reshape(len(D), -1), rank), sums, counts


class _Combine:
    def __init__(self, rank):
        self.rank = rank

    @_one_blas_thread
    def __call__(self, items):
        items = list(items)
        s, sums, counts = items[0]
        sums, counts = sums.copy(), counts.copy()
        for s2, a, c in items[1:]:
            s = pca.merge(s, s2, self.rank)
            sums += a
            counts += c
        return s, sums, counts


def reduce_expression(load, pairs, stable, params=ExpressionModelParams(), client=None):
    """The :class:`stages.model.expression.ExpressionModel` of the pairs' offsets."""
    labels = sorted({p[2] for p in pairs})
    chunks = [pairs[i:i + params.chunk] for i in range(0, len(pairs), params.chunk)]
    model = None
    for _ in range(max(params.fill_rounds, 1)):
        task = functools.partial(_summary_task, load=load, labels=labels, model=model,
                                 beta=params.beta, rank=params.rank)
        summ, sums, counts = _reduce(chunks, task, _Combine(params.rank), client)
        model = EX.model_from_summary(summ, labels, sums, counts, stable, params.components,
                                      params.rank)
    return model


def expression_info(root):
    """The ``model/expression`` attrs, or None when there is no committed expression model."""
    try:
        a = root[GROUP].attrs.asdict()
    except Exception:
        return None
    return a if a.get("committed") is True else None


def _write_array(grp, name, a):
    a = np.ascontiguousarray(np.asarray(a))
    grp.create_array(name, shape=a.shape, dtype=a.dtype,
                     chunks=tuple(max(1, n) for n in a.shape), overwrite=True)
    if a.size:
        grp[name][...] = a


def write_expression_model(root, model, pairs, params, fingerprint):
    """The ``model/expression`` group: arrays first, the commit marker last."""
    grp = root.require_group(GROUP)
    grp.attrs.put({"committed": False})
    _write_array(grp, "components", model.components)
    _write_array(grp, "variances", model.variances)
    _write_array(grp, "label_means", model.label_means)
    _write_array(grp, "label_counts", model.label_counts)
    _write_array(grp, "stable", model.stable.astype(np.uint8))
    grp.attrs.put(_jsonable({
        "labels": list(model.labels), "m": model.n_components, "n_pairs": len(pairs),
        "subjects": len({p[3] for p in pairs}), "pairs": [list(p) for p in pairs],
        "params": params.to_dict(), "version": VERSION, "fingerprint": fingerprint,
        "committed": True}))


def load_expression_model(store_url_or_root):
    """The store's :class:`stages.model.expression.ExpressionModel`, or None."""
    root = store_url_or_root
    if not hasattr(root, "attrs"):
        root = open_store(root, mode="r")
    a = expression_info(root)
    if a is None:
        return None
    g = root[GROUP]
    return EX.ExpressionModel(np.asarray(g["components"][...], np.float64),
                              np.asarray(g["variances"][...], np.float64),
                              tuple(str(x) for x in a["labels"]),
                              np.asarray(g["label_means"][...], np.float64),
                              np.asarray(g["label_counts"][...], np.int64),
                              np.asarray(g["stable"][...], bool), int(a.get("n_pairs", 0)))


def build_expression_model(root, catalog, metadata, scan_ids, client=None, reference=None,
                           log=None, index=None, params=ExpressionModelParams()):
    """Build (or skip, when up to date) the expression model of the build's scans.

    ``metadata``: the build's :class:`pipeline.metadata.Metadata` (None: no model);
    ``scan_ids``: the registered scans. Returns a summary dict (skipped, n_pairs,
    subjects, labels, fingerprint, reason when there is no model)."""
    say = log or (lambda msg: None)
    pairs = [] if metadata is None else expression_pairs(
        metadata, [s for s, _ in usable_scans(root, list(scan_ids), index)])
    old = expression_info(root)
    if len(pairs) < params.min_pairs:
        if old:
            root[GROUP].attrs.put({**old, "committed": False})
        return {"skipped": False, "n_pairs": len(pairs), "fingerprint": None,
                "reason": f"{len(pairs)} expression scan(s) with their subject's neutral, "
                          f"at least {params.min_pairs} needed"}
    reference = reference or store_reference(root)
    regions = regions_from_reference(reference)
    fps = {s: f for s, f in usable_scans(root, sorted({x for p in pairs for x in p[:2]}), index)}
    fp = hash_params({"version": VERSION, "params": params.to_dict(),
                      "pairs": [[n, fps[n], e, fps[e], lab] for n, e, lab, _ in pairs],
                      "regions": hash_arrays({"names": np.asarray(regions.names),
                                              "weights": regions.weights}),
                      "frame": hash_arrays({"v": np.asarray(reference.vertices, np.float64)})})
    labels = sorted({p[2] for p in pairs})
    summary = {"n_pairs": len(pairs), "subjects": len({p[3] for p in pairs}), "labels": labels,
               "fingerprint": fp}
    if old and old.get("fingerprint") == fp:
        return {"skipped": True, **summary}
    url = (catalog or {}).get("store") if client is not None else None
    if url is not None and str(url).startswith("memory://"):
        url = None
    stable = EX.stable_candidates(regions)
    load = StoreOffsets(root, np.asarray(reference.vertices, np.float64), stable, params.keep,
                        params.rounds, url)
    model = reduce_expression(load, pairs, stable, params, client)
    write_expression_model(root, model, pairs, params, fp)
    say(f"expression model: {len(pairs)} offsets of {summary['subjects']} subjects "
        f"({', '.join(labels)}), {model.n_components} components")
    return {"skipped": False, **summary}


def export_expression_model(root, out_dir, mean_face, faces, n_modes=5):
    """Write the store's expression model for ``mfm export --what model`` (nothing when
    there is none): ``expression_model.npz`` (``components`` (3V, m), ``variances``
    (m,) mm², ``labels`` (L,), ``label_means`` (L, V, 3) mm, ``label_counts`` (L,),
    ``stable`` (V,) bool, ``n_train``; a face with expression is x = identity + E e,
    model frame), ``expression_<label>.ply`` (the mean face with each named mean
    offset) and ``expression_pc<j>_plus3sd.ply`` / ``_minus3sd`` (the mean face +- 3
    sigma_j e_j, the first ``n_modes`` components). Returns the written paths."""
    em = load_expression_model(root)
    if em is None:
        return []
    paths = [os.path.join(out_dir, "expression_model.npz")]
    np.savez_compressed(paths[0], components=em.components, variances=em.variances,
                        labels=np.asarray(em.labels), label_means=em.label_means,
                        label_counts=em.label_counts, stable=em.stable,
                        n_train=np.int64(em.n_train))
    for label in em.labels:
        paths.append(os.path.join(out_dir, f"expression_{label}.ply"))
        write_ply(paths[-1], mean_face + em.label_offset(label), faces)
    for j in range(min(n_modes, em.n_components)):
        e = np.zeros(em.n_components)
        for sign, tag in ((3.0, "plus3sd"), (-3.0, "minus3sd")):
            e[j] = sign * np.sqrt(em.variances[j])
            paths.append(os.path.join(out_dir, f"expression_pc{j + 1}_{tag}.ply"))
            write_ply(paths[-1], mean_face + em.offset(e), faces)
    return paths
