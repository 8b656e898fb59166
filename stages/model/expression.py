"""The expression model (DESIGN.md §2.9, issue 28 item 4): a subject's expression scan
minus that subject's neutral, in correspondence, aligned on the parts that do not move,
reduced by the incremental PCA of :mod:`stages.model.pca`, with named mean offsets.

For a subject with neutral registration N and expression registration X (both (V, 3) mm
on the reference topology):

1. N is similarity-aligned to the model frame F (the reference) on its valid vertices:
   N' = s_N R_N N + t_N.
2. X is similarity-aligned to N' on the vertices that do not move (:func:`align_on_stable`):
   the candidates (every vertex outside the reference's mouth and chin regions,
   :func:`stable_candidates`) trimmed, round by round, to the share ``keep`` whose
   distance to N' is smallest (a smile moves the cheeks, raised brows the forehead:
   what does not move differs per expression).
3. The offset is D = X' − N' (V, 3), valid where both are.

The offsets are summarised chunk by chunk (:func:`stages.model.pca.summarize`, merged
exactly by :func:`stages.model.pca.merge`) and the model is the PCA of the offsets about
zero (a neutral face has no offset): with the centred summary (n, μ, S, Vᵀ), the
uncentred scatter DᵀD = V S² Vᵀ + n μ μᵀ is the one of the stacked [S Vᵀ; √n μᵀ]
(:func:`uncentred`). Components E (3V, m) orthonormal, variances σ²_j = s_j² / n (the mean
square of the coefficient e_j). A face with expression: x = identity + E e.
"""
from dataclasses import dataclass

import numpy as np

from stages.geometry.procrustes import apply_similarity, similarity_procrustes
from stages.model import pca

MOVING_REGIONS = ("mouth", "chin")   # never used to align an expression to its neutral


@dataclass(frozen=True, eq=False)
class ExpressionModel:
    """The expression model on the reference topology (model frame = the reference's).

    Attributes
    ----------
    components : (3V, m) float       E, orthonormal columns (x0, y0, z0, x1, ...)
    variances : (m,) float, mm²      σ²_j, mean square of e_j over the training offsets
    labels : tuple of L str          the named expressions
    label_means : (L, V, 3) float    mean offset of each label, mm (model frame)
    label_counts : (L,) int          offsets behind each mean
    stable : (V,) bool               the candidates of the alignment (:func:`stable_candidates`)
    n_train : int                    offsets the model was built from
    """

    components: np.ndarray
    variances: np.ndarray
    labels: tuple
    label_means: np.ndarray
    label_counts: np.ndarray
    stable: np.ndarray
    n_train: int = 0

    @property
    def n_vertices(self):
        return self.components.shape[0] // 3

    @property
    def n_components(self):
        return self.components.shape[1]

    def offset(self, e):
        """E e as (V, 3) mm, for coefficients e (m,)."""
        return (self.components @ np.asarray(e, float)).reshape(-1, 3)

    def label_offset(self, label):
        """The mean offset (V, 3) mm of a named expression (KeyError if unknown)."""
        if label not in self.labels:
            raise KeyError(label)
        return self.label_means[self.labels.index(label)]


def stable_candidates(regions, moving=MOVING_REGIONS):
    """(V,) bool: the vertices whose hard region label is not one of ``moving``."""
    bad = [k for k, n in enumerate(regions.names) if n in moving]
    return ~np.isin(regions.labels, bad)


def align_on_stable(face, target, valid, candidates, keep=0.5, rounds=4):
    """Similarity-align ``face`` (V, 3) to ``target`` (V, 3) (the same subject neutral, mm)
    on the part that does not move: the valid ``candidates`` (V,) bool, trimmed each
    round to the share ``keep`` nearest to the target after the previous round's
    alignment (the first round uses every valid candidate).

    Returns (aligned (V, 3), (s, R, t), used (V,) bool: the vertices of the last round)."""
    face = np.asarray(face, float)
    target = np.asarray(target, float)
    cand = np.flatnonzero(np.asarray(candidates, bool) & np.asarray(valid, bool))
    if len(cand) < 3:
        raise ValueError(f"only {len(cand)} valid stable vertices: cannot align")
    used = np.zeros(len(face), bool)
    used[cand] = True
    T = similarity_procrustes(face, target, used)
    for _ in range(max(rounds - 1, 0)):
        r = np.linalg.norm(apply_similarity(face[cand], *T) - target[cand], axis=1)
        k = max(3, int(round(keep * len(cand))))
        used = np.zeros(len(face), bool)
        used[cand[np.argsort(r)[:k]]] = True
        T = similarity_procrustes(face, target, used)
    return apply_similarity(face, *T), T, used


def expression_offset(neutral, neutral_valid, expression, expression_valid, frame,
                      candidates, keep=0.5, rounds=4):
    """The offset of one expression scan from its subject's neutral (module docstring,
    steps 1–3).

    Parameters
    ----------
    neutral, expression : (V, 3) float, mm      registered faces (any frame each)
    neutral_valid, expression_valid : (V,) bool
    frame : (V, 3) float, mm                    the model frame's face (the reference)
    candidates : (V,) bool                      :func:`stable_candidates`
    Returns
    -------
    offset (V, 3) mm in the model frame, valid (V,) bool (both valid)
    """
    nv = np.asarray(neutral_valid, bool)
    xv = np.asarray(expression_valid, bool)
    n_al = apply_similarity(neutral, *similarity_procrustes(neutral, frame, nv))
    x_al, _, _ = align_on_stable(expression, n_al, nv & xv, candidates, keep, rounds)
    return x_al - n_al, nv & xv


def uncentred(summary, rank):
    """The summary about zero of the data a centred :class:`stages.model.pca.PCASummary`
    describes: right singular vectors and values of [S Vᵀ; √n μᵀ] (module docstring);
    mean 0."""
    if summary.n == 0:
        return summary
    M = np.vstack([summary.s[:, None] * summary.vt, np.sqrt(summary.n) * summary.mean[None]])
    s, vt = pca._svd_rows(M, rank)
    return pca.PCASummary(summary.n, np.zeros_like(summary.mean), s, vt)


def model_from_summary(summary, labels, label_sums, label_counts, stable, n_components,
                       rank=None):
    """An :class:`ExpressionModel` from the centred summary of the offsets (n, 3V) and the
    per-label sums (L, V, 3) and counts (L,); ``n_components`` m (at most the data's
    rank)."""
    u = uncentred(summary, rank or max(len(summary.s) + 1, n_components))
    m = min(n_components, len(u.s))
    var = u.s[:m] ** 2 / max(u.n, 1)
    counts = np.asarray(label_counts, np.int64)
    sums = np.asarray(label_sums, float)
    means = sums / np.maximum(counts, 1)[:, None, None]
    return ExpressionModel(np.ascontiguousarray(u.vt[:m].T), var, tuple(str(x) for x in labels),
                           means, counts, np.asarray(stable, bool), int(summary.n))


def fill_offsets(model, offsets, valid, beta=1.0):
    """Offsets (n, V, 3) with their invalid vertices from ``model`` fitted to the valid
    ones, e = (E_vᵀ E_v + β diag(1/σ²))⁻¹ E_vᵀ d_v (as :func:`stages.model.pca.project_partial`).
    Returns a new array."""
    out = np.array(offsets, float)
    E = model.components
    prior = np.where(model.variances > 0, beta / np.maximum(model.variances, 1e-300), 1e12)
    for d, v in zip(out, np.asarray(valid, bool)):
        if v.all() or not v.any():
            continue
        rows = (3 * np.flatnonzero(v)[:, None] + np.arange(3)).reshape(-1)
        Ev = E[rows]
        e = np.linalg.solve(Ev.T @ Ev + np.diag(prior), Ev.T @ d[v].reshape(-1))
        d[~v] = model.offset(e)[~v]
    return out


def build_from_offsets(offsets, valid, labels, label_names, stable, n_components=10,
                       rank=64, fill_rounds=2, beta=1.0, chunk=32):
    """Batch build in memory: offsets (n, V, 3) mm, valid (n, V), labels (n,) str (each
    in ``label_names``). The first pass keeps the offsets as given at invalid vertices
    (the warp's fill), later passes fill them from the previous pass's model. Summaries
    per chunk, merged (the incremental machinery of :mod:`stages.model.pca`)."""
    offsets = np.asarray(offsets, float)
    n, V = offsets.shape[:2]
    L = list(label_names)
    model = None
    for _ in range(max(fill_rounds, 1)):
        D = offsets if model is None else fill_offsets(model, offsets, valid, beta)
        summ, sums, counts = None, np.zeros((len(L), V, 3)), np.zeros(len(L), np.int64)
        for i in range(0, n, chunk):
            part = pca.summarize(D[i:i + chunk].reshape(len(D[i:i + chunk]), -1), rank)
            summ = part if summ is None else pca.merge(summ, part, rank)
        for d, lab in zip(D, labels):
            sums[L.index(lab)] += d
            counts[L.index(lab)] += 1
        model = model_from_summary(summ, L, sums, counts, stable, n_components, rank)
    return model
