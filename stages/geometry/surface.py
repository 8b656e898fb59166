"""Surface error of a reconstructed face against a true surface (DESIGN.md §4).

The figure for every reconstruction (fit, repair, generalisation, specificity):
each output vertex's distance to the true surface — point to triangle, as
scan-to-mesh benchmarks measure — as RMS and p95, on the whole face and on the
part the scan does not measure correctly; beside it the *reverse* figure,
points sampled uniformly on the true face and their distance to the output
surface, so that a shrunk or partial output cannot score well. Neither counts
a slide along the surface (which geometry cannot pin and a user cannot see);
the vertex-wise error ‖x_i − x_i^true‖ is returned beside them as a diagnostic.

All lengths in mm. Pure functions on arrays; inputs are never modified.
"""
import numpy as np

__all__ = ["point_to_surface", "sample_surface", "surface_error", "closest_on_triangles"]

_FLAT = 1e-12   # |ab x ac|^2 <= _FLAT * longest edge^4: a flat triangle (height <= 1e-6 edge)


def _check_mesh(vertices, faces):
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (m, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an (k, 3) integer array, got {f.shape} {f.dtype}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("faces index vertices out of range")
    rows = np.flatnonzero(np.isfinite(v[f]).all((1, 2))) if len(f) else np.zeros(0, np.int64)
    return v, f[rows].astype(np.int64), rows


def _dot(x, y):
    return np.einsum("...i,...i->...", x, y)


def closest_on_triangles(points, a, b, c, barycentric=False):
    """Closest point of each triangle (a, b, c) to its point (Ericson, *Real-Time
    Collision Detection* §5.1.5: Voronoi regions of the corners, edges and face): the
    one closest-point-on-triangle routine of mfm.

    A *flat* triangle — twice its area at most 1e-6 times its longest edge squared
    (``_FLAT``: height <= 1e-6 of the longest edge; coincident or collinear corners,
    as where registered vertices meet at a hole rim) — is taken as its three edge
    segments: there Ericson's region tests compare rounding noise and the face term
    divides by a zero area, so they may pick a wrong region or give inf - inf.

    Parameters
    ----------
    points, a, b, c : (..., 3) float
        Points and triangle corners (broadcast against each other), mm.
    barycentric : bool
        Also return the closest point's barycentric coordinates.

    Returns
    -------
    (..., 3) float64
        The closest point on each triangle (a flat triangle: the nearest point of
        its edge segments, at most 1e-6 of its longest edge from the exact one).
    (..., 3) float64, only with ``barycentric``
        Its coordinates (u, v, w) on (a, b, c): >= 0, rows sum to 1.
    """
    p = np.asarray(points, np.float64)
    a, b, c = (np.asarray(x, np.float64) for x in (a, b, c))
    ab, ac, ap, bp, cp = b - a, c - a, p - a, p - b, p - c
    shape = np.broadcast_shapes(p.shape, a.shape, b.shape, c.shape)[:-1]
    n = np.stack([ab[..., 1] * ac[..., 2] - ab[..., 2] * ac[..., 1],
                  ab[..., 2] * ac[..., 0] - ab[..., 0] * ac[..., 2],
                  ab[..., 0] * ac[..., 1] - ab[..., 1] * ac[..., 0]], -1)
    longest = np.maximum(np.maximum(_dot(ab, ab), _dot(ac, ac)), _dot(c - b, c - b))
    flat = np.broadcast_to(_dot(n, n) <= _FLAT * longest * longest, shape)
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    # flat triangles are done below (their values here are discarded: the errstate);
    # the others have every edge > 1e-6 of the longest and a positive area term, so
    # a non-finite value needs a point absurdly far (the fallback below, as before)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        v_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        den = np.where(flat, 0.0, 1.0 / np.where(flat, 1.0, va + vb + vc))
        v_in, w_in = vb * den, vc * den
        out = a + ab * v_in[..., None] + ac * w_in[..., None]
        bary = (np.stack(np.broadcast_arrays(1.0 - v_in - w_in, v_in, w_in), -1)
                if barycentric else None)
        # regions in Ericson's order: the first that holds wins (assigned last to first)
        regions = (
            (d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (vc <= 0) & (d1 >= 0) & (d3 <= 0),
            (d6 >= 0) & (d5 <= d6), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
            (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0))
        points_of = (lambda: a, lambda: b, lambda: a + ab * v_ab[..., None], lambda: c,
                     lambda: a + ac * w_ac[..., None], lambda: b + (c - b) * w_bc[..., None])
        one, zero = np.ones(shape), np.zeros(shape)
        bary_of = (lambda: (one, zero, zero), lambda: (zero, one, zero),
                   lambda: (1.0 - v_ab, v_ab, zero), lambda: (zero, zero, one),
                   lambda: (1.0 - w_ac, zero, w_ac), lambda: (zero, 1.0 - w_bc, w_bc))
        out = np.broadcast_to(out, shape + (3,)).copy()
        if barycentric:
            bary = np.broadcast_to(bary, shape + (3,)).copy()
        for hold, at, coords in zip(regions[::-1], points_of[::-1], bary_of[::-1]):
            hold = np.broadcast_to(hold, shape) & ~flat
            if hold.any():
                out[hold] = np.broadcast_to(at(), shape + (3,))[hold]
                if barycentric:
                    bary[hold] = np.stack(np.broadcast_arrays(*coords()), -1)[hold]
    bad = flat | ~np.isfinite(out).all(-1)
    if bad.any():       # flat triangle: the nearest of its corners and edge segments
        pb, ab_, bb, cb = (np.broadcast_to(x, shape + (3,))[bad] for x in (p, a, b, c))
        cands, ts = [], []
        for u, w in ((ab_, bb), (bb, cb), (cb, ab_)):
            e = w - u
            t = np.clip(_dot(pb - u, e) / np.maximum(_dot(e, e), 1e-300), 0.0, 1.0)
            cands.append(u + e * t[..., None])
            ts.append(t)
        cands = np.stack(cands, 1)
        i = np.linalg.norm(cands - pb[:, None], axis=2).argmin(1)
        out[bad] = cands[np.arange(len(i)), i]
        if barycentric:
            t = np.stack(ts, 1)[np.arange(len(i)), i]
            fb = np.zeros((len(i), 3))
            rows = np.arange(len(i))
            fb[rows, i] = 1.0 - t                  # edge i runs from corner i to i + 1
            fb[rows, (i + 1) % 3] += t
            bary[bad] = fb
    return (out, bary) if barycentric else out


def point_to_surface(points, vertices, faces):
    """Exact distance of each point to a triangle mesh (closest point on any triangle).

    libigl's AABB tree (``igl.point_mesh_squared_distance``): the exact
    point-to-triangle distance (vertex, edge and interior regions, as
    :func:`closest_on_triangles`), ~15x faster than k-d trees over triangle
    centroids on a 6,706-vertex face.

    Parameters
    ----------
    points : (n, 3) float
        Query points, mm.
    vertices : (m, 3) float
        Mesh vertices, mm (triangles with a non-finite corner are ignored).
    faces : (k, 3) int

    Returns
    -------
    (n,) float64
        Distances, mm (``inf`` for every point when the mesh has no triangle;
        ``nan`` for a non-finite point).
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {p.shape}")
    v, f, _ = _check_mesh(vertices, faces)
    out = np.full(len(p), np.nan)
    good = np.flatnonzero(np.isfinite(p).all(1))
    if len(f) == 0:
        out[good] = np.inf
        return out
    if len(good) == 0:
        return out
    import igl          # libigl (imported here: commands that never measure surfaces skip it)

    vv = np.where(np.isfinite(v), v, 0.0)        # non-finite corners: no triangle uses them
    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(p[good]), vv, f)
    best = np.sqrt(np.maximum(np.asarray(d2, np.float64).reshape(-1), 0.0))
    out[good] = best
    return out


def sample_surface(vertices, faces, n, seed=0):
    """Points drawn uniformly (by area) on a triangle mesh.

    Parameters
    ----------
    vertices : (m, 3) float
        Mesh vertices, mm (triangles with a non-finite corner are ignored).
    faces : (k, 3) int
    n : int
        Number of points.
    seed : int
        Seed of ``numpy.random.default_rng``: the same arguments give the same points.

    Returns
    -------
    points : (n, 3) float64
    triangle : (n,) int64
        Row of ``faces`` each point lies on.
    """
    v, f, rows = _check_mesh(vertices, faces)
    n = int(n)
    if n <= 0 or len(f) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    rng = np.random.default_rng(int(seed))
    t = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1.0
    r1[flip], r2[flip] = 1.0 - r1[flip], 1.0 - r2[flip]
    pts = a[t] + r1[:, None] * (b[t] - a[t]) + r2[:, None] * (c[t] - a[t])
    return pts, rows[t]


def _stats(d, prefix=""):
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return {f"{prefix}rms_mm": None, f"{prefix}p95_mm": None, f"{prefix}median_mm": None}
    return {f"{prefix}rms_mm": float(np.sqrt(np.mean(d ** 2))),
            f"{prefix}p95_mm": float(np.percentile(d, 95)),
            f"{prefix}median_mm": float(np.median(d))}


def surface_error(output_vertices, output_faces, true_vertices, true_faces, mask=None, *,
                  n_face=None, true_reference=None, n_samples=20000, seed=0, reverse=True):
    """Surface error of an output face against the true surface (DESIGN.md §4).

    Parameters
    ----------
    output_vertices : (V, 3) float
        The reconstruction (reference topology, the truth's frame), mm;
        non-finite rows are left out.
    output_faces : (F, 3) int
        Its triangles (the reference's).
    true_vertices : (N, 3) float
        The true surface, mm; its first V vertices are the reference vertices
        when ``mask`` or ``n_face`` are used (synthetic truth: the posed ICT
        vertices [0, 11248); a registered face: its own V vertices).
    true_faces : (T, 3) int
    mask : (V,) bool, optional
        The part the scan does not measure correctly (missing or corrupted):
        the ``missing_*`` figures are over these output vertices, and the
        reverse one over the true triangles with all corners in it.
    n_face : int, optional
        The true *face*: the true triangles whose corners are all < ``n_face``
        (6706 for the synthetic truth). Default: every true triangle.
    true_reference : (V, 3) float, optional
        True places of the reference vertices, for the vertex-wise diagnostic.
    n_samples : int
        Points sampled on the true face for the reverse figure.
    seed : int
        Seed of those samples.
    reverse : bool
        Compute the reverse figures (False: leave them out, faster).

    Returns
    -------
    dict
        ``rms_mm``, ``p95_mm``, ``median_mm`` (output vertex → true surface,
        whole face); ``missing_rms_mm``, ``missing_p95_mm``,
        ``missing_median_mm`` (on ``mask``); ``reverse_rms_mm``,
        ``reverse_p95_mm``, ``reverse_median_mm`` (true face → output surface)
        and ``reverse_missing_*`` (true face over ``mask``); ``vertex_rms_mm``,
        ``vertex_mean_mm``, ``vertex_median_mm`` (‖x_i − x_i^true‖, with
        ``true_reference``); ``n_vertices``, ``n_missing`` (counts of finite
        output vertices). Figures that have no data are ``None``.
    """
    out_v = np.asarray(output_vertices, np.float64)
    tv, tf, _ = _check_mesh(true_vertices, true_faces)
    V = len(out_v)
    fin = np.isfinite(out_v).all(1)
    res = {"n_vertices": int(fin.sum())}
    d = point_to_surface(out_v, tv, tf)
    res.update(_stats(d))
    m = None
    if mask is not None:
        m = np.asarray(mask, bool).reshape(-1)
        if m.shape != (V,):
            raise ValueError(f"mask must have shape ({V},), got {m.shape}")
        res["n_missing"] = int((m & fin).sum())
        res.update(_stats(d[m], "missing_"))
    face_tri = tf if n_face is None else tf[(tf < int(n_face)).all(1)]
    for name, tri in (("reverse_", face_tri),
                      ("reverse_missing_", None if m is None else
                       face_tri[(face_tri < V).all(1) & m[np.minimum(face_tri, V - 1)].all(1)])):
        if tri is None or not reverse:
            continue
        pts, _ = sample_surface(tv, tri, n_samples, seed)
        res.update(_stats(point_to_surface(pts, out_v, output_faces) if len(pts) else
                          np.zeros(0), name))
    if true_reference is not None:
        tr = np.asarray(true_reference, np.float64)
        if tr.shape != out_v.shape:
            raise ValueError(f"true_reference must have shape {out_v.shape}, got {tr.shape}")
        e = np.linalg.norm(out_v - tr, axis=1)
        e = e[np.isfinite(e)]
        res.update(vertex_rms_mm=float(np.sqrt(np.mean(e ** 2))) if len(e) else None,
                   vertex_mean_mm=float(e.mean()) if len(e) else None,
                   vertex_median_mm=float(np.median(e)) if len(e) else None)
    return res


def surface_points(vertices, faces, triangles, barycentric):
    """Points on a mesh surface from triangle ids and barycentric coordinates.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    triangles : (n, ) int
        Triangle of each point.
    barycentric : (n, 3) float
        Its barycentric coordinates (rows sum to 1).

    Returns
    -------
    points : (n, 3) float
        ``Σ_k barycentric[:, k] · vertices[faces[triangles, k]]``.
    """
    corners = np.asarray(vertices, np.float64)[np.asarray(faces)[np.asarray(triangles)]]
    return np.einsum("nk,nkd->nd", np.asarray(barycentric, np.float64), corners)


def closest_surface_points(vertices, faces, points):
    """Closest points of a triangle mesh, as triangle + barycentric coordinates.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    points : (n, 3) float
        Query points (finite).

    Returns
    -------
    triangles : (n, ) int
        Index into ``faces`` of the closest triangle.
    barycentric : (n, 3) float
        Coordinates of the closest point in it (>= 0, rows sum to 1).
    distance : (n, ) float
        Distance from each query point to the surface.
    """
    import trimesh   # lazy: heavy, and only the template's preparation and calibration use it

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces), process=False)
    closest, distance, tri = trimesh.proximity.closest_point(mesh, np.asarray(points, np.float64))
    corners = mesh.triangles[tri]
    with np.errstate(divide="ignore", invalid="ignore"):
        bary = trimesh.triangles.points_to_barycentric(corners, closest)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    bad = ~np.isfinite(bary).all(axis=1)     # a degenerate (collapsed) triangle:
    if bad.any():                            # its corner nearest to the point
        near = np.linalg.norm(corners[bad] - closest[bad, None], axis=2).argmin(axis=1)
        bary[bad] = np.eye(3)[near]
    return tri.astype(np.int64), bary, distance
