"""Scanner defects applied to a :class:`~data_synth.scanner.RangeScan`.

Every function takes a ``numpy.random.Generator`` and returns what it did as
plain numbers (for the defect record); none mutates its inputs.

Vertex kinds in a synthetic scan: ``SURFACE`` (a real, possibly noisy, hit),
``SPIKE`` (a hit pushed far along its ray), ``FRAGMENT`` (a floating patch
that is not part of the face).
"""
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

SURFACE, SPIKE, FRAGMENT, CORRUPT = 0, 1, 2, 3

# dark areas (scanner drop-outs) as landmark neighbourhoods on the ICT surface:
# name -> (landmark ids spanning the area, base radius mm)
DARK_AREAS = {
    "eye_right": (range(36, 42), 11.0),
    "eye_left": (range(42, 48), 11.0),
    "brow_right": (range(17, 22), 6.0),
    "brow_left": (range(22, 27), 6.0),
    "nostril_right": ((31, 32), 4.5),
    "nostril_left": ((34, 35), 4.5),
}


def _vertex_normals(v, f):
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


@lru_cache(maxsize=None)
def dark_area_distance():
    """Distance (mm) of every ICT vertex to each dark area, on the mean neutral face.

    Eyes: distance to the centre of the eye's six landmarks. Brows: distance
    to the brow's landmark polyline, lowered 2 mm. Nostrils: distance to the
    segment between the alar and nostril landmarks, only on downward-facing
    surface (elsewhere infinite).

    Returns
    -------
    dict name -> (11248,) float64
    """
    from .face import load_ict

    ict = load_ict()
    x, lm = ict["neutral"], ict["landmarks"]
    normals = _vertex_normals(x, ict["faces"])
    out = {}
    for name, (ids, _) in DARK_AREAS.items():
        p = x[lm[list(ids)]]
        if name.startswith("eye"):
            d = np.linalg.norm(x - p.mean(0), axis=1)
        else:
            if name.startswith("brow"):
                p = p - [0.0, 2.0, 0.0]
            seg = np.linspace(0, 1, 12)
            pts = np.concatenate([a + seg[:, None] * (b - a) for a, b in zip(p[:-1], p[1:])])
            d, _ = cKDTree(pts).query(x)
            if name.startswith("nostril"):
                d = np.where(normals[:, 1] < -0.2, d, np.inf)
        d.setflags(write=False)
        out[name] = d
    return out


def hit_field(scan, field, faces):
    """Interpolate a per-source-vertex ``field`` (V,) at the scan's hits: (n,)."""
    return np.einsum("ij,ij->i", scan.barycentric, field[faces[scan.triangle]])


def dark_dropouts(scan, faces, prob, rng, radius_range=(0.7, 1.15)):
    """Pick dark areas (each with its probability) and mark their hits removed.

    Parameters
    ----------
    scan : RangeScan
    faces : (F, 3) int
        The source (ICT) triangles the scan's ``triangle`` ids refer to.
    prob : dict name -> float
        Probability that each area of :data:`DARK_AREAS` drops out.
    rng : numpy.random.Generator

    Returns
    -------
    remove : (n,) bool
    record : list of dict (area, radius mm, removed hits)
    """
    dist = dark_area_distance()
    remove = np.zeros(len(scan.points), bool)
    record = []
    for name, (_, base) in DARK_AREAS.items():
        p, r = rng.random(), rng.uniform(*radius_range) * base
        if p >= prob.get(name.split("_")[0], 0.0):
            continue
        hit = hit_field(scan, dist[name], faces) < r
        record.append(dict(kind="dropout", area=name, radius_mm=round(float(r), 2),
                           removed=int((hit & ~remove).sum())))
        remove |= hit
    return remove, record


def hole_blobs(points, candidates, n_holes, rng, radius_range=(4.0, 12.0)):
    """Irregular holes: each the union of 3 balls around a random candidate hit.

    Parameters
    ----------
    points : (n, 3) float
    candidates : (k,) int
        Hit indices where a hole may be centred (e.g. hits on the face).
    n_holes : int
    rng : numpy.random.Generator
    radius_range : (2,) float, mm

    Returns
    -------
    remove : (n,) bool
    record : list of dict (centre (3,), radius mm, removed hits)
    """
    remove = np.zeros(len(points), bool)
    record = []
    if len(candidates) == 0:
        return remove, record
    tree = cKDTree(points)
    for _ in range(n_holes):
        c = points[candidates[rng.integers(len(candidates))]]
        r = rng.uniform(*radius_range)
        hit = np.zeros(len(points), bool)
        for k in range(3):
            cc = c + (rng.uniform(-0.5, 0.5, 3) * r if k else 0.0)
            rr = r * (1.0 if k == 0 else rng.uniform(0.5, 0.9))
            hit[tree.query_ball_point(cc, rr)] = True
        record.append(dict(kind="hole", centre=[round(float(v), 3) for v in c],
                           radius_mm=round(float(r), 2), removed=int((hit & ~remove).sum())))
        remove |= hit
    return remove, record


def occlusion(points, face_hits, already, fraction, rng):
    """Remove a straight-edged part of the face (hair, hand, scanner shadow).

    Removes the face hits (not yet removed) beyond a random line in the image
    plane (x, y), until ``fraction`` of all face hits is gone; hits off the
    face (head, neck) stay.

    Parameters
    ----------
    points : (n, 3) float
    face_hits : (n,) bool
        Hits on the reference face area.
    already : (n,) bool
        Hits removed by other defects.
    fraction : float
        Wanted fraction of the face hits missing in total.

    Returns
    -------
    remove : (n,) bool
    record : dict (direction (2,), removed hits)
    """
    remove = np.zeros(len(points), bool)
    need = int(fraction * face_hits.sum()) - int((face_hits & already).sum())
    a = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(a), np.sin(a)])
    rec = dict(kind="occlusion", direction=[round(float(v), 4) for v in direction],
               removed=0)
    live = np.flatnonzero(face_hits & ~already)
    if need <= 0 or len(live) == 0:
        return remove, rec
    proj = points[live, :2] @ direction
    order = np.argsort(-proj, kind="stable")[:need]
    remove[live[order]] = True
    rec["removed"] = int(remove.sum())
    return remove, rec


def spikes(n_points, fraction, length_range, rng, exclude=None):
    """Pick spike vertices and their displacement along the ray.

    Returns
    -------
    index : (k,) int
        Spiked vertices (sorted).
    offset : (k,) float
        Signed displacement along the ray, mm (|offset| in ``length_range``).
    """
    pool = np.arange(n_points) if exclude is None else np.flatnonzero(~exclude)
    k = int(round(fraction * len(pool)))
    index = np.sort(rng.choice(pool, size=min(k, len(pool)), replace=False))
    offset = rng.uniform(*length_range, size=len(index)) * rng.choice([-1.0, 1.0], len(index))
    return index, offset


def fragments(points, n_fragments, spacing, rng, size_range=(4, 10),
              distance_range=(20.0, 70.0)):
    """Small floating patches near, but at least ``distance_range[0]`` mm away from, the scan.

    Each is a bumpy k x k grid patch (two triangles per cell) facing +z,
    placed beside the scan's silhouette in the image plane.

    Parameters
    ----------
    points : (n, 3) float
        The scan's surface points (the fragments keep clear of them).
    n_fragments : int
    spacing : float
        Grid spacing of the patches, mm.

    Returns
    -------
    vertices : (p, 3) float
    faces : (q, 3) int
        Indices into ``vertices``.
    record : list of dict (centre, vertices, distance to the scan mm)
    """
    tree = cKDTree(points)
    centre = points.mean(0)
    xy = points[:, :2] - centre[:2]
    verts, tris, record = [], [], []
    base = 0
    for _ in range(n_fragments):
        k = int(rng.integers(size_range[0], size_range[1] + 1))
        a = rng.uniform(0, 2 * np.pi)
        u = np.array([np.cos(a), np.sin(a)])
        reach = (xy @ u).max()
        gap = rng.uniform(*distance_range)
        c = np.empty(3)
        c[:2] = centre[:2] + u * (reach + gap)
        c[2] = rng.uniform(points[:, 2].min(), points[:, 2].max())
        g = (np.arange(k) - (k - 1) / 2) * spacing
        gx, gy = np.meshgrid(g, g)
        bump = rng.normal(0, spacing * 0.6, (k, k))
        p = np.stack([gx, gy, bump], -1).reshape(-1, 3) + c
        d, _ = tree.query(p)
        while d.min() < distance_range[0]:          # keep clear of the face
            p[:, :2] += u * distance_range[0]
            d, _ = tree.query(p)
        ij = np.arange(k * k).reshape(k, k)
        a0, b0, c0, d0 = ij[:-1, :-1].ravel(), ij[:-1, 1:].ravel(), ij[1:, :-1].ravel(), ij[1:, 1:].ravel()
        t = np.concatenate([np.stack([a0, b0, d0], 1), np.stack([a0, d0, c0], 1)]) + base
        verts.append(p)
        tris.append(t)
        base += len(p)
        record.append(dict(kind="fragment", centre=[round(float(v), 3) for v in p.mean(0)],
                           vertices=int(len(p)), distance_mm=round(float(d.min()), 2)))
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), record
    return np.concatenate(verts), np.concatenate(tris).astype(np.int64), record


def surface_distance(query, vertices, faces, k=32):
    """Approximate point-to-surface distance (exact when the closest triangle
    is among the ``k`` with nearest centroids).

    Parameters
    ----------
    query : (q, 3) float
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    (q,) float64, mm (inf when the mesh has no faces)
    """
    import trimesh

    query = np.asarray(query, np.float64)
    if len(faces) == 0:
        return np.full(len(query), np.inf)
    tri = vertices[faces]
    k = min(k, len(faces))
    _, idx = cKDTree(tri.mean(1)).query(query, k=k)
    idx = idx.reshape(len(query), k)
    cand = tri[idx.ravel()]
    cp = trimesh.triangles.closest_point(cand, np.repeat(query, k, axis=0))
    d = np.linalg.norm(cp - np.repeat(query, k, axis=0), axis=1).reshape(len(query), k)
    return d.min(1)


def within_distance(query, vertices, faces, radius, k=16):
    """Which query points have mesh surface within ``radius`` (exact test, fast).

    A point whose nearest mesh vertex is within ``radius`` is inside; one whose
    nearest vertex is farther than ``radius`` plus the longest edge is outside;
    only the points in between get the exact point-to-triangle distance.

    Parameters
    ----------
    query : (q, 3) float
    vertices : (n, 3) float
    faces : (m, 3) int
    radius : float, mm

    Returns
    -------
    (q,) bool
    """
    query = np.asarray(query, np.float64)
    out = np.zeros(len(query), bool)
    if len(faces) == 0:
        return out
    used = np.bincount(faces.ravel(), minlength=len(vertices)) > 0
    dv, _ = cKDTree(vertices[used]).query(query)
    tri = vertices[faces]
    edge = np.sqrt(max(((tri[:, a] - tri[:, b]) ** 2).sum(1).max()
                       for a, b in ((0, 1), (1, 2), (2, 0))))
    out[dv <= radius] = True
    amb = np.flatnonzero((dv > radius) & (dv <= radius + edge))
    if len(amb):
        out[amb] = surface_distance(query[amb], vertices, faces, k=k) <= radius
    return out


CUT_REGIONS = ("partial", "half", "lower", "upper")


def region_cut(region, neutral, landmarks, rng, keep_range=(0.20, 0.30), n_ref=6706,
               visible=None):
    """Which ICT vertices a defect profile takes away, in the neutral frame.

    ``partial``: everything outside a disc around a random visible face point
    (a reference vertex within 45 mm of the nose tip) whose radius keeps a
    fraction drawn from ``keep_range`` of the reference vertices, counting
    the visible ones only — head and neck outside the disc go too; ``half``: the left or right of the midline
    (the x of the nose bridge and tip landmarks 27-30), head included;
    ``lower``: everything below the nose base (landmark 33) less 4 mm — mouth,
    chin, neck; ``upper``: everything above the lower eyelids (landmarks 40,
    41, 46, 47) less 4 mm — eyes, brows, forehead, scalp.

    Parameters
    ----------
    region : {'partial', 'half', 'lower', 'upper'}
    neutral : (N, 3) float
        This scan's face/head/neck in the neutral frame (mm, +y up, +z out of the face).
    landmarks : (68,) int
        Landmark vertex ids.
    rng : numpy.random.Generator
    keep_range : (2,) float
        ``partial``: fraction of the reference vertices kept.
    n_ref : int
        Number of reference (face) vertices, ICT vertices [0, n_ref).
    visible : (n_ref,) bool, optional
        Reference vertices the scanner sees (default all).

    Returns
    -------
    removed : (N,) bool
    record : dict
    """
    x = np.asarray(neutral, np.float64)
    lm = x[np.asarray(landmarks)]
    rec = dict(kind="cut", region=region)
    if region == "partial":
        ref = x[:n_ref]
        vis = np.ones(n_ref, bool) if visible is None else np.asarray(visible, bool)
        near = np.flatnonzero(vis & (np.linalg.norm(ref - lm[30], axis=1) < 45.0))
        c = ref[near[rng.integers(len(near))]]
        keep = rng.uniform(*keep_range)
        d_vis = np.sort(np.linalg.norm(ref[vis] - c, axis=1))
        radius = float(d_vis[min(int(round(keep * n_ref)), len(d_vis)) - 1])
        removed = np.linalg.norm(x - c, axis=1) > radius
        rec.update(centre=[round(float(v), 3) for v in c], radius_mm=round(radius, 2),
                   keep=round(float(keep), 4))
    elif region == "half":
        side = 1.0 if rng.random() < 0.5 else -1.0
        mid = float(lm[27:31, 0].mean())
        removed = side * (x[:, 0] - mid) > 0
        rec.update(side="left" if side > 0 else "right", midline_x_mm=round(mid, 3))
    elif region == "lower":
        y = float(lm[33, 1] - 4.0)
        removed = x[:, 1] < y
        rec.update(below_y_mm=round(y, 3))
    elif region == "upper":
        y = float(lm[[40, 41, 46, 47], 1].min() - 4.0)
        removed = x[:, 1] > y
        rec.update(above_y_mm=round(y, 3))
    else:
        raise ValueError(f"unknown cut region {region!r} (use one of {', '.join(CUT_REGIONS)})")
    rec["removed_reference"] = round(float(removed[:n_ref].mean()), 4)
    return removed, rec


def clean_blobs(reference, fraction, rng, radius_range=(10.0, 20.0)):
    """Reference vertices left error-free by ``corrupt``: random discs until
    ``fraction`` of them are inside one.

    Parameters
    ----------
    reference : (V, 3) float
        Reference vertices (any frame, mm).
    fraction : float
    rng : numpy.random.Generator
    radius_range : (2,) float, mm

    Returns
    -------
    clean : (V,) bool
    """
    ref = np.asarray(reference, np.float64)
    clean = np.zeros(len(ref), bool)
    while clean.mean() < fraction:
        c = ref[rng.integers(len(ref))]
        clean |= np.linalg.norm(ref - c, axis=1) < rng.uniform(*radius_range)
    return clean


def smooth_bumps(points, centres, rng, height=8.0, sigma_range=(12.0, 25.0)):
    """A smooth field of Gaussian bumps, |value| < ``height`` mm.

    Each bump has amplitude ±U(height/2, height) and width σ ~ U(sigma_range);
    their sum is bounded softly, f = height · tanh(Σ / height) (smooth, peaks
    near ``height``; on a face with 20-30 bumps the median |f| is ~3.5 mm).

    Parameters
    ----------
    points : (n, 3) float
    centres : (k, 3) float
        Bump centres.
    rng : numpy.random.Generator
    height : float
        Bound of |displacement|, mm.
    sigma_range : (2,) float
        Bump widths, mm.

    Returns
    -------
    (n,) float64, mm
    """
    p = np.asarray(points, np.float64)
    c = np.asarray(centres, np.float64)
    amp = rng.uniform(height / 2, height, len(c)) * rng.choice([-1.0, 1.0], len(c))
    sig = rng.uniform(*sigma_range, len(c))
    d2 = ((p[:, None, :] - c[None]) ** 2).sum(-1)
    field = (amp * np.exp(-0.5 * d2 / sig ** 2)).sum(1)
    return height * np.tanh(field / height)
