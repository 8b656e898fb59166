"""Mesh cleanup of a raw scan (DESIGN.md §2.1).

Removes what a scanner leaves behind and registration must not see:
duplicate and unreferenced vertices, null (zero-area) and duplicate faces,
non-manifold edges and vertices, small floating components (by bounding-box
diagonal relative to the largest component) and spikes (vertices far from the
plane of their neighbours). Large holes stay open: missing data stays missing
and is reported (boundary loops). Everything removed is counted.

The simple topological filters are PyMeshLab's (run only when a cheap numpy
check finds something for them to do: a clean 35,000-vertex scan skips the
~30 ms PyMeshLab round trip); the rest is vectorised numpy / scipy (connected
components, spike test, non-manifold-vertex split), several times faster than
the PyMeshLab equivalents, and keeps the map from kept vertices to input
vertices exact.

Also checks what only the geometry can tell: a point cloud without faces
(``no_faces``, or meshed by ball pivoting on request), a size that does not fit
millimetres (``units``), almost nothing left (``too_little_data``) and
degenerate input (``degenerate``).
"""
import sys
import threading
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from stages.errors import ScanError
from stages.geometry.mesh import _cross
from stages.params import StageParams
from stages.registration.workcopy import _bounds, cluster_decimate

VERSION = "2"   # 2: working copy above max_vertices

REMOVAL_KINDS = ("duplicate_vertices", "unreferenced_vertices", "null_faces", "duplicate_faces",
                 "nonmanifold_edges", "nonmanifold_vertices", "small_components", "spikes",
                 "meshed_point_cloud")


@dataclass(frozen=True)
class CleanupParams(StageParams):
    """Parameters of the cleanup stage.

    Attributes
    ----------
    min_component_ratio : float
        A connected component whose bounding-box diagonal is below this fraction
        of the largest component's diagonal is a floating fragment and removed.
    spike_threshold : float
        A vertex is a spike when its distance to the plane of its 1-ring
        neighbours exceeds ``spike_threshold`` times the ring's RMS radius
        (capped by the median length of the ring's edges) and its score is the
        largest among its neighbours (dimensionless; see :func:`spike_scores`;
        smooth range-scan surfaces with 0.2 mm noise score < 0.5).
    spike_passes : int
        Detection rounds (clustered spikes are caught in later rounds). 0 disables.
    spike_action : str
        ``"flatten"`` (default): move a spike onto its neighbours' plane, inside
        its ring (the vertex is kept, its wrong depth is replaced by the local
        surface; no hole is created, the registration sees a continuous surface).
        ``"remove"``: delete the spike vertex and its faces (leaves a small hole).
    mesh_point_clouds : bool
        A scan without faces is meshed by PyMeshLab ball pivoting when True; when
        False (default) it is rejected with reason ``no_faces`` (meshing an unknown
        point cloud can silently produce a poor surface: the user should decide).
    ball_radius_mm : float
        Ball-pivoting radius in mm; 0 lets PyMeshLab pick it from the point density.
    size_range_mm : (float, float)
        Plausible largest bounding-box extent of the cleaned scan (after
        fragment removal), mm. Outside: ``units``.
    min_vertices : int
        Fewer vertices left after cleanup: ``too_little_data``.
    max_vertices : int
        Vertex budget of the registration (issue 15): a mesh with more vertices is
        cleaned as its working copy, decimated by vertex clustering to at most
        ``working_vertices`` vertices (``stages.registration.workcopy``); the resampling puts
        the result back onto the full-resolution scan. 0 disables. The default,
        50,000, is above every scan of the default databases (34,000-39,000
        vertices): they are cleaned in full, exactly as before.
    working_vertices : int
        Vertex count the working copy is decimated to (at most; <=
        ``max_vertices``). The default, 35,000, is the density of the default
        scans, for which the landmark and resampling parameters are tuned.
    scan_tolerance_mm : float
        With a working copy: a registered point moves onto the full-resolution
        scan when the scan's surface lies within this distance of it, mm
        (otherwise it keeps the cleaned working copy's position: a flattened
        spike, a removed fragment).
    """

    min_component_ratio: float = 0.1
    spike_threshold: float = 0.8
    spike_passes: int = 4
    spike_action: str = "flatten"
    mesh_point_clouds: bool = False
    ball_radius_mm: float = 0.0
    size_range_mm: tuple = (100.0, 800.0)
    min_vertices: int = 1000
    max_vertices: int = 50_000
    working_vertices: int = 35_000
    scan_tolerance_mm: float = 1.0

    def __post_init__(self):
        if not 0.0 <= self.min_component_ratio < 1.0:
            raise ValueError(f"CleanupParams.min_component_ratio must be in [0, 1), got "
                             f"{self.min_component_ratio!r}")
        if not (np.isfinite(self.spike_threshold) and self.spike_threshold > 0):
            raise ValueError(f"CleanupParams.spike_threshold must be > 0, got {self.spike_threshold!r}")
        if int(self.spike_passes) != self.spike_passes or self.spike_passes < 0:
            raise ValueError(f"CleanupParams.spike_passes must be an int >= 0, got {self.spike_passes!r}")
        if self.spike_action not in ("flatten", "remove"):
            raise ValueError(f"CleanupParams.spike_action must be 'flatten' or 'remove', got "
                             f"{self.spike_action!r}")
        if not (np.isfinite(self.ball_radius_mm) and self.ball_radius_mm >= 0):
            raise ValueError(f"CleanupParams.ball_radius_mm must be >= 0, got {self.ball_radius_mm!r}")
        lo, hi = (float(x) for x in self.size_range_mm)
        if not 0 < lo < hi:
            raise ValueError(f"CleanupParams.size_range_mm must be (lo, hi) with 0 < lo < hi, got "
                             f"{self.size_range_mm!r}")
        object.__setattr__(self, "size_range_mm", (lo, hi))
        if int(self.min_vertices) != self.min_vertices or self.min_vertices < 3:
            raise ValueError(f"CleanupParams.min_vertices must be an int >= 3, got {self.min_vertices!r}")
        if int(self.max_vertices) != self.max_vertices or not (
                self.max_vertices == 0 or self.max_vertices >= self.min_vertices):
            raise ValueError(f"CleanupParams.max_vertices must be 0 (no working copy) or an int >= "
                             f"min_vertices, got {self.max_vertices!r}")
        if int(self.working_vertices) != self.working_vertices or not (
                self.min_vertices <= self.working_vertices
                and (self.max_vertices == 0 or self.working_vertices <= self.max_vertices)):
            raise ValueError(f"CleanupParams.working_vertices must be an int in [min_vertices, "
                             f"max_vertices], got {self.working_vertices!r}")
        if not (np.isfinite(self.scan_tolerance_mm) and self.scan_tolerance_mm > 0):
            raise ValueError(f"CleanupParams.scan_tolerance_mm must be > 0, got "
                             f"{self.scan_tolerance_mm!r}")


@dataclass(frozen=True, eq=False)
class CleanupResult:
    """The cleaned mesh and what was removed.

    Attributes
    ----------
    vertices : (n', 3) float64
        Cleaned vertices, mm.
    faces : (m', 3) int64
        Cleaned triangles (indices into ``vertices``).
    kept_vertex_ids : (n',) int64
        Index of each kept vertex in the input ``vertices`` (the copies made by
        splitting a non-manifold vertex map to the same input vertex; ball
        pivoting creates no vertices, so a meshed point cloud maps too).
    removed : dict[str, int]
        Counts per kind (see ``REMOVAL_KINDS``): ``duplicate_vertices``,
        ``unreferenced_vertices``, ``small_components``, ``spikes`` count vertices;
        ``null_faces``, ``duplicate_faces``, ``nonmanifold_edges`` count faces
        removed; ``nonmanifold_vertices`` counts vertex copies made to split
        non-manifold vertices; ``meshed_point_cloud`` is 1 if the input had no
        faces and was meshed by ball pivoting.
    n_components : int
        Connected components kept.
    n_boundary_loops : int
        Closed boundary loops of the cleaned mesh (outer borders and holes).
    n_holes : int
        Boundary loops that are not an outer border: loops minus one per
        component that has a boundary.
    boundary_edges : int
        Edges used by one face only.
    extent_mm : float
        Largest bounding-box extent of the cleaned scan, mm (before spike
        flattening; fragments excluded).
    scan_to_work : (n,) int64 or None
        Only for a mesh above ``max_vertices`` (cleaned as its working copy):
        the cleaned vertex standing for each input vertex (-1: removed or
        unused). ``vertices``/``faces`` are then the cleaned working copy, whose
        vertices are input vertices (``kept_vertex_ids``; spikes flattened).
    working_copy : dict or None
        Only with a working copy: ``n_vertices``/``n_faces`` of the input,
        ``n_working`` (vertices after clustering), ``cell_mm`` (grid cell);
        ``removed`` then counts the working copy's removals.
    """

    vertices: np.ndarray
    faces: np.ndarray
    kept_vertex_ids: np.ndarray
    removed: dict = field(default_factory=dict)
    n_components: int = 0
    n_boundary_loops: int = 0
    n_holes: int = 0
    boundary_edges: int = 0
    extent_mm: float = 0.0
    scan_to_work: np.ndarray = None
    working_copy: dict = None


def _fail(reason, message):
    return ScanError("cleanup", reason, message)


# ---------------------------------------------------------------- topology

class _Topology:
    """Edge table of a triangle mesh, shared by the steps that need it.

    Face edge 3f+k joins corners k and k+1 of face f. ``eid`` (3m,) is the index
    of each face edge in the unique (sorted) edges ``lo``, ``hi`` (e,), and
    ``count`` (e,) the number of faces per unique edge.
    """

    def __init__(self, faces, n):
        self.faces, self.n = faces, n
        a = faces.ravel()
        b = faces[:, [1, 2, 0]].ravel()
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        key = lo * np.int64(n) + hi
        order = np.argsort(key, kind="stable")
        ks = key[order]
        start = np.r_[True, ks[1:] != ks[:-1]] if len(ks) else np.zeros(0, bool)
        eid_sorted = np.cumsum(start) - 1
        self.eid = np.empty(len(key), np.int64)
        self.eid[order] = eid_sorted
        self.count = np.bincount(eid_sorted) if len(ks) else np.zeros(0, np.int64)
        first = order[start]
        self.lo, self.hi = lo[first], hi[first]
        self._order, self._start = order, np.flatnonzero(start)
        self._A = None

    @property
    def adjacency(self):
        """Symmetric (n, n) CSR vertex adjacency, 1 per edge (null edges left out)."""
        if self._A is None:
            ok = self.lo != self.hi
            lo, hi = self.lo[ok], self.hi[ok]
            self._A = sparse.csr_matrix((np.ones(2 * len(lo)), (np.r_[lo, hi], np.r_[hi, lo])),
                                        shape=(self.n, self.n))
        return self._A

    def interior_pairs(self):
        """(k,) pairs of face edges (e1, e2) that are the two faces of an interior edge."""
        s = self._start[self.count == 2]
        return self._order[s], self._order[s + 1]

    def relabel(self, faces, n):
        """The same edge table for ``faces`` (on ``n`` vertices) whose vertices were
        renamed consistently (split copies): unique edges keep their indices."""
        t = object.__new__(_Topology)
        t.faces, t.n = faces, n
        t.eid, t.count, t._order, t._start, t._A = self.eid, self.count, self._order, self._start, None
        a = faces.ravel()
        b = faces[:, [1, 2, 0]].ravel()
        first = self._order[self._start]
        t.lo, t.hi = np.minimum(a, b)[first], np.maximum(a, b)[first]
        return t


def _split_nonmanifold_vertices(topo):
    """Split every vertex whose incident faces form more than one fan.

    Corners (face f, slot k -> node 3f+k) of the same vertex are joined across
    every edge shared by exactly two faces; each connected group of corners of a
    vertex is one fan. The first fan keeps the vertex id, every further fan gets
    a new vertex (a copy). Requires edge-manifold faces (≤ 2 faces per edge).

    Returns
    -------
    faces : (m, 3) int64
    source : (n2,) int64
        Input vertex of each output vertex.
    n_split : int
        Vertex copies added.
    """
    faces, n = topo.faces, topo.n
    m = len(faces)
    if m == 0:
        return faces, np.arange(n), 0
    corner_a = np.arange(3 * m)
    corner_b = np.arange(3 * m).reshape(m, 3)[:, [1, 2, 0]].ravel()
    va = faces.ravel()
    vb = faces[:, [1, 2, 0]].ravel()
    low_first = va <= vb
    c_lo = np.where(low_first, corner_a, corner_b)   # corner holding the lower end
    c_hi = np.where(low_first, corner_b, corner_a)
    e1, e2 = topo.interior_pairs()
    rows = np.r_[c_lo[e1], c_hi[e1]]
    cols = np.r_[c_lo[e2], c_hi[e2]]
    G = sparse.csr_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(3 * m, 3 * m))
    n_fans, label = connected_components(G, directed=False)
    fan_vertex = np.empty(n_fans, np.int64)
    fan_vertex[label] = va                 # all corners of a fan share its vertex
    n_used = np.count_nonzero(np.bincount(va, minlength=n))
    if n_fans == n_used:                   # one fan per vertex: nothing to split
        return faces, np.arange(n), 0
    order = np.argsort(fan_vertex, kind="stable")
    fv = fan_vertex[order]
    extra = np.r_[False, fv[1:] == fv[:-1]]           # not the first fan of its vertex
    n_split = int(extra.sum())
    new_id = np.empty(n_fans, np.int64)
    new_id[order] = np.where(extra, n + np.cumsum(extra) - 1, fv)
    source = np.r_[np.arange(n), fv[extra]]
    return new_id[label].reshape(m, 3), source, n_split


def _keep_vertices(vertices, faces, ids, keep):
    """Drop vertices where ``keep`` is False and every face touching them; compact."""
    fkeep = keep[faces].all(axis=1)
    remap = np.cumsum(keep) - 1
    return vertices[keep], remap[faces[fkeep]], ids[keep]


def _drop_unreferenced(vertices, faces, ids):
    used = np.zeros(len(vertices), bool)
    used[faces.ravel()] = True
    if used.all():
        return vertices, faces, ids, 0
    v, f, i = _keep_vertices(vertices, faces, ids, used)
    return v, f, i, int((~used).sum())


def _bbox_per_label(vertices, label, n_comp):
    """Bounding-box extents (n_comp, 3) per component label."""
    order = np.argsort(label, kind="stable")
    ls = label[order]
    starts = np.flatnonzero(np.r_[True, ls[1:] != ls[:-1]])
    vs = vertices[order]
    ext = np.zeros((n_comp, 3))
    ext[ls[starts]] = np.maximum.reduceat(vs, starts, axis=0) - np.minimum.reduceat(vs, starts, axis=0)
    return ext


# ---------------------------------------------------------------- spikes

class _Rings:
    """The 1-ring planes of every vertex of a fixed mesh (positions may change).

    For corner i of face (i, j, k) the opposite ring edge is (j, k). Per vertex:
    the neighbour centroid c (adjacency ``A``), the ring normal N = Σ n_f +
    (Σ (V_k − V_j)) × (c − V_i) (n_f = 2 × face area vector; the second sum is
    zero for a closed ring), and the median opposite-edge length."""

    def __init__(self, faces, A):
        n, m = A.shape[0], len(faces)
        self.faces, self.A, self.n = faces, A, n
        self.deg = np.diff(A.indptr)
        i = faces.ravel()
        self.nfaces = np.bincount(i, minlength=n)
        # corners grouped by vertex: CSR rows without any sort of the entries
        self._corners = np.argsort(i, kind="stable")
        self._offset = np.r_[0, np.cumsum(self.nfaces)]
        ones = np.ones(3 * m)
        self.inc = sparse.csr_matrix((ones, self._corners // 3, self._offset), shape=(n, m))
        self.corner = sparse.csr_matrix((ones, self._corners, self._offset), shape=(n, 3 * m))
        self._kmax = int(self.nfaces.max()) if n else 0

    def _rows_corners(self, rows):
        """Corner ids (3f+s) of ``rows``, grouped by row, and the count per row."""
        counts = self.nfaces[rows]
        before = np.cumsum(counts) - counts
        slot = np.arange(int(counts.sum())) - np.repeat(before, counts)
        return self._corners[np.repeat(self._offset[rows], counts) + slot], counts

    def _median(self, lc, counts):
        """Median of the grouped corner values ``lc`` (Σ counts,) per group."""
        before = np.cumsum(counts) - counts
        med = np.zeros(len(counts))
        has = counts > 0
        if self._kmax <= 32:               # padded sort: fast for mesh valences
            slot = np.arange(len(lc)) - np.repeat(before, counts)
            pad = np.full((len(counts), max(self._kmax, 1)), np.inf)
            pad[np.repeat(np.arange(len(counts)), counts), slot] = lc
            pad.sort(axis=1)
            med[has] = pad[np.flatnonzero(has), (counts[has] - 1) // 2]
        else:                              # huge fans: one global sort
            order = np.lexsort((lc, np.repeat(np.arange(len(counts)), counts)))
            med[has] = lc[order[before[has] + (counts[has] - 1) // 2]]
        return med

    def _ring_sums(self, v, rows):
        """(Σ n_f, Σ (V_k − V_j), grouped opposite-edge lengths, counts) of ``rows``."""
        f = self.faces
        if rows is None:
            v0, v1, v2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
            # opposite edge vector V_k − V_j of corners 0, 1, 2, in corner order 3f+s
            e = np.stack([v2 - v1, v0 - v2, v1 - v0], 1)
            fn = _cross(e[:, 2], v2 - v0)                  # 2 × face area vectors
            e = e.reshape(-1, 3)
            length = np.sqrt(np.einsum("ij,ij->i", e, e))[self._corners]
            return self.inc @ fn, self.corner @ e, length, self.nfaces
        cc, counts = self._rows_corners(rows)
        fi, si = cc // 3, cc % 3
        vi = v[f[fi, si]]
        vj = v[f[fi, (si + 1) % 3]]
        vk = v[f[fi, (si + 2) % 3]]
        e = vk - vj
        fn = _cross(vj - vi, vk - vi)                      # the same for every corner of a face
        start = np.cumsum(counts) - counts
        S = np.add.reduceat(fn, start, axis=0)
        D = np.add.reduceat(e, start, axis=0)
        return S, D, np.sqrt(np.einsum("ij,ij->i", e, e)), counts

    def scores(self, v, rows=None):
        """Spike score, neighbour centroid c, ring normal N, |N| and RMS ring radius of ``rows``
        (all vertices when None; every vertex of ``rows`` must be in a face); see
        :func:`spike_scores`."""
        A, deg, nf, vr = self.A, self.deg, self.nfaces, v
        if rows is not None:
            A, deg, nf, vr = A[rows], deg[rows], nf[rows], v[rows]
        safe = np.maximum(deg, 1)
        c = (A @ v) / safe[:, None]
        r2 = np.maximum((A @ np.einsum("ij,ij->i", v, v)) / safe - np.einsum("ij,ij->i", c, c), 0.0)
        S, D, length, counts = self._ring_sums(v, rows)
        # Σ (V_j − c) × (V_k − c) = Σ n_f + (Σ (V_k − V_j)) × (c − V_i)
        N = S + _cross(D, c - vr)
        nn = np.sqrt(np.einsum("ij,ij->i", N, N))
        ok = (nf >= 2) & (r2 > 0) & (nn > 1e-6 * r2)
        score = np.zeros(len(vr))
        dist = np.abs(np.einsum("ij,ij->i", vr[ok] - c[ok], N[ok])) / nn[ok]
        r = np.sqrt(r2)
        # other spikes among the neighbours inflate the ring radius and would hide
        # a spike: the scale is capped by the median length of the opposite edges
        med = self._median(length, counts)
        score[ok] = dist / np.minimum(r[ok], np.maximum(med[ok], 1e-12 * r[ok]))
        score[nf == 2] *= 0.5        # a border corner: a plane from 3 points, less evidence
        return score, c, N, nn, r

    def opposite_median(self, v, rows=None):
        """Median length (mm) of the ring edges opposite each vertex of ``rows``.

        Unlike the ring radius, it is not inflated by one or two outlying
        neighbours (each touches only two of the ring's edges)."""
        _, _, length, counts = self._ring_sums(v, rows)
        return self._median(length, counts)


def spike_scores(vertices, faces, adjacency=None):
    """Distance of each vertex to its neighbours' plane, relative to the ring size.

    The plane of vertex i passes through the centroid c_i of its 1-ring
    neighbours (the vertex itself excluded, so a spike does not tilt its own
    plane); its normal is the vector area of the ring polygon fanned around c_i,
    Σ_faces (a − c_i) × (b − c_i) over the edges (a, b) opposite i. The score is
    |(v_i − c_i) · n̂_i| / min(r_i, e_i) with r_i the RMS distance of the
    neighbours to c_i and e_i the median length of the ring edges opposite i (the
    cap keeps a spike visible among other spikes, which inflate r_i but touch few
    ring edges). A vertex in 2 faces (a border corner) scores half; one in a
    single face is not judged.

    Parameters
    ----------
    vertices : (n, 3) float, mm
    faces : (m, 3) int, consistently oriented
    adjacency : (n, n) sparse CSR, optional
        Vertex adjacency (1 per edge); computed when not given.

    Returns
    -------
    score : (n,) float
        Dimensionless; 0 for vertices that cannot be judged (< 3 neighbours,
        degenerate ring).
    """
    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    A = _Topology(faces, len(vertices)).adjacency if adjacency is None else adjacency
    return _Rings(faces, A).scores(vertices)[0]


def _detect_spikes(score, A, threshold):
    """(n,) bool spikes: above the threshold and the local maximum of the score.

    A spike also lifts the scores of its neighbours (they have it in their
    ring); taking only local maxima leaves them alone, later passes catch
    clustered spikes one by one."""
    hit = score > threshold
    cand = np.flatnonzero(hit)
    if len(cand) == 0:
        return hit
    sub = A[cand]
    counts = np.diff(sub.indptr)
    has = counts > 0
    best = np.zeros(len(cand))
    if sub.nnz:
        best[has] = np.maximum.reduceat(score[sub.indices], sub.indptr[:-1][has])
    hit[cand] = score[cand] >= best
    return hit


def _flatten_spikes(vertices, faces, A, threshold, passes):
    """Put spikes back on their neighbours' plane; returns (vertices, n_spikes).

    A spike moves to the ring centroid plus its in-plane offset from it, that
    offset clipped to the ring's RMS radius (so it stays inside its ring).
    Later passes re-score only the moved vertices and their neighbours (the only
    scores that can change)."""
    v = vertices.copy()
    rings = _Rings(faces, A)
    flagged = np.zeros(len(v), bool)
    score, c, N, nn, r = rings.scores(v)
    for _ in range(passes):
        hit = _detect_spikes(score, A, threshold)
        if not hit.any():
            break
        idx = np.flatnonzero(hit)
        nh = N[idx] / nn[idx, None]
        d = v[idx] - c[idx]
        t = d - np.einsum("ij,ij->i", d, nh)[:, None] * nh        # in-plane part
        tl = np.sqrt(np.einsum("ij,ij->i", t, t))
        t *= (np.minimum(tl, r[idx]) / np.maximum(tl, 1e-300))[:, None]
        v[idx] = c[idx] + t
        flagged[idx] = True
        moved = np.zeros(len(v), bool)
        moved[idx] = True
        rows = np.flatnonzero(moved | (A @ moved.astype(np.float64) > 0))
        score[rows], c[rows], N[rows], nn[rows], r[rows] = rings.scores(v, rows)
    return v, int(flagged.sum())


# ---------------------------------------------------------------- PyMeshLab part

_PYMESHLAB_LOCK = threading.Lock()
_PYMESHLAB = []         # the module once imported (a cache, like sys.modules)


def _pymeshlab():
    """The ``pymeshlab`` module, first imported on a thread that lives as long as the process.

    Importing PyMeshLab loads its plugins into a process-wide plugin manager whose Qt
    objects belong to the importing thread. When that thread ends before the process (a
    Dask worker's task thread, a thread pool's, joined at shutdown), Qt frees its
    per-thread data, and the manager's destructor at exit writes to the freed block
    (``QThreadData::deref``, valgrind: "Invalid read ... inside a block of size 120
    free'd"): a corrupted heap, which glibc reports as ``malloc_consolidate(): unaligned
    fastbin chunk detected`` or ``corrupted double-linked list`` and aborts the worker.
    So the first import runs on the main thread, or else on a daemon thread parked until
    the process exits (its Qt data then stays valid through the exit handlers)."""
    if _PYMESHLAB:
        return _PYMESHLAB[0]
    with _PYMESHLAB_LOCK:
        if _PYMESHLAB:
            return _PYMESHLAB[0]
        if "pymeshlab" in sys.modules or threading.current_thread() is threading.main_thread():
            import pymeshlab  # lazy: Qt and ~100 plugins (~0.5 s), for the scans that need them
            _PYMESHLAB.append(pymeshlab)
            return pymeshlab
        loaded, box = threading.Event(), []

        def keeper():
            try:
                import pymeshlab  # lazy: as above, on a thread that never ends
                box.append(pymeshlab)
            except BaseException as exc:        # handed to the caller
                box.append(exc)
            loaded.set()
            threading.Event().wait()            # parked until the process exits

        threading.Thread(target=keeper, name="mfm-pymeshlab", daemon=True).start()
        loaded.wait()
        if isinstance(box[0], BaseException):
            raise box[0]
        _PYMESHLAB.append(box[0])
        return box[0]


def _pymeshlab_clean(vertices, faces, ids):
    """Duplicate vertices, null faces, duplicate faces, unreferenced vertices, with PyMeshLab.
    ``ids`` ride along as vertex quality.

    Returns (vertices, faces, ids, removed counts, _Topology of the result)."""
    pymeshlab = _pymeshlab()

    removed = {}
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=vertices, face_matrix=faces.astype(np.int32),
                               v_scalar_array=ids.astype(np.float64)))

    def run(name, vkind=None, fkind=None, **kw):
        cm = ms.current_mesh()
        nv, nf = cm.vertex_number(), cm.face_number()
        ms.apply_filter(name, **kw)
        cm = ms.current_mesh()
        for kind, d in ((vkind, nv - cm.vertex_number()), (fkind, nf - cm.face_number())):
            if kind:
                removed[kind] = removed.get(kind, 0) + d

    # merging duplicates also drops the faces it makes degenerate (a repeated
    # vertex): those count as null faces, like zero-area ones
    run("meshing_remove_duplicate_vertices", "duplicate_vertices", "null_faces")
    run("meshing_remove_null_faces", None, "null_faces")
    run("meshing_remove_duplicate_faces", None, "duplicate_faces")
    run("meshing_remove_unreferenced_vertices", "unreferenced_vertices")
    cm = ms.current_mesh()
    f = np.array(cm.face_matrix(), np.int64)
    return (np.array(cm.vertex_matrix(), np.float64), f,
            np.rint(cm.vertex_scalar_array()).astype(np.int64), removed,
            _Topology(f, cm.vertex_number()))


def _repair_nonmanifold_edges(v, f, topo):
    """Make every edge used by at most two faces.

    Of the faces on an edge with more, the two whose planes agree best (largest
    |n̂_a · n̂_b|) are kept: the surface goes on, the fin or flap goes. (PyMeshLab's
    ``meshing_repair_non_manifold_edges`` drops an arbitrary face, which can
    keep the fin and cut the surface.)

    Returns (faces (m', 3), number of faces removed)."""
    bad = np.flatnonzero(topo.count > 2)
    if len(bad) == 0:
        return f, 0
    v0 = v[f[:, 0]]
    fn = _cross(v[f[:, 1]] - v0, v[f[:, 2]] - v0)
    fn /= np.maximum(np.linalg.norm(fn, axis=1), 1e-300)[:, None]
    order = np.argsort(topo.eid, kind="stable")
    starts = np.searchsorted(topo.eid[order], bad)
    drop = np.zeros(len(f), bool)
    for e, st in zip(bad, starts):
        faces_e = order[st:st + topo.count[e]] // 3
        faces_e = faces_e[~drop[faces_e]]
        if len(faces_e) <= 2:
            continue
        dots = np.abs(fn[faces_e] @ fn[faces_e].T)
        np.fill_diagonal(dots, -1.0)
        a, b = np.unravel_index(np.argmax(dots), dots.shape)
        keep = np.zeros(len(faces_e), bool)
        keep[[a, b]] = True
        drop[faces_e[~keep]] = True
    return f[~drop], int(drop.sum())


def _needs_repair(v, f, topo):
    """Whether the PyMeshLab filters have anything to do: exact duplicate
    vertices, zero-area or repeated-vertex faces, duplicate faces, unreferenced
    vertices, edges in more than two faces. Cheaper than the filters themselves
    (building a PyMeshLab mesh alone costs ~20 ms for 35,000 vertices), so a
    clean scan skips them."""
    if (topo.count > 2).any():
        return True
    if np.bincount(f.ravel(), minlength=len(v)).min() == 0:
        return True
    v0 = v[f[:, 0]]
    area2 = _cross(v[f[:, 1]] - v0, v[f[:, 2]] - v0)
    if not np.einsum("ij,ij->i", area2, area2).all():
        return True                          # zero area, also any repeated vertex
    # exact duplicates share x: sort by x alone, compare whole rows only among
    # vertices whose x repeats (scanner data: almost none)
    xs = np.sort(v[:, 0])
    rep = xs[1:] == xs[:-1]
    if rep.any():
        sub = v[np.isin(v[:, 0], xs[1:][rep])]
        vs = sub[np.lexsort(sub.T)]
        if (vs[1:] == vs[:-1]).all(axis=1).any():
            return True
    fs = np.sort(f, axis=1)
    n = np.int64(len(v))
    key = np.sort((fs[:, 0] * n + fs[:, 1]) * n + fs[:, 2]) if len(v) < 2_000_000 else None
    if key is None:
        return True                          # too many vertices for the key: let PyMeshLab check
    return bool((key[1:] == key[:-1]).any())


def _ball_pivoting(points, radius_mm):
    """Mesh a point cloud by PyMeshLab ball pivoting.

    Returns (vertices (n',3), faces (m,3) int64, ids (n',) input index)."""
    pymeshlab = _pymeshlab()

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points,
                               v_scalar_array=np.arange(len(points), dtype=np.float64)))
    # normals oriented towards a viewpoint far along the cloud's thinnest axis
    centred = points - points.mean(0)
    axis = np.linalg.svd(centred[:: max(1, len(points) // 5000)], full_matrices=False)[2][-1]
    view = points.mean(0) + axis * 10 * np.ptp(points, axis=0).max()
    ms.apply_filter("compute_normal_for_point_clouds", k=10, viewpos=view)
    kw = {}
    if radius_mm > 0:
        kw["ballradius"] = pymeshlab.PureValue(radius_mm)
    ms.apply_filter("generate_surface_reconstruction_ball_pivoting", **kw)
    cm = ms.current_mesh()
    return (np.array(cm.vertex_matrix(), np.float64), np.array(cm.face_matrix(), np.int64),
            np.rint(cm.vertex_scalar_array()).astype(np.int64))


# ---------------------------------------------------------------- checks

_UNIT_HINTS = {3: "metres read as mm? try --units m", 1: "cm read as mm? try --units cm",
               -1: "mm read as cm? try --units mm", -3: "mm read as m? try --units mm",
               -2: "cm read as m? try --units cm"}


_TYPICAL_HEAD_MM = (150.0, 500.0)   # a face or head scan's extent, for the unit hints


def _check_units(extent, lo, hi, what):
    """ScanError ``units`` unless lo <= extent <= hi mm. The message names the unit
    mix-up (mm / cm / m) that would bring the extent to a typical head's, else says the
    scan is too small (a piece of a face) or too large for a face scan."""
    if lo <= extent <= hi:
        return
    direction = "small" if extent < lo else "large"
    head = f"{what} spans {extent:.3g} mm but a face scan spans {lo:g}-{hi:g} mm: "
    for power in (1, 3, -1, -3, 2, -2):
        if _TYPICAL_HEAD_MM[0] <= extent * 10.0 ** power <= _TYPICAL_HEAD_MM[1]:
            hint = _UNIT_HINTS.get(power, f"rescale by 1e{power}")
            raise _fail("units", f"{head}its coordinates look ~{10.0 ** abs(power):g}x too "
                        f"{direction} ({hint})")
    if lo / 3 <= extent <= 3 * hi:
        hint = ("a piece of a face? `mfm repair` takes pieces" if extent < lo else
                "more than a head? crop it to the head")
        raise _fail("units", f"{head}too {direction} for a face scan ({hint})")
    power = int(np.round(np.log10(np.sqrt(lo * hi) / max(extent, 1e-300))))
    raise _fail("units", f"{head}its coordinates look ~{10.0 ** abs(power):g}x too "
                f"{direction} (rescale by 1e{power})")


def _check_input(vertices, faces, copy_at_most=None):
    """Checked float64 vertices and int64 faces: copies (inputs are never
    mutated), except for a mesh with more than ``copy_at_most`` vertices (the
    working-copy path reads them only)."""
    v = np.asarray(vertices)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (n, 3), got {v.shape}")
    if not (np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)):
        raise ValueError(f"vertices must be numbers, got {v.dtype}")
    f = np.zeros((0, 3), np.int64) if faces is None else np.asarray(faces)
    if f.size == 0:
        f = np.zeros((0, 3), np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (m, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integers, got {f.dtype}")
    if len(v) == 0:
        raise _fail("too_little_data", "the scan has no vertices")
    if len(v) >= 2**31 - 1:
        raise ValueError(f"{len(v)} vertices: more than PyMeshLab can index")
    copy = not (copy_at_most and len(f) and len(v) > copy_at_most)
    v = np.array(v, dtype=np.float64) if copy else np.asarray(v, dtype=np.float64)
    # above the budget, a finite sum proves every coordinate finite (a NaN or Inf
    # makes it NaN or Inf; finite values that overflow it get the full test): no
    # (n, 3) temporary
    with np.errstate(invalid="ignore", over="ignore"):
        finite_sum = not copy and bool(np.isfinite(np.add.reduce(v, axis=None)))
    if not finite_sum and not np.isfinite(v).all():   # one pass; rows counted only on failure
        finite = np.isfinite(v).all(axis=1)
        raise _fail("nan", f"{int((~finite).sum())} of {len(v)} vertices have NaN/Inf coordinates")
    f = np.array(f, dtype=np.int64) if copy else np.asarray(f, dtype=np.int64)
    # (a mesh above the budget: checked by _referenced, in the same pass that
    # counts the vertices' faces)
    if copy and len(f) and (f.min() < 0 or f.max() >= len(v)):
        _bad_faces(f, len(v))
    return v, f


def _bad_faces(f, n):
    raise _fail("bad_faces", f"face indices out of range [0, {n}): "
                f"min {int(f.min())}, max {int(f.max())}")


def _referenced(f, n):
    """Vertices (n,) bool used by a face of ``f`` (m, 3); ScanError ``bad_faces``
    for an index outside [0, n): a negative one by the minimum (numpy would wrap
    it), one >= n by the scatter's own bounds check (no table of the largest
    index: a corrupt 2**40 allocates nothing). The scatter is cheaper than a
    ``np.bincount`` of the same indices (~30 vs ~45 ms on 3M faces)."""
    used = np.zeros(n, bool)
    if len(f) == 0:
        return used
    if f.min() < 0:
        _bad_faces(f, n)
    try:
        used[f.reshape(-1)] = True
    except IndexError:                              # an index >= n
        _bad_faces(f, n)
    return used


# ---------------------------------------------------------------- the stage

def cleanup(vertices, faces, params=CleanupParams()):
    """Clean a raw scan mesh (DESIGN.md §2.1).

    Steps: duplicate vertices (merged), null faces, duplicate faces, unreferenced
    vertices (PyMeshLab); non-manifold edges (the faces that do not continue the
    surface removed); non-manifold vertices split into one vertex per fan; small
    components removed (bounding-box diagonal < ``min_component_ratio`` × the
    largest's); units and degeneracy
    checks on the largest component; spikes flattened (or removed). Holes are
    never closed.

    Parameters
    ----------
    vertices : (n, 3) float
        Scan vertices, mm.
    faces : (m, 3) int
        Triangles; (0, 3) or None for a point cloud.
    params : CleanupParams

    Returns
    -------
    CleanupResult

    Raises
    ------
    ScanError
        Stage ``cleanup``; reasons ``no_faces`` (point cloud and
        ``mesh_point_clouds`` False), ``nan``, ``bad_faces``, ``units``,
        ``degenerate``, ``too_little_data``.
    """
    if not isinstance(params, CleanupParams):
        raise TypeError(f"params must be CleanupParams, got {type(params).__name__}")
    v, f = _check_input(vertices, faces, copy_at_most=params.max_vertices)
    n_in = len(v)
    if params.max_vertices and len(f) and n_in > params.max_vertices:
        return _cleanup_working_copy(v, f, params)
    removed = dict.fromkeys(REMOVAL_KINDS, 0)
    ids = np.arange(n_in, dtype=np.int64)
    lo, hi = params.size_range_mm

    if len(f) == 0:
        if not params.mesh_point_clouds:
            raise _fail("no_faces", f"point cloud without faces ({n_in} points): give a mesh, "
                        f"or enable mesh_point_clouds to mesh it by ball pivoting")
        if n_in < params.min_vertices:
            raise _fail("too_little_data", f"point cloud of {n_in} points "
                        f"(at least {params.min_vertices} needed)")
        _check_units(float(np.ptp(v, axis=0).max()), lo, hi, "the point cloud")
        v, f, ids = _ball_pivoting(v, params.ball_radius_mm)
        removed["meshed_point_cloud"] = 1
        if len(f) == 0:
            raise _fail("degenerate", f"ball pivoting made no triangles from {n_in} points")

    m_in = len(f)
    topo = _Topology(f, len(v))
    if _needs_repair(v, f, topo):
        v, f, ids, r, topo = _pymeshlab_clean(v, f, ids)
        for k, x in r.items():
            removed[k] += x
        f, removed["nonmanifold_edges"] = _repair_nonmanifold_edges(v, f, topo)
        if removed["nonmanifold_edges"]:
            v, f, ids, n_unref = _drop_unreferenced(v, f, ids)
            removed["unreferenced_vertices"] += n_unref
            topo = _Topology(f, len(v))
    if len(f) == 0:
        raise _fail("degenerate", f"none of the {m_in} faces has a non-zero area")

    f, source, n_split = _split_nonmanifold_vertices(topo)
    if n_split:
        v, ids = v[source], ids[source]
        topo = topo.relabel(f, len(v))
    removed["nonmanifold_vertices"] = n_split

    v, f, ids, topo, n_small, label, extent = _remove_small_components(
        v, f, ids, topo, params.min_component_ratio)
    removed["small_components"] += n_small
    # all kept components: a scan cut in two by a hole is still one face
    extent = float(np.ptp(v, axis=0).max())
    _check_units(extent, lo, hi, "the scan (without fragments)")
    sv = np.linalg.svd(v[:: max(1, len(v) // 5000)] - v.mean(0), compute_uv=False)
    if sv[1] < 1e-6 * sv[0]:
        raise _fail("degenerate", "the scan's points lie on a line")

    if params.spike_passes:
        if params.spike_action == "flatten":
            v, removed["spikes"] = _flatten_spikes(v, f, topo.adjacency, params.spike_threshold,
                                                   params.spike_passes)
        else:
            v, f, ids, n_sp, n_extra = _remove_spikes(v, f, ids, topo, params)
            removed["spikes"] += n_sp
            removed["small_components"] += n_extra
            topo = _Topology(f, len(v))
            label = None

    if len(v) < params.min_vertices or len(f) == 0:
        raise _fail("too_little_data", f"{len(v)} of {n_in} vertices left after cleanup "
                    f"(at least {params.min_vertices} needed)")
    stats = _boundary_stats(topo, label)
    return CleanupResult(vertices=v, faces=f, kept_vertex_ids=ids, removed=removed,
                         extent_mm=float(extent), **stats)


_CLUSTER_EXTENT_MM = 1e9     # no scan in mm spans 1,000 km, fragments included


def _check_clusterable(v, used, params):
    """ScanError ``units`` for a mesh above the budget whose used vertices span more
    than ``_CLUSTER_EXTENT_MM`` (or overflow float64): its grid would not fit the
    clustering's arithmetic. Smaller extents are judged later, on the working copy
    without its fragments, as below the budget."""
    lo, hi = _bounds(v)
    with np.errstate(over="ignore", invalid="ignore"):
        extent = float((hi - lo).max())
    if extent <= _CLUSTER_EXTENT_MM:
        return
    if not used.all():                              # unused far vertices do not count
        lo, hi = _bounds(np.compress(used, v, axis=0))
        with np.errstate(over="ignore", invalid="ignore"):
            extent = float((hi - lo).max())
        if extent <= _CLUSTER_EXTENT_MM:
            return
    if not np.isfinite(extent):
        raise _fail("units", "the scan spans more than 1e308 mm (beyond float64): its "
                    "coordinates are not in mm, or are corrupt")
    _check_units(extent, *params.size_range_mm, "the scan")


def _cleanup_working_copy(v, f, params):
    """Cleanup of a mesh above the vertex budget: its clustered working copy
    (``stages.registration.workcopy.cluster_decimate``) cleaned in full, the ids mapped back
    to the input's vertices."""
    used = _referenced(f, len(v))
    _check_clusterable(v, used, params)
    wc = cluster_decimate(v, f, params.working_vertices, used=used)
    res = cleanup(wc.vertices, wc.faces, replace(params, max_vertices=0))
    clean_of_work = np.full(len(wc.vertices), -1, np.int64)
    clean_of_work[res.kept_vertex_ids] = np.arange(len(res.kept_vertex_ids))
    # cluster -1 (no working vertex) takes the appended -1
    scan_to_work = np.take(np.r_[clean_of_work, -1], wc.cluster, mode="wrap")   # (-1: the last)
    return replace(res, kept_vertex_ids=wc.vertex_ids[res.kept_vertex_ids],
                   scan_to_work=scan_to_work,
                   working_copy=dict(n_vertices=int(len(v)), n_faces=int(len(f)),
                                     n_working=int(len(wc.vertices)), cell_mm=wc.cell_mm))


def _remove_small_components(v, f, ids, topo, ratio):
    """Remove components with bbox diagonal < ratio × the largest's.

    Returns (v, f, ids, topo, vertices removed, component label (n',), largest
    extent of the largest component in mm)."""
    n_comp, label = connected_components(topo.adjacency, directed=False)
    ext = _bbox_per_label(v, label, n_comp)
    diag = np.linalg.norm(ext, axis=1)
    big = int(np.argmax(diag))
    extent = float(ext[big].max())
    keep_comp = diag >= ratio * diag[big]
    if keep_comp.all():
        return v, f, ids, topo, 0, label, extent
    keep = keep_comp[label]
    v, f, ids = _keep_vertices(v, f, ids, keep)
    # removing whole components keeps the order and the face counts of the other
    # edges (the result has no sorted-order fields: interior_pairs is not available)
    ekeep = keep[topo.lo]
    sub = object.__new__(_Topology)
    sub.faces, sub.n, sub._A = f, len(v), None
    remap = np.cumsum(keep) - 1
    sub.lo, sub.hi, sub.count = remap[topo.lo[ekeep]], remap[topo.hi[ekeep]], topo.count[ekeep]
    fkeep = np.repeat(keep[topo.faces[:, 0]], 3)
    sub.eid = (np.cumsum(ekeep) - 1)[topo.eid[fkeep]]
    sub._order = sub._start = None
    return v, f, ids, sub, int((~keep).sum()), label[keep], extent


def _remove_spikes(v, f, ids, topo, params):
    """Delete spike vertices (and their faces); re-split non-manifold vertices and
    drop what becomes unreferenced or a small component.

    Returns (v, f, ids, spikes removed, further vertices removed)."""
    n_spikes = n_extra = 0
    for _ in range(params.spike_passes):
        score = _Rings(f, topo.adjacency).scores(v)[0]
        hit = _detect_spikes(score, topo.adjacency, params.spike_threshold)
        if not hit.any():
            break
        n_spikes += int(hit.sum())
        v, f, ids = _keep_vertices(v, f, ids, ~hit)
        v, f, ids, n_unref = _drop_unreferenced(v, f, ids)
        n_extra += n_unref
        if len(f) == 0:
            break
        topo = _Topology(f, len(v))
        f, source, n_split = _split_nonmanifold_vertices(topo)
        if n_split:
            v, ids = v[source], ids[source]
            topo = _Topology(f, len(v))
        v, f, ids, topo, n_small, _, _ = _remove_small_components(
            v, f, ids, topo, params.min_component_ratio)
        n_extra += n_small
    return v, f, ids, n_spikes, n_extra


def _boundary_stats(topo, label=None):
    n = topo.n
    if label is None:
        n_comp, label = connected_components(topo.adjacency, directed=False)
    else:
        n_comp = len(np.unique(label))
    b = topo.count == 1
    bl, bh = topo.lo[b], topo.hi[b]
    out = dict(boundary_edges=int(b.sum()), n_components=int(n_comp), n_boundary_loops=0,
               n_holes=0)
    if len(bl) == 0:
        return out
    G = sparse.csr_matrix((np.ones(len(bl)), (bl, bh)), shape=(n, n))
    _, loop = connected_components(G, directed=False)
    loop_e = loop[bl]                                    # loop of each boundary edge
    first = np.zeros(loop.max() + 1, np.int64)
    first[loop_e] = np.arange(len(bl))                   # any edge of each loop
    loops = np.unique(loop_e)
    comp_of_loop = label[bl[first[loops]]]
    out["n_boundary_loops"] = int(len(loops))
    out["n_holes"] = int(len(loops) - len(np.unique(comp_of_loop)))
    return out


def boundary_stats(vertices, faces):
    """Boundary edges, boundary loops and holes of a mesh.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int, edge-manifold

    Returns
    -------
    dict with ``boundary_edges`` (edges in one face), ``n_boundary_loops``
    (connected loops of boundary edges), ``n_holes`` (loops minus one outer
    border per component that has a boundary) and ``n_components``.
    """
    return _boundary_stats(_Topology(np.asarray(faces, np.int64), len(vertices)))
