"""A working copy of bounded size for scans of millions of vertices (issue 15).

The registration needs a few tens of thousands of vertices near the face;
photogrammetry scans bring 0.5-5 M. Above a vertex budget the costly steps
(cleanup's spike and component tests, landmarks, warp, ray casting) run on a
*working copy*: the scan decimated by vertex clustering, whose vertices are
scan vertices (one representative per occupied grid cell, the one nearest the
cell's centroid: positions exact, no new geometry), and whose faces are the
scan's faces renamed to the representatives (faces that collapse are dropped).
Clustering is linear in the scan size (two sorts of the vertex keys) and
needs no topology of the full scan. Afterwards :func:`onto_scan` moves the
registered points from the working copy onto the full-resolution scan
(closest point on the scan's triangles near each hit), so ``registered``
carries the full-resolution geometry and its triangle + barycentric
coordinates point into the original scan's faces.

Scans at or below the budget never get here: their results are unchanged.
"""
from dataclasses import dataclass

import numpy as np

from stages.geometry.mesh import _cross
from stages.geometry.nearest import KDTree


def _corner_cross(points, faces):
    """(b - a) x (c - a) (m, 3) of each face (m, 3) on ``points`` (n, 3): the
    corners gathered by ``np.take`` (numpy's 2-D fancy indexing is several times
    slower here); the same values as ``_cross(p[f[:, 1]] - p[f[:, 0]], ...)``."""
    a = np.take(points, faces[:, 0], axis=0)
    return _cross(np.take(points, faces[:, 1], axis=0) - a, np.take(points, faces[:, 2], axis=0) - a)


@dataclass(frozen=True, eq=False)
class WorkingCopy:
    """A scan decimated by vertex clustering.

    Attributes
    ----------
    vertices : (k, 3) float64
        Representative scan vertices, mm (``scan_vertices[vertex_ids]``).
    faces : (m', 3) int64
        Scan faces renamed to the representatives; faces with a repeated
        representative dropped (duplicates and non-manifold edges remain for the
        cleanup to repair).
    vertex_ids : (k,) int64
        Scan vertex of each working vertex.
    cluster : (n,) int64
        Working vertex standing for each scan vertex (its cell's representative).
    cell_mm : float
        Grid cell side, mm.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_ids: np.ndarray
    cluster: np.ndarray
    cell_mm: float


_DENSE_CELLS = 1 << 24     # grids up to this many cells are labelled without a sort
_SUB_TARGET = 0.97         # a ~8-per-cell subsample's cells, as a share of the budget, ...
_SUB_BAND = 0.97           # ... aimed at within this band
_OUTLIER_SHARE = 0.1       # a cell with fewer vertices than this share of a typical cell's ...
_TYPICAL_MIN = 10          # ... is an outlier's, when a typical cell holds more than this
_SPIKE_VERTICES = 2        # (with at most this many vertices, or beside a full cell)
_HOLE_EDGES = 6            # boundary loops of at most this many edges are closed
_FACE_CHUNK = 1 << 18      # faces renamed per chunk
_CHUNK = 1 << 15           # points per chunk of a chain of element-wise passes (in cache)
_VORONOI_CHUNK = 1 << 16   # vertices per chunk of the Voronoi relabel
# Gathers of valid indices use ``np.take(..., mode="wrap")`` (or "clip"): the same
# values as the default, whose bounds check makes a gather ~1.8x slower (numpy 2.4:
# ~4.6 vs ~2.5 ns per element); "wrap" also maps -1 to the last entry, as indexing
# does. Indices computed here are valid by construction; the scan's own face indices
# are checked by the cleanup before they get here.


def _bounds(points):
    """Per-axis min and max (3,) of points (n, 3): reduced as rows of 256 points
    (numpy reduces an (n, 3) array along axis 0 slowly, 3 wide; 16 wide is still
    ~2x slower on 1.5M points)."""
    w = 256
    n = len(points) // w * w
    b = points[:n].reshape(-1, 3 * w)
    lo = b.min(axis=0).reshape(w, 3).min(axis=0) if n else np.full(3, np.inf)
    hi = b.max(axis=0).reshape(w, 3).max(axis=0) if n else np.full(3, -np.inf)
    if n < len(points):
        lo = np.minimum(lo, points[n:].min(axis=0))
        hi = np.maximum(hi, points[n:].max(axis=0))
    return lo, hi


def _dims(lo, hi, h):
    return ((hi - lo) * (1.0 / h)).astype(np.int64) + 1


def _cell_keys(points, lo, dims, h, frac=True):
    """Grid cell key (n,) int64 of each point (inside the box from ``lo``) for
    cells of side ``h``, and (with ``frac``, else None) each point's position in
    its cell (3, n) float32 in [0, 1) (cell units, one row per axis; float32:
    1e-4 mm on a 4 mm cell). Computed in chunks of ``_CHUNK`` points, whose
    temporaries stay in the cache (the same values, ~1.7x faster on 1.5M points)."""
    n = len(points)
    fr = np.empty((3, n), np.float32) if frac else None
    key = np.empty(n, np.int64)
    top = np.nextafter(np.float32(1), np.float32(0))
    # below 2^53 cells the key is accumulated in float64 (integers: exact) and cast
    # once, without an int <-> float cast per axis; above, in int64. The cell indices
    # are floats either way (np.floor: SIMD; >= 0, so floor is truncation).
    exact = float(np.prod(np.asarray(dims, np.float64))) < 2.0 ** 53
    mult = [float(d) if exact else int(d) for d in dims]
    x, fl = np.empty(min(n, _CHUNK)), np.empty(min(n, _CHUNK))
    # the float key buffer, or the int64 cell indices added to the int64 key
    kf = np.empty(min(n, _CHUNK)) if exact else np.empty(min(n, _CHUNK), np.int64)
    for s in range(0, n, _CHUNK):
        e = min(s + _CHUNK, n)
        xs, fs = x[:e - s], fl[:e - s]
        ks, ii = (kf[:e - s], fs) if exact else (key[s:e], kf[:e - s])
        for axis in range(3):
            np.subtract(points[s:e, axis], lo[axis], out=xs)
            xs *= 1.0 / h
            np.floor(xs, out=fs)
            if frac:
                xs -= fs
                fr[axis, s:e] = xs
            if not exact:
                np.copyto(ii, fs, casting="unsafe")
            if axis:
                ks *= mult[axis]
                ks += ii
            else:
                np.copyto(ks, ii, casting="unsafe")
        if exact:
            np.copyto(key[s:e], ks, casting="unsafe")
        if frac:
            np.clip(fr[:, s:e], 0.0, top, out=fr[:, s:e])
    return key, fr


def _label(key, n_cells, table=False):
    """Occupied cells: (label (n,) int32 in [0, k), k) with labels in key order;
    with ``table``, also the occupied cells' keys (k,) sorted and, for a grid of at
    most ``_DENSE_CELLS`` cells, the label of every cell (n_cells,) int32 (-1:
    empty), else None."""
    if n_cells <= _DENSE_CELLS:                               # linear: no sort
        occupied = np.zeros(n_cells, bool)
        occupied[key] = True
        cells = np.flatnonzero(occupied)
        lut = np.full(n_cells, -1, np.int32) if table else np.empty(n_cells, np.int32)
        lut[cells] = np.arange(len(cells), dtype=np.int32)
        return (np.take(lut, key, mode="wrap"), len(cells)) + ((cells, lut) if table else ())
    cells, label = np.unique(key, return_inverse=True)
    return (label.ravel().astype(np.int32), len(cells)) + ((cells, None) if table else ())


def _n_cells(points, lo, hi, h, inliers=False):
    """Occupied cells of side ``h``; with ``inliers``, those :func:`_inlier_cells` keeps."""
    dims = _dims(lo, hi, h)
    # a subsample's few keys: sorted (SIMD) rather than labelled through a dense
    # table of every cell (allocating it costs more); the same cells and counts
    key = np.sort(_cell_keys(points, lo, dims, h, frac=False)[0])
    start = _runs(key)
    k = len(start)
    if not inliers:
        return k
    inlier = _inlier_cells(np.diff(np.r_[start, len(key)]), key[start], None, dims,
                           typical_min=1, alone=False)
    return k if inlier is None else int(inlier.sum())


def _typical_count(count):
    """Vertex count of a typical vertex's cell: the median of the cells' counts
    weighted by those counts (outlier cells, a vertex each, do not pull it down)."""
    c = np.sort(count)
    cum = np.cumsum(c)
    return float(c[np.searchsorted(cum, 0.5 * cum[-1])])


def _neighbour_max(count, cells, lut, dims, rows=None):
    """Largest vertex count among each occupied cell's 26 neighbours (0: none):
    (k,), or (len(rows),) for the cells ``rows`` (indices into ``cells``) only."""
    k = len(cells)
    mine = cells if rows is None else np.take(cells, rows)
    if len(mine) == 0:
        return np.zeros(0, count.dtype)
    sx, sy = int(dims[1] * dims[2]), int(dims[2])
    off = np.array([a * sx + b * sy + c for a in (-1, 0, 1) for b in (-1, 0, 1)
                    for c in (-1, 0, 1) if a or b or c], np.int64)
    q = mine[None, :] + off[:, None]                          # (26, r): all at once
    if lut is not None:
        lab = np.take(lut, q, mode="clip")
    else:
        i = np.minimum(np.searchsorted(cells, q), k - 1)
        lab = np.where(np.take(cells, i) == q, i, -1)
    # -1 (no cell) wraps to the appended 0
    return np.take(np.r_[count, 0], lab, mode="wrap").max(axis=0)


def _inlier_cells(count, cells, lut, dims, typical_min=_TYPICAL_MIN, alone=True):
    """Cells (k,) bool not an outlier's, or None (every cell) when a typical cell
    holds at most ``typical_min`` vertices. On a scan many times denser than the
    budget, a cell with fewer than ``_OUTLIER_SHARE`` of a typical cell's vertices
    is an outlier's if it holds at most ``_SPIKE_VERTICES`` or fewer than that share
    of the fullest of its 26 neighbours': a spike's or a speck's (a spike is one
    vertex displaced along the ray: kept, it would be a working vertex of its own,
    its fan a tent over the surface). Sparse cells among sparse ones stay: a mesh
    of uneven density (coarse where the surface is flat) keeps its coarse parts.
    ``alone`` False: only the cells dwarfed by a neighbour's (on a subsample, whose
    few-vertex cells are not a spike's)."""
    typical = _typical_count(count)
    if typical <= typical_min:
        return None
    few = count < _OUTLIER_SHARE * typical
    if not few.any():
        return ~few
    rows = np.flatnonzero(few)                       # only the sparse cells' neighbours matter
    fc = count[rows]
    dwarfed = fc < _OUTLIER_SHARE * _neighbour_max(count, cells, lut, dims, rows)
    out = np.ones(len(count), bool)
    out[rows] = ~(((fc <= _SPIKE_VERTICES) | dwarfed) if alone else dwarfed)
    return out


def _voronoi_labels(frac, cell, dims, cells, lut, label, rep_frac, out=None):
    """Each clustered vertex's nearest representative among its own cell's and the
    six face-neighbour cells' representatives: labels (n,) int32, -1 for the
    vertices of outlier cells.

    ``frac`` (3, n) float32 is each vertex's position in its cell (cell units),
    ``cell`` (n,) its cell (an index into ``cells``, the occupied cells' keys),
    ``label`` (k,) the working vertex of each cell (-1: an outlier's), ``rep_frac``
    (3, k') each representative's position in its own cell; ``out`` (n,) int32, if
    given, receives the labels (it may be ``cell``'s own int32 buffer: ``cell`` is
    read as an intp copy first).

    The clusters become (nearly) the Voronoi regions of the representatives on
    the surface, whose borders are bisectors of neighbouring representatives,
    across the surface: noise along the surface normal does not move a vertex
    into another cluster. The grid's own planes cut a noisy surface lying along
    them into islands, whose renamed faces overlap (holes and fins in the working
    copy of a dense noisy scan). A neighbour's representative is only measured
    for the vertices whose distance to it along the axis (to the shared face plus
    the representative's depth beyond it) is below their best so far (exact), and
    only for the vertices whose bound over all six (the distance to their cell's
    nearest face plus the smallest of the six depths) is below the distance to
    their own representative: the same labels, most vertices tested once."""
    k = len(cells)
    strides = (int(dims[1] * dims[2]), int(dims[2]), 1)
    rep = [np.ascontiguousarray(rep_frac[a]) for a in range(3)]
    # the working vertex of each cell's six neighbours (6, k), -1: none, and how far
    # into that cell its representative lies across the shared face (cell units);
    # intp indices throughout (numpy converts int32 ones on every take)
    nb = np.empty((6, k), np.intp)
    depth = np.full((6, k), np.inf, np.float32)
    for axis, stride in enumerate(strides):
        for j, sign in enumerate((-1, 1)):
            q = cells + sign * stride
            if lut is not None:
                lab = np.take(lut, q, mode="clip")
            else:
                i = np.minimum(np.searchsorted(cells, q), k - 1)
                lab = np.where(cells[i] == q, i, -1)
            w = np.where(lab >= 0, label[np.maximum(lab, 0)], -1)
            nb[2 * axis + j] = w
            has = w >= 0
            x = rep[axis][w[has]]
            depth[2 * axis + j, has] = (1.0 - x) if sign < 0 else x
    # the smallest depth of each cell (inf for an outlier's cell: never tested)
    mind = depth.min(axis=0)
    mind[label < 0] = np.inf
    lz = np.maximum(label, 0)
    repc = [r[lz] for r in rep]                      # each cell's representative
    cell = np.asarray(cell).astype(np.intp, copy=False)
    n = len(cell)
    own = np.empty(n, np.int32) if out is None else out      # (n,) int32, may be overwritten
    one = np.float32(1)
    # in chunks of ``_VORONOI_CHUNK`` vertices (each vertex's answer is its own: the
    # same labels; no (n,) temporaries)
    t = np.empty(min(n, _VORONOI_CHUNK), np.float32)
    for s in range(0, n, _VORONOI_CHUNK):
        e = min(s + _VORONOI_CHUNK, n)
        c, fa, tt = cell[s:e], frac[:, s:e], t[:e - s]
        # squared distance to the own representative (outliers' rows: ignored)
        best = np.take(repc[0], c, mode="wrap")
        np.subtract(fa[0], best, out=best)
        best *= best
        for axis in (1, 2):
            np.take(repc[axis], c, out=tt, mode="clip")      # (valid indices: no check)
            np.subtract(fa[axis], tt, out=tt)
            tt *= tt
            best += tt
        # a lower bound of the distance to any neighbour's representative: the
        # cell's nearest face plus the smallest depth beyond the faces
        np.subtract(one, fa[0], out=tt)
        m = np.minimum(fa[0], tt)
        for axis in (1, 2):
            np.minimum(m, fa[axis], out=m)
            np.subtract(one, fa[axis], out=tt)
            np.minimum(m, tt, out=m)
        np.take(mind, c, out=tt, mode="clip")
        m += tt
        m *= m
        rows = np.flatnonzero(m < best)
        o = own[s:e]
        np.take(label, c, out=o, mode="clip")
        if len(rows) == 0:
            continue
        fr = [np.take(fa[a], rows, mode="wrap") for a in range(3)]
        rc = np.take(c, rows, mode="wrap")
        lab_best = np.take(o, rows, mode="wrap")
        best = np.take(best, rows, mode="wrap")
        for axis in range(3):
            for j, sign in enumerate((-1, 1)):
                # a lower bound of the distance to the neighbour's representative
                # (a gap of inf, no neighbour, is never below)
                gap = np.take(depth[2 * axis + j], rc, mode="wrap")
                gap += fr[axis] if sign < 0 else one - fr[axis]
                gap *= gap
                sel = np.flatnonzero(gap < best)
                if len(sel) == 0:
                    continue
                lab = np.take(nb[2 * axis + j], np.take(rc, sel, mode="wrap"), mode="wrap")
                d = None
                for a in range(3):
                    x = np.take(fr[a], sel, mode="wrap")
                    x -= np.take(rep[a], lab, mode="wrap")
                    if a == axis:
                        x -= np.float32(sign)                # the neighbour cell's offset
                    x *= x
                    d = x if d is None else d + x
                better = d < np.take(best, sel, mode="wrap")
                sel = np.compress(better, sel)
                best[sel] = np.compress(better, d)
                lab_best[sel] = np.compress(better, lab)
        o[rows] = lab_best
    return own


def _adopt_outliers(rows, f, cluster, rounds=3):
    """The faces ``rows`` (q,) of ``f`` (m, 3) that hold a vertex of an outlier
    cell (-1 in ``cluster``), renamed (q, 3) after those vertices are given a face
    neighbour's working vertex (the largest), so that their faces still join the
    clusters around them (a spike dropped with its fan leaves a hole where its
    neighbours fall in three clusters); ``cluster`` (n,) is updated in place.
    Vertices with no clustered neighbour after ``rounds`` stay -1 (their faces
    still hold a -1)."""
    ids_all = np.take(f, rows, axis=0)
    out = np.take(cluster, ids_all, mode="wrap")
    # on columns (1-D takes and assignments: numpy's 2-D row indexing is slow)
    ic = [np.ascontiguousarray(ids_all[:, i]) for i in range(3)]
    oc = [np.ascontiguousarray(out[:, i]) for i in range(3)]
    act = np.arange(len(rows))                                # rows still holding a -1
    for _ in range(rounds):
        if len(act) == 0:
            break
        sub = [np.take(x, act, mode="wrap") for x in oc]
        ids = [np.take(x, act, mode="wrap") for x in ic]
        top = np.maximum(np.maximum(sub[0], sub[1]), sub[2])  # the largest
        # each -1 vertex's largest ``top`` over its faces: the last of its run in
        # a sort of vertex * 2^32 + top (ids < 2^31, tops >= 0)
        pk = []
        for i in range(3):
            m = (sub[i] < 0) & (top >= 0)
            pk.append((np.compress(m, ids[i]).astype(np.int64) << 32) | np.compress(m, top))
        pk = np.concatenate(pk)
        if len(pk) == 0:
            break
        pk.sort()
        vid = pk >> 32
        last = np.flatnonzero(np.r_[vid[1:] != vid[:-1], True])
        cluster[vid[last]] = (pk[last] & 0xFFFFFFFF).astype(cluster.dtype)
        for i in range(3):
            sub[i] = np.take(cluster, ids[i], mode="wrap")
            oc[i][act] = sub[i]
        act = np.compress((sub[0] < 0) | (sub[1] < 0) | (sub[2] < 0), act)
    out = np.empty((len(rows), 3), cluster.dtype)
    for i in range(3):
        out[:, i] = oc[i]
    return out


def _stable_order(keys):
    """Stable sort of int keys (n,): (order (n,) intp, sorted keys (n,) int64).

    Keys >= 0 small enough to carry the position in their low bits (key * 2^b +
    position < 2^63, b the bits of n - 1) are sorted as those packed values by
    ``np.sort`` (SIMD; ~4x faster than ``np.argsort`` on int64 here, and stable:
    equal keys keep their positions' order); others by a stable argsort."""
    keys = np.asarray(keys)
    n = len(keys)
    if n == 0:
        return np.zeros(0, np.intp), keys[:0].astype(np.int64)
    b = max(int(n - 1).bit_length(), 1)
    if int(keys.min()) >= 0 and int(keys.max()) < (1 << (63 - b)):
        packed = keys.astype(np.int64)                        # a copy: sorted in place
        packed <<= b
        packed |= np.arange(n, dtype=np.int64)
        packed.sort()
        o = (packed & ((1 << b) - 1)).astype(np.intp, copy=False)
        packed >>= b
        return o, packed
    o = np.argsort(keys, kind="stable")
    return o, keys[o].astype(np.int64, copy=False)


def _runs(ks):
    """Start (g,) of each run of equal values in sorted ``ks`` (n,) (n > 0)."""
    flag = np.empty(len(ks), bool)
    flag[0] = True
    np.not_equal(ks[1:], ks[:-1], out=flag[1:])
    return np.flatnonzero(flag)


def _unique_first(keys):
    """``np.unique(keys, return_index=True, return_counts=True)`` of int keys (n,):
    the sorted distinct keys, each one's first position and its count (a stable
    sort: the first of each run is the smallest position)."""
    return _unique_sorted(keys, inverse=False)


def _unique_inverse(keys):
    """``np.unique(keys, return_inverse=True, return_counts=True)`` of int keys
    (n,): sorted distinct keys (g,), each key's index among them (n,) intp, counts
    (g,) (numpy's own sorts with a stable argsort; the packed sort is cheaper)."""
    return _unique_sorted(keys, inverse=True)


def _unique_sorted(keys, inverse):
    """Distinct int keys (g,), then each one's first position (g,) or, ``inverse``,
    each key's index among them (n,), then counts (g,), from one stable sort."""
    keys = np.asarray(keys)
    if len(keys) == 0:
        e = np.zeros(0, np.intp)
        return keys[:0], e, e
    o, ks = _stable_order(keys)
    start = _runs(ks)
    if inverse:
        run = np.zeros(len(keys), np.intp)
        run[start[1:]] = 1
        np.cumsum(run, out=run)
        second = np.empty(len(keys), np.intp)
        second[o] = run
    else:
        second = o[start]
    return ks[start].astype(keys.dtype, copy=False), second, np.diff(np.r_[start, len(keys)])


def _group_best(keys, score):
    """For each distinct key of ``keys`` (n,) int, the position of its element of
    the largest ``score`` (n,) int (distinct within a key): positions (g,) in
    key order."""
    o, ks = _stable_order(keys)
    start = _runs(ks)
    sc = np.take(score, o, mode="wrap")
    top = np.repeat(np.maximum.reduceat(sc, start), np.diff(np.r_[start, len(keys)]))
    return np.compress(sc == top, o)


def _consistent_faces(faces, area):
    """Renamed faces (m, 3) reduced to an oriented manifold: each directed edge in
    at most one face (so at most two faces per edge, turned the same way).

    Faces are first merged by their vertex set; the ``support`` of a merged face
    is the number of scan faces renamed to it, its orientation theirs (the
    majority). Where the clusters of a 4-cluster junction are joined both ways
    across (the four triangles of a tetrahedron, each edge of the square crowded)
    the faces sharing a directed edge compete and the one of highest support
    (then area, then the earlier face) wins, in rounds: a face the best on its
    three directed edges is kept and its rivals dropped -- one diagonal's pair,
    not the per-edge choice that leaves a hole. Vectorised.

    Returns
    -------
    (k, 3) int64
        Kept faces, in the order of their first renamed scan face.
    """
    f = np.asarray(faces, np.int64)
    n = np.int64(max(int(f.max()) + 1, 1))
    # oriented key: the face rotated to start at its smallest vertex
    a0, a1, a2 = (np.ascontiguousarray(f[:, i]) for i in range(3))   # columns: fast 1-D ops
    r0 = (a0 <= a1) & (a0 <= a2)
    r1 = ~r0 & (a1 <= a2)
    c0 = np.where(r0, a0, np.where(r1, a1, a2))
    c1 = np.where(r0, a1, np.where(r1, a2, a0))
    c2 = np.where(r0, a2, np.where(r1, a0, a1))
    okey = (c0 * n + c1) * n + c2
    _, first, support = _unique_first(okey)
    c0, c1, c2 = c0[first], c1[first], c2[first]
    skey = (c0 * n + np.minimum(c1, c2)) * n + np.maximum(c1, c2)
    # one orientation per vertex set: the larger support (then the earlier face)
    o = _group_best(skey, support * np.int64(len(f) + 1) - first)
    c0, c1, c2, support, first = c0[o], c1[o], c2[o], support[o], first[o]
    fo = np.stack([c0, c1, c2], axis=1)
    a = area[first]
    m = len(fo)
    de = np.concatenate([c0 * n + c1, c1 * n + c2, c2 * n + c0])
    _, eid, ecount = _unique_inverse(de)
    eid = np.ascontiguousarray(eid.reshape(3, m).T)  # (m, 3) directed edge ids
    keep = np.ones(m, bool)
    crowded = ecount[eid] > 1
    und = np.flatnonzero(crowded[:, 0] | crowded[:, 1] | crowded[:, 2])
    if len(und):
        order = und[np.lexsort((first[und], -a[und], -support[und]))]   # best first
        rank = np.zeros(m, np.int64)
        rank[order] = np.arange(len(und), 0, -1)             # best: the largest rank
        keep[und] = False
        taken = np.zeros(len(ecount), bool)
        while len(und):
            e = np.take(eid, und, axis=0)
            best = np.zeros(len(ecount), np.int64)
            np.maximum.at(best, e.ravel(), np.repeat(rank[und], 3))
            b = best[e] == rank[und][:, None]
            tk = taken[e]
            win = b[:, 0] & b[:, 1] & b[:, 2] & ~(tk[:, 0] | tk[:, 1] | tk[:, 2])
            keep[und[win]] = True
            taken[e[win].ravel()] = True
            tk = taken[e]
            und = und[~win & ~(tk[:, 0] | tk[:, 1] | tk[:, 2])]
    o = _stable_order(first[keep])[0]                        # distinct: no ties
    return np.take(np.compress(keep, fo, axis=0), o, axis=0)   # (2-D fancy indexing: slow)


def _fill_small_holes(faces, vertices, max_edges=_HOLE_EDGES):
    """Faces (m, 3) of an oriented manifold on ``vertices`` (n, 3) with its
    boundary loops of at most ``max_edges`` edges closed: fans from the loop's
    smallest vertex, turned as the faces around, of non-zero area. A loop through
    a vertex with two boundary edges out, a lone face's, or one whose fan would
    repeat an edge is left open. Such loops in a working copy are junctions the
    renamed faces missed, a cell or two across, not the scan's holes (a scan hole
    that small is below the working copy's resolution)."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return f
    n = np.int64(len(vertices))
    src = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    dst = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    ukey = np.minimum(src, dst) * n + np.maximum(src, dst)
    ekey, inv, cnt = _unique_inverse(ukey)
    bnd = np.flatnonzero(cnt[inv] == 1)              # one face: a boundary edge
    if len(bnd) == 0:
        return f
    # the hole runs against its faces: hole edge dst -> src
    hs, hd, hf = dst[bnd], src[bnd], bnd % len(f)
    out = np.bincount(hs, minlength=int(n))
    one = out[hs] == 1
    nxt = np.full(int(n), -1, np.int64)
    nxt[hs[one]] = hd[one]
    face_of = np.full(int(n), -1, np.int64)                  # face of the hole edge out
    face_of[hs[one]] = hf[one]
    start = hs[one]
    path = [start]
    length = np.zeros(len(start), np.int64)
    cur = start
    for step in range(1, max_edges + 1):
        cur = np.where(cur >= 0, nxt[np.maximum(cur, 0)], -1)
        length[(cur == start) & (length == 0)] = step
        path.append(cur)
    P = np.stack(path[:-1], axis=1)                          # (s, max_edges) loop vertices
    inloop = np.arange(max_edges)[None, :] < length[:, None]
    big = np.where(inloop, P, np.iinfo(np.int64).max)
    ok = (length >= 3) & (start == big.min(axis=1))          # each loop once, from its smallest
    new = []
    for L in range(3, max_edges + 1):
        rows = np.flatnonzero(ok & (length == L))
        if len(rows) == 0:
            continue
        loop = P[rows, :L]
        if L == 3:                                           # not a lone face's own edges
            fl = face_of[loop]
            loop = loop[~((fl[:, 0] == fl[:, 1]) & (fl[:, 1] == fl[:, 2]))]
        else:                                                # the fan's inner edges are new
            inner_a = np.repeat(loop[:, 0], L - 3)
            inner_b = loop[:, 2:L - 1].ravel()
            ik = np.minimum(inner_a, inner_b) * n + np.maximum(inner_a, inner_b)
            j = np.minimum(np.searchsorted(ekey, ik), len(ekey) - 1)
            loop = loop[(ekey[j] != ik).reshape(len(loop), L - 3).all(axis=1)]
        fan = np.stack([np.repeat(loop[:, 0], L - 2), loop[:, 1:L - 1].ravel(),
                        loop[:, 2:L].ravel()], axis=1)
        new.append(fan)
    if not new:
        return f
    new = np.concatenate(new)
    w = vertices
    c = _corner_cross(w, new)
    return np.concatenate([f, np.compress(np.einsum("ij,ij->i", c, c) > 0, new, axis=0)])


def _used_vertices(v, f, used):
    """The vertices to cluster: (all_used, uid (u,) int64 or None when every vertex
    is used, vu (u, 3) float64: ``v`` (n, 3) itself when every vertex is used);
    ``used`` (n,) bool, or None (computed from the faces ``f`` (m, 3))."""
    if used is None:
        used = np.zeros(len(v), bool)
        used[f.ravel()] = True
    else:
        used = np.asarray(used, bool)
        if used.shape != (len(v),):
            raise ValueError(f"used must have shape ({len(v)},), got {used.shape}")
    all_used = bool(used.all())
    uid = None if all_used else np.flatnonzero(used)
    vu = v if all_used else np.take(v, uid, axis=0)
    return all_used, uid, vu


def _initial_side(v, f, vu, lo, hi, max_vertices):
    """First guess of the cell side (mm) for ``max_vertices`` occupied cells: from
    the surface area of the faces ``f`` (m, 3) on ``v`` (n, 3) (a face subsample),
    corrected on a subsample of the clustered vertices ``vu`` (u, 3) (box ``lo``,
    ``hi`` (3,)) when they are several per cell."""
    ext = float((hi - lo).max())
    fsub = f[::max(1, len(f) // 20_000)]                      # area from a face subsample
    c = _corner_cross(v, fsub)
    area = 0.5 * float(np.sqrt(np.einsum("ij,ij->i", c, c)).sum()) * len(f) / len(fsub)
    # a surface crosses ~1.3 area / side^2 cells
    h = max(np.sqrt(1.3 * max(area, 1e-12) / max_vertices), ext * 1e-6, 1e-9)
    if len(vu) >= 16 * max_vertices:
        # side from a subsample of ~8 vertices per cell, corrected both ways (a noisy
        # dense scan's triangle area overstates its surface's: the side from the area
        # alone is too large), measured once: one step of the 1 / side^2 law lands in
        # the band (a second measurement would only confirm it; the full pass in
        # :func:`_fit_grid` checks the budget anyway)
        sub = np.ascontiguousarray(vu[::len(vu) // (8 * max_vertices)])   # (read 3 times)
        r = _n_cells(sub, lo, hi, h, inliers=True) / (_SUB_TARGET * max_vertices)
        if not _SUB_BAND <= r <= 1.0:
            h *= np.sqrt(r) * (1.01 if r > 1.0 else 1.0)
    elif len(vu) // (4 * max_vertices) >= 2:         # side from a subsample: cheap
        sub = vu[::len(vu) // (4 * max_vertices)]
        for _ in range(4):
            c = _n_cells(sub, lo, hi, h)
            if c <= 0.8 * max_vertices:              # a subsample misses ~15% of the cells
                break
            h *= np.sqrt(c / (0.8 * max_vertices)) * 1.01
    return h


def _fit_grid(vu, lo, hi, h, max_vertices):
    """The grid of the clustering: the cell side grown from ``h`` (or once shrunk,
    when well below the budget) until at most ``max_vertices`` inlier cells are
    occupied by the vertices ``vu`` (u, 3) (box ``lo``, ``hi`` (3,)).

    Returns (h, dims (3,) int64, frac (3, u) float32 each vertex's position in its
    cell, group (u,) int32 labels (a buffer the caller reuses), cell (u,) intp each
    vertex's cell, k occupied cells, cells (k,) their keys, lut (dense label table
    or None), inlier (k,) bool or None, k_in inlier cells)."""
    shrunk = False
    for _ in range(50):
        dims = _dims(lo, hi, h)
        key, frac = _cell_keys(vu, lo, dims, h)
        group, k, cells, lut = _label(key, int(np.prod(dims)), table=True)
        # each vertex's cell as intp (numpy converts other index types on every
        # take, np.bincount too), in the keys' buffer; the int32 labels' buffer
        # later takes the Voronoi labels (fresh memory is slow to fault in: no
        # new (n,) arrays)
        if key.dtype == np.intp:
            np.copyto(key, group)
            cell = key
        else:
            cell = group.astype(np.intp)
        inlier = _inlier_cells(np.bincount(cell, minlength=k), cells, lut, dims)
        k_in = k if inlier is None else int(inlier.sum())
        if k_in < 0.85 * max_vertices and not shrunk and k < len(vu):
            # well below the budget (the side from the area, or outliers): once smaller
            shrunk, h_ok = True, h
            h *= np.sqrt(max(k_in, 1) / (0.95 * max_vertices))
            continue
        if k_in <= max_vertices:
            break
        if shrunk and h < h_ok:                      # the smaller side overshot: back
            h = h_ok
            continue
        h *= max(np.sqrt(k_in / (0.97 * max_vertices)), 1.02)
    return h, dims, frac, group, cell, k, cells, lut, inlier, k_in


def _representatives(frac, cell, k):
    """Each cell's representative, its vertex nearest the cell's centre (ties: the
    lowest index): first (k,) int64, indices into the clustered vertices, from
    their positions in their cells ``frac`` (3, u) float32 and cells ``cell`` (u,)
    intp."""
    n = frac.shape[1]
    d2 = np.empty(n, np.float32)
    c = np.empty(min(n, _CHUNK), np.float32)
    for s in range(0, n, _CHUNK):
        e = min(s + _CHUNK, n)
        dd, cc, fa = d2[s:e], c[:e - s], frac[:, s:e]
        np.subtract(fa[0], np.float32(0.5), out=dd)
        dd *= dd
        for axis in (1, 2):
            np.subtract(fa[axis], np.float32(0.5), out=cc)
            cc *= cc
            dd += cc
    del c
    best = np.full(k, np.inf, np.float32)
    np.minimum.at(best, cell, d2)
    cand = np.flatnonzero(d2 == np.take(best, cell, mode="wrap"))
    del d2
    first = np.full(k, n, np.int64)
    np.minimum.at(first, cell[cand], cand)
    return first


def _renamed_faces(f, cluster, outliers):
    """The faces ``f`` (m, 3) renamed to working vertices through ``cluster`` (n,)
    int32, the collapsed ones dropped, in scan face order: (m', 3) int64. With
    ``outliers`` (outlier cells, -1 in ``cluster``) the faces holding an outlier's
    vertex are set aside and renamed once :func:`_adopt_outliers` has given those
    vertices a neighbour's cluster (``cluster`` is updated in place)."""
    # in chunks (no (m, 3) temporaries)
    kept, kept_rows, held = [], [], []
    for start in range(0, len(f), _FACE_CHUNK):
        # (indices checked where ``used`` was counted: no check again)
        fc = np.take(cluster, f[start:start + _FACE_CHUNK], mode="clip")
        c0, c1, c2 = fc[:, 0], fc[:, 1], fc[:, 2]
        keep = c0 != c1
        keep &= c1 != c2
        keep &= c0 != c2
        if outliers:
            neg = c0 | c1
            neg |= c2
            neg = np.flatnonzero(neg < 0)             # labels >= -1: any -1
            held.append(neg + start)
            keep[neg] = False
            rows = np.flatnonzero(keep)
            kept_rows.append(rows + start)
            kept.append(np.take(fc, rows, axis=0))
        else:
            kept.append(np.compress(keep, fc, axis=0))
    fc = np.concatenate(kept)
    if outliers:
        held = np.concatenate(held)
        sub = _adopt_outliers(held, f, cluster)
        s0, s1, s2 = sub[:, 0], sub[:, 1], sub[:, 2]
        ok = (s0 != s1) & (s1 != s2) & (s0 != s2) & ((s0 | s1 | s2) >= 0)
        order = _stable_order(np.concatenate(kept_rows + [held[ok]]))[0]   # scan face order
        fc = np.take(np.concatenate([fc, np.compress(ok, sub, axis=0)]), order, axis=0)
    return fc.astype(np.int64)


def _working_copy(v, rep, fc, cluster, h):
    """The :class:`WorkingCopy` of the scan ``v`` (n, 3) from the representatives
    ``rep`` (k,) (scan vertex ids), the renamed faces ``fc`` (m', 3) int64 and
    ``cluster`` (n,) (-1: none): zero-area faces dropped, the rest reduced to an
    oriented manifold, small holes closed, working vertices no face uses dropped
    and the indices renumbered; ``h`` the cell side, mm."""
    w = np.take(v, rep, axis=0)
    c = _corner_cross(w, fc)
    area_w = np.einsum("ij,ij->i", c, c)                     # squared: only compared
    pos = area_w > 0
    fc = _consistent_faces(np.compress(pos, fc, axis=0), np.compress(pos, area_w))
    fc = _fill_small_holes(fc, w)
    used_w = np.zeros(len(rep) + 1, bool)                   # [-1]: unused scan vertex
    used_w[fc.ravel()] = True
    remap = np.cumsum(used_w[:-1]) - 1
    remap = np.r_[np.where(used_w[:-1], remap, -1), -1]
    return WorkingCopy(vertices=np.compress(used_w[:-1], w, axis=0), faces=np.take(remap, fc),
                       vertex_ids=rep[used_w[:-1]],
                       cluster=np.take(remap, cluster, mode="wrap"), cell_mm=float(h))


def cluster_decimate(vertices, faces, max_vertices, used=None):
    """Decimate a mesh by vertex clustering to at most ``max_vertices`` vertices.

    The cell side is estimated from the surface area, then on a subsample of the
    vertices (occupied cells scale as 1 / side^2 on a surface: :func:`_initial_side`),
    and grown until at most ``max_vertices`` cells are occupied (:func:`_fit_grid`;
    cells labelled through a dense table, no sort, for grids up to 2^24 cells). On
    a scan many times denser than the budget (a typical cell holding more than
    ``_TYPICAL_MIN`` vertices) the cells of spikes and specks (:func:`_inlier_cells`)
    are not clustered: their vertices take a face neighbour's cluster
    (:func:`_adopt_outliers`). Each cell's representative is its vertex nearest the
    cell's centre (ties: the lowest index: :func:`_representatives`); only vertices
    used by a face are clustered, each to its nearest representative among its own
    and the six face-neighbour cells' (:func:`_voronoi_labels`). Faces are renamed
    to the representatives (:func:`_renamed_faces`); collapsed and zero-area faces
    are dropped, the rest reduced to an oriented manifold (:func:`_consistent_faces`)
    and boundary loops of at most ``_HOLE_EDGES`` edges closed
    (:func:`_fill_small_holes`, in :func:`_working_copy`).

    Parameters
    ----------
    vertices : (n, 3) float
        Scan vertices, mm.
    faces : (m, 3) int
        Triangles (m > 0).
    max_vertices : int
        Vertex budget (> 0).
    used : (n,) bool, optional
        The vertices a face uses, when the caller has them (else computed).

    Returns
    -------
    WorkingCopy
        ``cluster`` is -1 for scan vertices used by no face (or an outlier's with
        no clustered neighbour); a scan vertex's working vertex is of its own or a
        face-neighbour cell (an outlier's: of a mesh neighbour's).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0 or max_vertices < 1:
        raise ValueError("cluster_decimate needs faces and max_vertices >= 1")
    all_used, uid, vu = _used_vertices(v, f, used)
    lo, hi = _bounds(vu)
    h = _initial_side(v, f, vu, lo, hi, max_vertices)
    h, dims, frac, group, cell, k, cells, lut, inlier, k_in = _fit_grid(vu, lo, hi, h,
                                                                        max_vertices)
    first = _representatives(frac, cell, k)
    label = np.arange(k, dtype=np.int32)
    if inlier is not None:                            # outlier cells: not clustered
        label = np.full(k, -1, np.int32)
        label[inlier] = np.arange(k_in, dtype=np.int32)
        first = first[inlier]
    group = _voronoi_labels(frac, cell, dims, cells, lut, label, np.take(frac, first, axis=1),
                            out=group if group.dtype == np.int32 else None)
    del frac, lut, cell
    rep = first if all_used else uid[first]           # scan vertex per working vertex
    if all_used:
        cluster = group
    else:
        cluster = np.full(len(v), -1, np.int32)
        cluster[uid] = group
    fc = _renamed_faces(f, cluster, outliers=inlier is not None)
    return _working_copy(v, rep, fc, cluster, h)


def _near_scan_vertices(p, rows, wf, wt, s2w, sv, k):
    """The ``k`` nearest scan vertices of each point ``p[rows]`` (r, 3) among those
    (of ``sv`` (n, 3)) whose working vertex (``s2w`` (n,)) is a corner of a hit
    working triangle (``wf[wt[rows]]``): (distance to the nearest (r,) mm, scan
    vertex ids (r, kk)), kk = min(k, candidates); None when there are none."""
    n_work = int(max(wf.max(), s2w.max())) + 1
    mark = np.zeros(n_work + 1, bool)                         # [-1] stays False
    mark[wf[wt[rows]].ravel()] = True
    cv = np.flatnonzero(np.take(mark, s2w, mode="wrap"))   # of the hit triangles' cells
    if len(cv) == 0:
        return None
    kk = min(k, len(cv))
    # (large leaves: one tree over ~0.4M points for a few thousand queries)
    dn, near = KDTree(np.take(sv, cv, axis=0), leafsize=64).query(p[rows], k=kk)
    near = cv[near.reshape(len(rows), kk)]                    # scan vertex ids
    dn = dn.reshape(len(rows), kk)[:, 0]                      # to the nearest: on the scan
    return dn, near


def _candidate_pairs(near, sf, n_scan):
    """The scan faces of each point's near vertices ``near`` (r, kk) (ids into the
    ``n_scan`` scan vertices; faces ``sf`` (m, 3) int64), as (query, face) pairs,
    each once, in order: (q (pairs,) ascending point index, cand (pairs,) face)."""
    kk = near.shape[1]
    nv = np.sort(near, axis=None)
    nv = nv[_runs(nv)]                                        # (np.unique: a slow hash here)
    is_near = np.zeros(n_scan, bool)
    is_near[nv] = True
    # each near vertex's slot among them (nv sorted); a zeroed table is only
    # faulted in where written (~1k pages), cheaper than binary searches
    slot = np.zeros(n_scan, np.int32)
    slot[nv] = np.arange(len(nv), dtype=np.int32)
    # the (face, corner) entries of the faces that hold a near vertex, in face order
    sflat = sf.reshape(-1)
    at = np.concatenate([np.flatnonzero(np.take(is_near, sflat[s:s + 3 * _FACE_CHUNK],
                                                mode="wrap")) + s
                         for s in range(0, len(sflat), 3 * _FACE_CHUNK)])   # in sf.ravel()
    pv = np.take(slot, np.take(sflat, at, mode="wrap"), mode="wrap").astype(np.intp)
    pf = at // 3                                              # its scan face
    o = np.argsort(pv.astype(np.uint16) if len(nv) <= 1 << 16 else pv, kind="stable")  # radix
    offset = np.r_[0, np.cumsum(np.bincount(pv, minlength=len(nv)))]
    face_of = pf[o]                                           # CSR: near slot -> scan faces
    ns = np.take(slot, near.ravel(), mode="wrap").astype(np.intp)
    cnt = offset[ns + 1] - offset[ns]
    q = np.repeat(np.repeat(np.arange(len(near)), kk), cnt)
    before = np.cumsum(cnt) - cnt
    pos = np.arange(int(cnt.sum())) - np.repeat(before, cnt)
    cand = face_of[np.repeat(offset[ns], cnt) + pos]          # scan face ids
    # each (point, face) pair once (neighbouring vertices share faces), in order
    once = np.sort(_unique_first(q * np.int64(len(sf)) + cand)[1])
    return q[once], cand[once]


def _face_lower_bounds(tris, pq):
    """Lower bounds (pairs,) of the distance (mm) from each point ``pq`` (pairs, 3)
    to its face ``tris`` (pairs, 3, 3): the larger of |point - centroid| - the
    face's radius and the distance to the face's plane (none for a face of zero
    area); on coordinate rows, contiguous."""
    t = np.ascontiguousarray(tris.reshape(len(tris), 9).T)   # (9, pairs)
    pt = np.ascontiguousarray(pq.T)
    cen = [(t[j] + t[3 + j] + t[6 + j]) / 3.0 for j in range(3)]
    rad = None
    for i in range(3):
        r2 = sum((t[3 * i + j] - cen[j]) ** 2 for j in range(3))
        rad = r2 if rad is None else np.maximum(rad, r2)
    lb = np.sqrt(sum((pt[j] - cen[j]) ** 2 for j in range(3))) - np.sqrt(rad)
    ab = [t[3 + j] - t[j] for j in range(3)]
    ac = [t[6 + j] - t[j] for j in range(3)]
    nx, ny, nz = (ab[1] * ac[2] - ab[2] * ac[1], ab[2] * ac[0] - ab[0] * ac[2],
                  ab[0] * ac[1] - ab[1] * ac[0])
    nn = np.sqrt(nx * nx + ny * ny + nz * nz)
    h = np.abs((pt[0] - t[0]) * nx + (pt[1] - t[1]) * ny + (pt[2] - t[2]) * nz)
    np.divide(h, nn, out=h, where=nn > 0)
    h[nn <= 0] = 0.0                                         # no plane: no bound
    np.maximum(lb, h, out=lb)
    return lb


def _pairs_to_test(q, lb, tris, pq, dn):
    """The pairs (indices (pairs',)) that may hold their point's closest point: a
    face whose lower bound ``lb`` (pairs,) exceeds an upper bound of its point's
    distance to the scan cannot hold it (nor tie with it). The upper bound: the
    smaller of the nearest vertex's distance ``dn`` (r,) (it lies on the scan)
    and the distance to the point's candidate face of the smallest lower bound
    (computed first, one face per point): the same result, ~half the pairs.
    ``q`` (pairs,) ascending point index, ``tris`` (pairs, 3, 3), ``pq`` (pairs, 3)."""
    from trimesh.triangles import closest_point
    start = _runs(q)                                          # q ascending
    lbmin = np.minimum.reduceat(lb, start)
    at_min = np.flatnonzero(lb == np.repeat(lbmin, np.diff(np.r_[start, len(q)])))
    pick = at_min[_runs(q[at_min])]                          # the first such face per point
    cp1 = closest_point(np.take(tris, pick, axis=0), np.take(pq, pick, axis=0))
    d1 = cp1 - np.take(pq, pick, axis=0)
    thr = dn.copy()
    np.minimum.at(thr, q[pick], np.sqrt(np.einsum("ij,ij->i", d1, d1)))
    return np.flatnonzero(lb <= thr[q] * (1 + 1e-9) + 1e-12)


def _closest_pairs(q, tris, pq, n_rows):
    """Each point's closest pair (ties: the first): the closest points ``cp``
    (pairs, 3) on the faces ``tris`` (pairs, 3, 3) of the points ``pq`` (pairs, 3)
    and their squared distances ``d2`` (pairs,); returns (qi (r',) the points with
    a pair, among ``n_rows``, firsts (r',) their pair, cp, d2)."""
    from trimesh.triangles import closest_point
    cp = closest_point(tris, pq)
    d2 = np.einsum("ij,ij->i", cp - pq, cp - pq)
    best = np.full(n_rows, np.inf)
    np.minimum.at(best, q, d2)
    hit = np.flatnonzero(d2 == best[q])
    firsts = np.full(n_rows, len(q), np.int64)
    np.minimum.at(firsts, q[hit], hit)                        # ties: the first candidate
    qi = np.flatnonzero(firsts < len(q))
    return qi, firsts[qi], cp, d2

@dataclass(frozen=True, eq=False)
class OntoScan:
    """Registered points moved onto the full-resolution scan (V points).

    Attributes
    ----------
    points : (V, 3) float
        The closest point of the scan's surface near each working-copy point
        (mm); the working-copy point itself where the scan is farther than the
        tolerance (``on_scan`` False) or the point is not valid.
    triangle : (V,) int64
        Face of the scan (-1: not valid or not on the scan).
    barycentric : (V, 3) float
        Coordinates of ``points`` in ``triangle`` (0 where -1).
    on_scan : (V,) bool
    distance : (V,) float
        Distance moved, mm (NaN where not valid).
    """

    points: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    on_scan: np.ndarray
    distance: np.ndarray


def onto_scan(points, valid, work_faces, work_triangle, scan_vertices, scan_faces, scan_to_work,
              tolerance_mm=1.0, k=6):
    """Move points on the working copy onto the full-resolution scan.

    Only the scan near the hit working triangles is searched: for each point
    the ``k`` nearest scan vertices among those whose cluster is a corner of a
    hit triangle (``scan_to_work``; :func:`_near_scan_vertices`), their faces
    (:func:`_candidate_pairs`), and the closest point on those triangles, skipping
    the faces whose distance bound rules them out (:func:`_face_lower_bounds`,
    :func:`_pairs_to_test`, :func:`_closest_pairs`). A point farther than
    ``tolerance_mm`` from the scan (a spike the cleanup flattened, a removed
    fragment, a hole bridged by the decimation) keeps its working-copy
    position.

    Parameters
    ----------
    points : (V, 3) float
        Registered points on the working copy, mm (scan frame).
    valid : (V,) bool
    work_faces : (m_w, 3) int
        The working copy's (cleaned) faces.
    work_triangle : (V,) int
        Hit working face per point (-1 where not valid).
    scan_vertices : (n, 3) float
        The full-resolution scan, mm (as read).
    scan_faces : (m, 3) int
        Indices in [0, n) (as the cleanup checked them; not checked again).
    scan_to_work : (n,) int
        Working (cleaned) vertex standing for each scan vertex, -1 if removed.
    tolerance_mm : float
    k : int

    Returns
    -------
    OntoScan
    """
    p = np.asarray(points, np.float64)
    valid = np.asarray(valid, bool) & (np.asarray(work_triangle) >= 0)
    V = len(p)
    out_p, tri = p.copy(), np.full(V, -1, np.int64)
    bary, dist = np.zeros((V, 3)), np.full(V, np.nan)
    on = np.zeros(V, bool)
    wf = np.asarray(work_faces, np.int64)
    sf = np.asarray(scan_faces, np.int64)
    s2w = np.asarray(scan_to_work, np.int64)
    sv = np.asarray(scan_vertices, np.float64)
    rows = np.flatnonzero(valid)
    if len(rows) == 0 or len(sf) == 0:
        return OntoScan(out_p, tri, bary, on, dist)
    near = _near_scan_vertices(p, rows, wf, np.asarray(work_triangle), s2w, sv, k)
    if near is None:
        return OntoScan(out_p, tri, bary, on, dist)
    dn, near = near
    q, cand = _candidate_pairs(near, sf, len(sv))
    tris = np.take(sv, np.take(sf, cand, axis=0), axis=0)
    pq = np.take(np.take(p, rows, axis=0), q, axis=0)
    keep = _pairs_to_test(q, _face_lower_bounds(tris, pq), tris, pq, dn)
    q, cand = q[keep], cand[keep]
    tris, pq = np.take(tris, keep, axis=0), np.take(pq, keep, axis=0)
    qi, firsts, cp, d2 = _closest_pairs(q, tris, pq, len(rows))
    d = np.sqrt(d2[firsts])
    r = rows[qi]
    dist[r] = d
    good = d <= tolerance_mm
    r, sel = r[good], firsts[good]
    on[r] = True
    tri[r] = cand[sel]
    ts = np.take(tris, sel, axis=0)
    from trimesh.triangles import points_to_barycentric
    bc = np.clip(points_to_barycentric(ts, np.take(cp, sel, axis=0)), 0.0, 1.0)
    bary[r] = bc / bc.sum(axis=1, keepdims=True)
    out_p[r] = np.einsum("ij,ijk->ik", bary[r], ts)          # exactly bary x corners
    return OntoScan(out_p, tri, bary, on, dist)
