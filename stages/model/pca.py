"""Incremental PCA summaries and the regional linear face model (DESIGN.md §2.5, paper §3).

Data layout: a face is ``(V, 3)`` float in mm; region k's data vector m_k is
``face[vertex_ids[k]].reshape(-1)`` (x0, y0, z0, x1, ...), length 3V_k.

Summaries: a chunk of n data vectors X (n, d) is summarised by its count, mean
μ and thin SVD of the centred chunk X − μ = U S Vᵀ truncated at rank r. Two
summaries merge exactly (when r ≥ the data's rank) by the SVD of the stacked

    [S_1 V_1ᵀ; S_2 V_2ᵀ; √(n_1 n_2 / (n_1 + n_2)) (μ_1 − μ_2)ᵀ]      (§2.5)

whose right singular vectors and singular values are those of the centred union.
"""
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class PCASummary:
    """Count, mean and truncated thin SVD of a centred data chunk.

    Attributes
    ----------
    n : int
        Number of data vectors summarised.
    mean : (d,) float64
    s : (r,) float64
        Singular values of the centred data (descending, r ≤ rank).
    vt : (r, d) float64
        Right singular vectors (orthonormal rows).
    """

    n: int
    mean: np.ndarray
    s: np.ndarray
    vt: np.ndarray

    @property
    def variances(self):
        """(r,) float: sample variances s² / (n − 1) along the components (units² of X)."""
        return self.s ** 2 / max(self.n - 1, 1)


def _svd_rows(M, rank):
    """Thin SVD of M (m, d) with m ≪ d: returns s (k,), vt (k, d), k ≤ rank, s > 0.

    Householder QR of Mᵀ = Q R first (Q (d, m)), then the SVD of the small Rᵀ = U S Wᵀ:
    M = U S (Q W)ᵀ, so vt = Wᵀ Qᵀ (stable, O(d m²))."""
    m, d = M.shape
    if m == 0:
        return np.zeros(0), np.zeros((0, d))
    if m > d:
        _, s, vt = np.linalg.svd(M, full_matrices=False)
    else:
        Q, R = np.linalg.qr(M.T)
        _, s, wt = np.linalg.svd(R.T)
        vt = wt @ Q.T
    tol = max(M.shape) * np.finfo(float).eps * (s[0] if len(s) else 0.0)
    k = min(rank, int(np.sum(s > tol)))
    return s[:k].copy(), vt[:k].copy()


def summarize(X, rank):
    """Summary of a data chunk.

    Parameters
    ----------
    X : (n, d) float
        n data vectors (rows), e.g. flattened region coordinates in mm.
    rank : int
        r, the number of singular triplets kept.

    Returns
    -------
    PCASummary
        mean (d,), s (≤ r,), vt (≤ r, d) of X − mean.
    """
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X must be (n, d), got shape {X.shape}")
    n, d = X.shape
    if n == 0:
        return PCASummary(0, np.zeros(d), np.zeros(0), np.zeros((0, d)))
    mean = X.mean(axis=0)
    s, vt = _svd_rows(X - mean, rank)
    return PCASummary(n, mean, s, vt)


def merge(a, b, rank):
    """Exact merge of two summaries (DESIGN.md §2.5), truncated at ``rank``.

    Stacks [S_a V_aᵀ; S_b V_bᵀ; √(n_a n_b/(n_a+n_b)) (μ_a − μ_b)ᵀ] ((r_a+r_b+1, d))
    and takes its SVD; the mean is (n_a μ_a + n_b μ_b)/(n_a + n_b). Equals the
    summary of the union when neither input was truncated below its rank.
    """
    if a.n == 0:
        return b
    if b.n == 0:
        return a
    n = a.n + b.n
    mean = (a.n * a.mean + b.n * b.mean) / n
    M = np.vstack([a.s[:, None] * a.vt, b.s[:, None] * b.vt,
                   np.sqrt(a.n * b.n / n) * (a.mean - b.mean)[None, :]])
    s, vt = _svd_rows(M, rank)
    return PCASummary(n, mean, s, vt)


def merge_tree(summaries, rank):
    """Merge a sequence of summaries pairwise (balanced binary tree), in memory."""
    items = list(summaries)
    if not items:
        raise ValueError("merge_tree needs at least one summary")
    while len(items) > 1:
        nxt = [merge(items[i], items[i + 1], rank) for i in range(0, len(items) - 1, 2)]
        if len(items) % 2:
            nxt.append(items[-1])
        items = nxt
    return items[0]


# ---------------------------------------------------------------------------
# Regional model


@dataclass(frozen=True, eq=False)
class RegionalModel:
    """The regional Morphable Face Model (paper §3).

    Attributes
    ----------
    region_names : (K,) str
    vertex_ids : list of K (V_k,) int
        Reference vertices of each region (blend weight > 0).
    weights : (V, K) float
        Blend weights, ≥ 0, each row sums to 1; zero outside a region.
    means : list of K (V_k, 3) float
        φ_k in mm (model frame = the reference frame).
    components : list of K (3 V_k, c) float
        P_k, orthonormal columns.
    variances : list of K (c,) float
        σ²_k in mm² (variance of the coefficient w_k along each column).
    faces : (F, 3) int
        Reference triangles.
    n_vertices : int
        V.
    n_train : int
        Number of faces the model was built from.
    """

    region_names: np.ndarray
    vertex_ids: list
    weights: np.ndarray
    means: list
    components: list
    variances: list
    faces: np.ndarray
    n_vertices: int
    n_train: int = 0

    @property
    def n_regions(self):
        return len(self.region_names)

    @property
    def n_components(self):
        """c (the smallest over regions)."""
        return min(P.shape[1] for P in self.components)

    def mean_face(self):
        """(V, 3) float: the blended mean face φ in mm."""
        return reconstruct(self, np.zeros((self.n_components, self.n_regions)))


def model_from_summaries(summaries, region_names, vertex_ids, weights, faces,
                         n_components):
    """A :class:`RegionalModel` from one PCA summary per region.

    Parameters
    ----------
    summaries : list of K PCASummary
        Region k's summary of its data vectors (3 V_k,) in mm.
    region_names : (K,) str
    vertex_ids : list of K (V_k,) int
    weights : (V, K) float
    faces : (F, 3) int
    n_components : int
        c; a region whose data has lower rank gets zero-variance columns completed
        to an orthonormal basis so that every region has exactly c columns.
    """
    weights = np.asarray(weights, dtype=np.float64)
    means, comps, variances = [], [], []
    n_train = max(s.n for s in summaries)
    for summ, ids in zip(summaries, vertex_ids):
        d = 3 * len(ids)
        if summ.mean.shape != (d,):
            raise ValueError(f"summary of dimension {summ.mean.shape} does not match region "
                             f"of {len(ids)} vertices")
        k = min(n_components, len(summ.s))
        P = summ.vt[:k].T
        var = summ.variances[:k]
        if k < n_components:  # complete the basis (zero variance columns)
            Q, _ = np.linalg.qr(np.hstack([P, np.random.default_rng(0).standard_normal(
                (d, n_components - k))]))
            P = np.hstack([P, Q[:, k:n_components]])
            var = np.concatenate([var, np.zeros(n_components - k)])
        means.append(summ.mean.reshape(-1, 3).copy())
        comps.append(np.ascontiguousarray(P))
        variances.append(np.asarray(var, dtype=np.float64))
    return RegionalModel(np.asarray(region_names), [np.asarray(i, dtype=np.int64) for i in vertex_ids],
                         weights, means, comps, variances, np.asarray(faces),
                         weights.shape[0], n_train)


def region_data(faces, vertex_ids):
    """Flatten faces (N, V, 3) into per-region data matrices: list of K (N, 3 V_k)."""
    faces = np.asarray(faces, dtype=np.float64)
    return [faces[:, ids].reshape(len(faces), -1) for ids in vertex_ids]


def summarize_regions(faces, vertex_ids, rank):
    """One :class:`PCASummary` per region of faces (N, V, 3) mm: list of K."""
    return [summarize(X, rank) for X in region_data(faces, vertex_ids)]


def merge_regions(a, b, rank):
    """Region-wise :func:`merge` of two lists of K summaries."""
    return [merge(x, y, rank) for x, y in zip(a, b)]


def fit_model(faces, region_names, vertex_ids, weights, triangles, n_components=5,
              rank=64):
    """Batch regional PCA of aligned, complete faces (N, V, 3) mm -> RegionalModel."""
    summ = summarize_regions(faces, vertex_ids, rank)
    return model_from_summaries(summ, region_names, vertex_ids, weights, triangles,
                                n_components)


def global_model(faces, triangles, n_components=25, rank=64):
    """A one-region ('face') PCA model of faces (N, V, 3) mm, e.g. 25 components."""
    faces = np.asarray(faces)
    V = faces.shape[1]
    return fit_model(faces, np.array(["face"]), [np.arange(V)], np.ones((V, 1)),
                     triangles, n_components, rank)


def global_model_from_summary(summary, triangles, n_components=25):
    """A one-region model from a summary of whole faces (3V,)."""
    V = summary.mean.shape[0] // 3
    return model_from_summaries([summary], np.array(["face"]), [np.arange(V)],
                                np.ones((V, 1)), triangles, n_components)


def truncate(model, n_components):
    """The same model with only the first ``n_components`` columns per region."""
    return RegionalModel(model.region_names, model.vertex_ids, model.weights, model.means,
                         [P[:, :n_components] for P in model.components],
                         [v[:n_components] for v in model.variances], model.faces,
                         model.n_vertices, model.n_train)


def project(model, face):
    """Parameters of a face aligned to the model frame (paper §3).

    W[:, k] = P_k⁺ (m_k − φ_k) = P_kᵀ (m_k − φ_k) (orthonormal P_k).

    Parameters
    ----------
    face : (V, 3) float, mm
    Returns
    -------
    W : (c, K) float, mm
    """
    face = np.asarray(face, dtype=np.float64)
    cols = [P.T @ (face[ids] - mu).reshape(-1)
            for P, ids, mu in zip(model.components, model.vertex_ids, model.means)]
    return np.stack(cols, axis=1)


def region_geometry(model, W):
    """g_k = φ_k + P_k w_k for each region: list of K (V_k, 3) mm."""
    W = np.asarray(W, dtype=np.float64)
    out = []
    for k, (P, mu) in enumerate(zip(model.components, model.means)):
        c = min(P.shape[1], W.shape[0])
        out.append(mu + (P[:, :c] @ W[:c, k]).reshape(-1, 3))
    return out


def reconstruct(model, W):
    """Blended face from parameters W (c, K): Σ_k weights[:, k] · g_k (paper §3).

    Returns (V, 3) float, mm.
    """
    face = np.zeros((model.n_vertices, 3))
    for k, (g, ids) in enumerate(zip(region_geometry(model, W), model.vertex_ids)):
        face[ids] += model.weights[ids, k, None] * g
    return face


def project_partial(model, face, valid, beta=1.0):
    """Regularised fit to the valid vertices only (DESIGN.md §2.7, repair).

    w_k = (P_vᵀ P_v + β Σ_k⁻¹)⁻¹ P_vᵀ (m_v − φ_v), with P_v the rows of P_k of the
    valid vertices of region k and Σ_k = diag(σ²_k). A region without valid
    vertices gets w_k = 0 (its mean).

    Parameters
    ----------
    face : (V, 3) float, mm (aligned to the model frame; invalid rows ignored)
    valid : (V,) bool
    beta : float
        β in mm² (the residual variance the prior is weighed against); 0 = least squares.
    Returns
    -------
    W : (c, K) float, mm
    """
    face = np.asarray(face, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    cols = []
    for P, ids, mu, var in zip(model.components, model.vertex_ids, model.means,
                               model.variances):
        c = P.shape[1]
        sel = valid[ids]
        if not sel.any():
            cols.append(np.zeros(c))
            continue
        rows = (3 * np.flatnonzero(sel)[:, None] + np.arange(3)).reshape(-1)
        Pv = P[rows]
        r = (face[ids[sel]] - mu[sel]).reshape(-1)
        prior = np.where(var > 0, beta / np.maximum(var, 1e-300), 1e12)
        A = Pv.T @ Pv + np.diag(prior)
        cols.append(np.linalg.solve(A, Pv.T @ r))
    return np.stack(cols, axis=1)


def whitened(model, W):
    """W (c, K) divided by σ_k (per column): (c, K), unitless; zero-variance columns -> 0."""
    W = np.asarray(W, dtype=np.float64)
    sd = np.stack([np.sqrt(v[:W.shape[0]]) for v in model.variances], axis=1)
    return np.divide(W, sd, out=np.zeros_like(W), where=sd > 0)


def sample_parameters(model, n, rng):
    """n random parameter matrices (n, c, K) drawn from N(0, σ²_k) per column."""
    c = model.n_components
    sd = np.stack([np.sqrt(v[:c]) for v in model.variances], axis=1)
    return rng.standard_normal((n, c, model.n_regions)) * sd


def align_to_model(model, face, valid=None):
    """Similarity-align a face (V, 3) mm to the model frame (its blended mean face) on
    its valid vertices (V,) bool. Returns (aligned (V, 3), (s, R, t))."""
    from stages.geometry.procrustes import apply_similarity, similarity_procrustes

    T = similarity_procrustes(face, model.mean_face(), valid)
    return apply_similarity(face, *T), T
