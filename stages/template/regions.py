"""The five overlapping model regions of the reference face (DESIGN.md §2.5 step 3,
paper §3): eyes (with brows), nose, mouth, chin, rest.

Construction (once, on the reference):

1. Seeds per feature region: the region's landmarks and points densely sampled
   on polylines between them (brow and eye contours, nose bridge and base, lip
   contour, chin), snapped to the nearest reference vertex.
2. Distance d_k(v) from the seeds (geodesic: Dijkstra on the mesh edge graph;
   or Euclidean). Hard label: argmin_k d_k(v) / R_k among the regions with
   d_k(v) ≤ R_k, otherwise 'rest'.
3. Signed distance to each label's border, σ_k(v) = D(v, label k) − D(v, not k)
   (negative inside), and membership μ_k = smoothstep((b − σ_k) / 2b), which
   falls from 1 to 0 across a band of width 2b centred on the border.
4. Weights w_k = μ_k / Σ_j μ_j: ≥ 0, sum to 1, continuous, with overlap bands of
   width 2b around every border.
"""
from dataclasses import dataclass

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

REGION_NAMES = ("eyes", "nose", "mouth", "chin", "rest")

# Multi-PIE 68 landmark polylines (0-based indices) seeding each feature region.
_SEED_POLYLINES = {
    "eyes": [list(range(17, 22)), list(range(22, 27)),          # brows
             [36, 37, 38, 39, 40, 41, 36], [42, 43, 44, 45, 46, 47, 42],  # eye contours
             [17, 36], [18, 37], [19, 37], [20, 38], [21, 39],         # brow to eye
             [22, 42], [23, 43], [24, 44], [25, 44], [26, 45],
             [21, 27, 22], [39, 27, 42]],                        # glabella / nasion
    "nose": [[27, 28, 29, 30], [31, 32, 33, 34, 35], [30, 31], [30, 35], [30, 33]],
    "mouth": [list(range(48, 60)) + [48], list(range(60, 68)) + [60]],
    "chin": [[6, 7, 8, 9, 10], [57, 8], [58, 7], [56, 9], [59, 6], [55, 10]],
}
# Radius R_k (mm) of each feature region around its seeds.
_RADII = {"eyes": 13.0, "nose": 14.0, "mouth": 11.0, "chin": 12.0}


@dataclass(frozen=True, eq=False)
class Regions:
    """Blend regions on the reference.

    Attributes
    ----------
    names : tuple of K str
    weights : (V, K) float
        ≥ 0, each row sums to 1.
    vertex_ids : list of K (V_k,) int
        Vertices with weight > 0 in region k (sorted).
    labels : (V,) int
        Hard label (argmax weight) per vertex.
    """

    names: tuple
    weights: np.ndarray
    vertex_ids: list
    labels: np.ndarray

    def to_arrays(self):
        """Arrays for ``regions.npz``: region_names (K,) str, region_weights (V, K) float32."""
        return {"region_names": np.asarray(self.names),
                "region_weights": self.weights.astype(np.float32)}


def regions_from_arrays(region_names, region_weights):
    """Rebuild :class:`Regions` from ``regions.npz`` arrays (names (K,), weights (V, K))."""
    w = np.asarray(region_weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != len(region_names):
        raise ValueError(f"region weights {w.shape} do not match {len(region_names)} names")
    w = np.clip(w, 0.0, None)
    w = w / w.sum(axis=1, keepdims=True)
    ids = [np.flatnonzero(w[:, k] > 0) for k in range(w.shape[1])]
    return Regions(tuple(str(n) for n in region_names), w, ids, np.argmax(w, axis=1))


def regions_from_reference(reference, **kw):
    """Regions shipped in ``reference.extras`` (regions.npz), else :func:`define_regions`."""
    ex = reference.extras
    if "region_names" in ex and "region_weights" in ex \
            and len(ex["region_weights"]) == reference.n_vertices:
        return regions_from_arrays(ex["region_names"], ex["region_weights"])
    return define_regions(reference, **kw)


def edge_graph(vertices, faces):
    """Sparse symmetric (V, V) graph of mesh edges weighted by their length (mm)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    L = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    V = len(vertices)
    G = scipy.sparse.coo_matrix((L, (e[:, 0], e[:, 1])), shape=(V, V)).tocsr()
    return (G + G.T).tocsr()


def _distance_from(sources, vertices, graph, metric):
    """(V,) distance of every vertex to the vertex set ``sources`` (mm)."""
    if len(sources) == 0:
        return np.full(len(vertices), np.inf)
    if metric == "geodesic":
        return dijkstra(graph, directed=False, indices=sources, min_only=True)
    return cKDTree(vertices[sources]).query(vertices)[0]


def _seeds(vertices, landmark_points, polylines, step=1.0):
    """Vertex ids nearest to points sampled every ``step`` mm on landmark polylines."""
    pts = []
    for line in polylines:
        P = landmark_points[line]
        for a, b in zip(P[:-1], P[1:]):
            n = max(2, int(np.ceil(np.linalg.norm(b - a) / step)) + 1)
            pts.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    pts = np.vstack(pts)
    return np.unique(cKDTree(vertices).query(pts)[1])


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def define_regions(reference, band=12.0, radii=None, metric="geodesic"):
    """The five overlapping regions with smooth blend weights.

    Parameters
    ----------
    reference : stages.template.reference.Reference
        vertices (V, 3) mm, faces (F, 3), the 68 Multi-PIE landmarks
        (``landmark_points``: vertices, or surface points of a calibrated or own template).
    band : float
        b, half-width (mm) of the overlap band around each region border.
    radii : dict, optional
        R_k (mm) per feature region (defaults ``_RADII``).
    metric : 'geodesic' or 'euclidean'

    Returns
    -------
    Regions
        names ('eyes', 'nose', 'mouth', 'chin', 'rest'), weights (V, 5).
    """
    if metric not in ("geodesic", "euclidean"):
        raise ValueError(f"metric must be 'geodesic' or 'euclidean', not {metric!r}")
    if len(reference.landmark_names) != 68:
        raise ValueError("define_regions needs the 68 Multi-PIE landmarks")
    radii = {**_RADII, **(radii or {})}
    X = np.asarray(reference.vertices, dtype=np.float64)
    V = len(X)
    graph = edge_graph(X, np.asarray(reference.faces)) if metric == "geodesic" else None
    lp = np.asarray(reference.landmark_points, dtype=np.float64)
    feats = REGION_NAMES[:-1]
    score = np.full((V, len(REGION_NAMES)), np.inf)
    for k, name in enumerate(feats):
        d = _distance_from(_seeds(X, lp, _SEED_POLYLINES[name]), X, graph, metric)
        score[:, k] = np.where(d <= radii[name], d / radii[name], np.inf)
    score[:, -1] = np.where(np.isinf(score[:, :-1]).all(axis=1), 0.0, np.inf)
    labels = np.argmin(score, axis=1)
    mu = np.zeros((V, len(REGION_NAMES)))
    for k in range(len(REGION_NAMES)):
        inside = np.flatnonzero(labels == k)
        outside = np.flatnonzero(labels != k)
        sd = (_distance_from(inside, X, graph, metric)
              - _distance_from(outside, X, graph, metric))
        mu[:, k] = _smoothstep((band - sd) / (2.0 * band))
    w = mu / mu.sum(axis=1, keepdims=True)
    w[w < 1e-6] = 0.0
    w /= w.sum(axis=1, keepdims=True)
    ids = [np.flatnonzero(w[:, k] > 0) for k in range(len(REGION_NAMES))]
    return Regions(REGION_NAMES, w, ids, labels)
