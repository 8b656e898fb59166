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

from stages.mesh import _cross
from stages.nearest import KDTree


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


def _dims(lo, hi, h):
    return ((hi - lo) * (1.0 / h)).astype(np.int64) + 1


def _cell_keys(points, lo, dims, h):
    """Grid cell key (n,) int64 of each point (inside the box from ``lo``) for
    cells of side ``h``, and the points in cell units (n, 3)."""
    t = (points - lo) * (1.0 / h)
    ijk = t.astype(np.int64)                                  # >= 0: truncation is floor
    return (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2], t, ijk


def _label(key, n_cells):
    """Occupied cells: (label (n,) in [0, k), k) with labels in key order."""
    if n_cells <= _DENSE_CELLS:                               # linear: no sort
        occupied = np.zeros(n_cells, bool)
        occupied[key] = True
        cells = np.flatnonzero(occupied)
        lut = np.empty(n_cells, np.int32)
        lut[cells] = np.arange(len(cells))
        return lut[key], len(cells)
    cells, label = np.unique(key, return_inverse=True)
    return label.ravel(), len(cells)


def _n_cells(points, lo, hi, h):
    dims = _dims(lo, hi, h)
    return _label(_cell_keys(points, lo, dims, h)[0], int(np.prod(dims)))[1]


def _manifold_edges(faces, area):
    """Faces (m,3) without duplicates and with at most two faces per edge: of
    the faces sharing an edge, the two largest (by ``area``) are kept (vectorised; clustering
    folds thin parts into fins)."""
    fs = np.sort(faces, axis=1)
    n = np.int64(max(int(faces.max()) + 1, 1))
    tkey = (fs[:, 0] * n + fs[:, 1]) * n + fs[:, 2]
    o = np.argsort(tkey)
    ts = tkey[o]
    keep = np.zeros(len(faces), bool)
    keep[o[np.r_[True, ts[1:] != ts[:-1]]]] = True
    for _ in range(3):
        idx = np.flatnonzero(keep)
        f = faces[idx]
        a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
        key = np.minimum(a, b) * n + np.maximum(a, b)
        o = np.argsort(key)
        ks = key[o]
        start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
        count = np.diff(np.r_[start, len(ks)])
        if not (count > 2).any():
            break
        e = np.repeat(count > 2, count)                     # entries of crowded edges
        face = idx[o[e] // 3]
        grp = np.repeat(np.arange(len(count)), count)[e]
        oo = np.lexsort((-area[face], grp))                 # per edge, largest first
        g = grp[oo]
        first = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])
        rank = np.arange(len(g)) - np.repeat(first, np.diff(np.r_[first, len(g)]))
        keep[face[oo[rank >= 2]]] = False
    return faces[keep]


def cluster_decimate(vertices, faces, max_vertices):
    """Decimate a mesh by vertex clustering to at most ``max_vertices`` vertices.

    The cell side is estimated on a subsample of the vertices (occupied cells
    scale as 1 / side^2 on a surface) and grown until at most ``max_vertices``
    cells are occupied (cells labelled through a dense table, no sort, for
    grids up to 2^24 cells). Each cell's representative is its vertex nearest
    the cell's centre (ties: the lowest index); only vertices used by a face are
    clustered. Faces are renamed to the representatives; collapsed, zero-area
    and duplicate faces are dropped and, where more than two faces share an edge, the two
    largest kept.

    Parameters
    ----------
    vertices : (n, 3) float
        Scan vertices, mm.
    faces : (m, 3) int
        Triangles (m > 0).
    max_vertices : int
        Vertex budget (> 0).

    Returns
    -------
    WorkingCopy
        ``cluster`` is -1 for scan vertices used by no face.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0 or max_vertices < 1:
        raise ValueError("cluster_decimate needs faces and max_vertices >= 1")
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    all_used = bool(used.all())
    uid = np.arange(len(v)) if all_used else np.flatnonzero(used)
    vu = v if all_used else v[uid]
    lo = np.array([vu[:, k].min() for k in range(3)])         # columns: faster than axis=0
    hi = np.array([vu[:, k].max() for k in range(3)])
    ext = float((hi - lo).max())
    fsub = f[::max(1, len(f) // 20_000)]                      # area from a face subsample
    c = _cross(v[fsub[:, 1]] - v[fsub[:, 0]], v[fsub[:, 2]] - v[fsub[:, 0]])
    area = 0.5 * float(np.sqrt(np.einsum("ij,ij->i", c, c)).sum()) * len(f) / len(fsub)
    # a surface crosses ~1.3 area / side^2 cells
    h = max(np.sqrt(1.3 * max(area, 1e-12) / max_vertices), ext * 1e-6, 1e-9)
    step = len(vu) // (4 * max_vertices)
    if step >= 2:                                    # side from a subsample: cheap
        sub = vu[::step]
        for _ in range(4):
            c = _n_cells(sub, lo, hi, h)
            if c <= 0.8 * max_vertices:              # a subsample misses ~15% of the cells
                break
            h *= np.sqrt(c / (0.8 * max_vertices)) * 1.01
    for _ in range(50):
        dims = _dims(lo, hi, h)
        key, t, ijk = _cell_keys(vu, lo, dims, h)
        group, k = _label(key, int(np.prod(dims)))
        if k <= max_vertices:
            break
        h *= max(np.sqrt(k / max_vertices), 1.0) * 1.02
    # representative: the vertex nearest its cell's centre (ties: the lowest index)
    t -= ijk
    t -= 0.5
    d2 = np.einsum("ij,ij->i", t, t)
    best = np.full(k, np.inf)
    np.minimum.at(best, group, d2)
    cand = np.flatnonzero(d2 == best[group])
    first = np.full(k, len(uid), np.int64)
    np.minimum.at(first, group[cand], cand)
    rep = uid[first]                                  # scan vertex per working vertex
    cluster = np.full(len(v), -1, np.int64)
    cluster[uid] = group
    fc = cluster[f]
    fc = fc[(fc[:, 0] != fc[:, 1]) & (fc[:, 1] != fc[:, 2]) & (fc[:, 0] != fc[:, 2])]
    w = v[rep]
    c = _cross(w[fc[:, 1]] - w[fc[:, 0]], w[fc[:, 2]] - w[fc[:, 0]])
    area_w = np.einsum("ij,ij->i", c, c)                     # squared: only compared
    fc = _manifold_edges(fc[area_w > 0], area_w[area_w > 0])
    used_w = np.zeros(len(rep) + 1, bool)                   # [-1]: unused scan vertex
    used_w[fc.ravel()] = True
    remap = np.cumsum(used_w[:-1]) - 1
    remap = np.r_[np.where(used_w[:-1], remap, -1), -1]
    return WorkingCopy(vertices=w[used_w[:-1]], faces=remap[fc], vertex_ids=rep[used_w[:-1]],
                       cluster=remap[cluster], cell_mm=float(h))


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
    the ``k`` nearest scan vertices among those whose cell is a corner of a hit
    triangle (``scan_to_work``), their faces, and the closest point on those
    triangles. A point farther than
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
    n_work = int(max(wf.max(), s2w.max())) + 1
    mark = np.zeros(n_work + 1, bool)                         # [-1] stays False
    mark[wf[np.asarray(work_triangle)[rows]].ravel()] = True
    cv = np.flatnonzero(mark[s2w])                # scan vertices of the hit triangles' cells
    if len(cv) == 0:
        return OntoScan(out_p, tri, bary, on, dist)
    kk = min(k, len(cv))
    _, near = KDTree(sv[cv]).query(p[rows], k=kk)
    near = cv[near.reshape(len(rows), kk)]                    # scan vertex ids
    # the scan faces of those vertices, as (query, face) candidate pairs
    nv = np.unique(near)
    is_near = np.zeros(len(sv), bool)
    is_near[nv] = True
    fsel = np.flatnonzero(is_near[sf[:, 0]] | is_near[sf[:, 1]] | is_near[sf[:, 2]])
    slot = np.full(len(sv), -1, np.int64)
    slot[nv] = np.arange(len(nv))
    pv = slot[sf[fsel]].ravel()                               # (3 x faces) near slot or -1
    pf = np.repeat(fsel, 3)[pv >= 0]
    pv = pv[pv >= 0]
    o = np.argsort(pv, kind="stable")
    offset = np.r_[0, np.cumsum(np.bincount(pv, minlength=len(nv)))]
    face_of = pf[o]                                           # CSR: near slot -> scan faces
    ns = slot[near].ravel()
    cnt = offset[ns + 1] - offset[ns]
    q = np.repeat(np.repeat(np.arange(len(rows)), kk), cnt)
    before = np.cumsum(cnt) - cnt
    pos = np.arange(int(cnt.sum())) - np.repeat(before, cnt)
    cand = face_of[np.repeat(offset[ns], cnt) + pos]          # scan face ids
    from trimesh.triangles import closest_point, points_to_barycentric
    tris = sv[sf[cand]]
    pq = p[rows][q]
    cp = closest_point(tris, pq)
    d2 = np.einsum("ij,ij->i", cp - pq, cp - pq)
    best = np.full(len(rows), np.inf)
    np.minimum.at(best, q, d2)
    hit = np.flatnonzero(d2 == best[q])
    firsts = np.full(len(rows), len(q), np.int64)
    np.minimum.at(firsts, q[hit], hit)                        # ties: the first candidate
    qi = np.flatnonzero(firsts < len(q))
    firsts = firsts[qi]
    d = np.sqrt(d2[firsts])
    r = rows[qi]
    dist[r] = d
    good = d <= tolerance_mm
    r, sel = r[good], firsts[good]
    on[r] = True
    tri[r] = cand[sel]
    bc = np.clip(points_to_barycentric(tris[sel], cp[sel]), 0.0, 1.0)
    bary[r] = bc / bc.sum(axis=1, keepdims=True)
    out_p[r] = np.einsum("ij,ijk->ik", bary[r], tris[sel])   # exactly bary x corners
    return OntoScan(out_p, tri, bary, on, dist)
