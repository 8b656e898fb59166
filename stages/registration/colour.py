"""The colour stage: the scan's own colour at every registered vertex (DESIGN.md §2.8).

Runs after resample, on its map-back: reference vertex i lies in scan triangle t_i
at barycentric (b_1, b_2, b_3). Per-vertex colours: c_i = Σ_j b_j c(t_i, j);
textures: uv_i = Σ_j b_j uv(t_i, j), then a bilinear texel (edge-clamped). Only
valid registered vertices are coloured; holes stay invalid, colour is never
invented.

The resample triangle indexes the *cleaned* scan; cleanup's ``kept_vertex_ids``
maps each cleaned vertex to the scan file's vertex. Cleanup merges duplicate
vertices, and a textured mesh has duplicates on purpose: the two sides of a UV
seam. :func:`map_back` therefore looks each cleaned triangle up among the scan
file's own triangles (by the positions of its corners) and takes that
triangle's corners, so every corner's UV belongs to the chart of that triangle.
A triangle not found (cleanup made it) keeps the merged corners; when those
corners' UVs span more than ``max_uv_spread`` (it straddles a seam) the vertex is
invalid.

Optional per-scan normalisation (``normalise``), in linear RGB over the coloured
vertices: ``gain`` scales all channels so the median luminance is
``target_luminance`` (exposure); ``white_balance`` scales each channel so its
median is the ``target`` colour (exposure and white balance). Both also remove
the face's own lightness (or tone): see benchmarks/results/colour.json for the
figures behind the default (``none``).
"""
from dataclasses import dataclass

import numpy as np

from stages.errors import ScanError
from stages.geometry.colour import linear_to_srgb, srgb_to_linear
from stages.params import StageParams

VERSION = "1"

NORMALISE = ("none", "gain", "white_balance")
_LUMA = np.array([0.2126729, 0.7151522, 0.0721750])     # linear RGB -> Y


@dataclass(frozen=True)
class ColourParams(StageParams):
    """Parameters of the colour stage.

    Attributes
    ----------
    rims : bool
        Colour the rim vertices resample took from the closest scan point (kind 2)
        and the backs of thin sheets (kind 3); False: ray hits only.
    max_uv_spread : float
        A triangle whose corner UVs span more than this (fraction of the atlas)
        straddles a UV seam: its vertices stay invalid.
    normalise : str
        ``none``, ``gain`` (exposure) or ``white_balance`` (per channel).
    target_luminance : float
        Median linear luminance Y after ``gain``.
    target : tuple of 3 float
        Median linear RGB after ``white_balance``.
    """

    rims: bool = True
    max_uv_spread: float = 0.05
    normalise: str = "none"
    target_luminance: float = 0.25
    target: tuple = (0.38, 0.22, 0.16)

    def __post_init__(self):
        if self.normalise not in NORMALISE:
            raise ValueError(f"ColourParams.normalise must be one of {NORMALISE}, got "
                             f"{self.normalise!r}")
        if not (0 < self.max_uv_spread <= 1):
            raise ValueError(f"ColourParams.max_uv_spread must be in (0, 1], got "
                             f"{self.max_uv_spread!r}")
        if not (0 < self.target_luminance < 1) or len(tuple(self.target)) != 3 or not all(
                0 < t < 1 for t in self.target):
            raise ValueError("ColourParams.target_luminance and target must lie in (0, 1)")


@dataclass(frozen=True, eq=False)
class ColourResult:
    """Colour of the registered vertices (V = reference vertices).

    Attributes
    ----------
    colour : (V, 3) float32
        sRGB in [0, 1] (0 where not ``valid``).
    valid : (V,) bool
        Vertices given a colour.
    gain : (3,) float64
        The normalisation's linear per-channel gain (ones for ``none``).
    n_unmatched : int
        Valid vertices whose cleaned triangle was not found among the scan's own.
    n_seam : int
        Vertices left invalid because their triangle straddles a UV seam.
    """

    colour: np.ndarray
    valid: np.ndarray
    gain: np.ndarray
    n_unmatched: int = 0
    n_seam: int = 0

    @property
    def coverage(self):
        """Fraction of coloured vertices."""
        return float(self.valid.mean())


_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9], np.uint64)


def _canonical(vertices):
    """Ids of the distinct positions of ``vertices`` (n, 3): (n,) int64, numbered in
    the order of a sort of the positions.

    One uint64 key per vertex (the three coordinates' bit patterns mixed, -0.0 as 0.0)
    sorted once (~2x a lexsort of the three columns); a collision of two different
    positions (checked, never silent) falls back to the lexsort. Equal positions get
    equal ids exactly as with ``np.unique(vertices, axis=0)``."""
    v = np.asarray(vertices, np.float64)
    if not len(v):
        return np.zeros(0, np.int64)
    key = _hash(v)
    order = np.argsort(key)
    sk, sv = key[order], v[order]
    same_key = sk[1:] == sk[:-1]
    same_pos = (sv[1:] == sv[:-1]).all(1)
    if not np.array_equal(same_key, same_pos):
        # a collision: equal keys of different positions (or, impossibly, equal positions
        # not adjacent): the exact lexsort of the three columns
        order = np.lexsort((v[:, 2], v[:, 1], v[:, 0]))
        sv = v[order]
        same_pos = (sv[1:] == sv[:-1]).all(1)
    new = np.ones(len(v), bool)
    new[1:] = ~same_pos
    ids = np.empty(len(v), np.int64)
    ids[order] = np.cumsum(new) - 1
    return ids


def _sorted3(a):
    """Each row of a (k, 3) int array sorted ascending (min, middle, max): (k, 3)."""
    lo, hi = a.min(axis=1), a.max(axis=1)
    return np.stack([lo, a.sum(axis=1) - lo - hi, hi], axis=1)


def _hash(vertices):
    """One uint64 key per position of ``vertices`` (n, 3) (the coordinates' bit patterns
    mixed, -0.0 as 0.0): equal positions, equal keys; (n,) uint64."""
    bits = np.ascontiguousarray(np.asarray(vertices, np.float64) + 0.0).view(np.uint64)
    with np.errstate(over="ignore"):
        key = (bits * _MIX).sum(axis=1, dtype=np.uint64)
        key ^= key >> np.uint64(31)
    return key


def _candidates(raw_vertices, raw_faces, corners):
    """The scan-file triangles that can equal a looked-up one, and position ids.

    Only a triangle all of whose corners lie at positions of the looked-up corners
    ``corners`` (k, 3) can match: those positions are found by hashing all n vertices
    (O(n)) and searching their keys among the k corners' (no sort of the n vertices or
    the m triangles). Returns (ids (n,) int64: the position id of each candidate vertex,
    -1 elsewhere; sub (m',) the candidate triangles, ascending), or None when two
    different positions share a key (then the caller falls back to the exact sort)."""
    v = np.asarray(raw_vertices, np.float64)
    key = _hash(v)
    mark = np.zeros(len(v), bool)
    mark[np.asarray(corners, np.int64).ravel()] = True
    qv = np.flatnonzero(mark)                                  # the looked-up vertices
    qkey, first = np.unique(key[qv], return_index=True)
    # a bucket table (the keys' top 20 bits) leaves only a few vertices to search
    bucket = (key >> np.uint64(44)).astype(np.int64)
    occupied = np.zeros(1 << 20, bool)
    occupied[bucket[qv]] = True
    maybe = np.flatnonzero(occupied[bucket])
    pos = np.minimum(np.searchsorted(qkey, key[maybe]), len(qkey) - 1)
    hit = qkey[pos] == key[maybe]
    maybe, pos = maybe[hit], pos[hit]
    rep = qv[first]                                            # a looked-up vertex per key
    if not (v[maybe] == v[rep[pos]]).all():
        return None
    ids = np.full(len(v), -1, np.int64)
    ids[maybe] = pos
    cand = ids >= 0
    f = raw_faces
    sub = np.flatnonzero(cand[f[:, 0]] & cand[f[:, 1]] & cand[f[:, 2]])
    return ids, sub


def _lookup(tri, query):
    """For each row of ``query`` (k, 3) position ids, the first row of ``tri`` (m, 3)
    with the same set of ids, or -1: (k,) int64. Sorted triples as one int64 key; the
    k query keys sorted, the m triangles' searched among them (O(m log k))."""
    face = np.full(len(query), -1, np.int64)
    if not len(tri) or not len(query):
        return face
    rf, qf = _sorted3(tri), _sorted3(query)
    N = int(max(rf.max(), qf.max())) + 1
    if N < 2_000_000:
        key_raw = (rf[:, 0] * N + rf[:, 1]) * N + rf[:, 2]
        key_q = (qf[:, 0] * N + qf[:, 1]) * N + qf[:, 2]
        uq, inv = np.unique(key_q, return_inverse=True)
        pos = np.minimum(np.searchsorted(uq, key_raw), len(uq) - 1)
        hit = np.flatnonzero(uq[pos] == key_raw)               # ascending triangle ids
        first = np.full(len(uq), -1, np.int64)
        keys, at = np.unique(pos[hit], return_index=True)      # the first triangle of a key
        first[keys] = hit[at]
        return first[np.ravel(inv)]
    want = {tuple(r) for r in qf.tolist()}      # keys beyond int64: a dict of the needed ones
    table = {}
    for i, r in enumerate(rf.tolist()):
        t = tuple(r)
        if t in want and t not in table:
            table[t] = i
    return np.array([table.get(tuple(r), -1) for r in qf.tolist()], np.int64)


def map_back(valid, triangle, barycentric, cleaned_faces, kept_vertex_ids, raw_vertices,
             raw_faces, match=True):
    """The scan-file corners of every registered vertex.

    Parameters
    ----------
    valid : (V,) bool
    triangle : (V,) int
        Hit triangle in ``cleaned_faces`` (-1: missing).
    barycentric : (V, 3) float
    cleaned_faces : (m', 3) int
    kept_vertex_ids : (n',) int
        Scan-file vertex of each cleaned vertex.
    raw_vertices : (n, 3) float
        The scan file's vertices (as ``read_mesh`` gives them).
    raw_faces : (m, 3) int
    match : bool
        Look each triangle up among the scan file's triangles (needed for
        textures with UV seams; per-vertex colours do not need it).

    Returns
    -------
    corners : (V, 3) int64
        Scan-file vertex ids (-1 where not valid).
    bary : (V, 3) float64
        Barycentric coordinates in that corner order.
    matched : (V,) bool
        The triangle was found among the scan file's own (or ``match`` is False).

    The look-up: every triangle as the sorted triple of its corners' position ids, one
    int64 key per triple (:func:`_lookup`), among the scan-file triangles whose corners
    all lie at looked-up positions (:func:`_candidates`); a triple held by several
    scan-file triangles takes the first.
    """
    valid = np.asarray(valid, bool) & (np.asarray(triangle) >= 0)
    V = len(valid)
    corners = np.full((V, 3), -1, np.int64)
    bary = np.zeros((V, 3))
    rows = np.flatnonzero(valid)
    kept = np.asarray(kept_vertex_ids, np.int64)
    cf = np.asarray(cleaned_faces, np.int64)
    c = kept[cf[np.asarray(triangle)[rows]]]                   # (k, 3) raw ids, merged corners
    b = np.asarray(barycentric, np.float64)[rows]
    matched = np.zeros(V, bool)
    matched[rows] = True
    if not match or not len(rows):
        corners[rows], bary[rows] = c, b
        return corners, bary, matched
    raw_faces = np.asarray(raw_faces, np.int64)
    got = _candidates(raw_vertices, raw_faces, c)
    if got is None:                             # a hash collision: every triangle, exactly
        canon, sub = _canonical(raw_vertices), np.arange(len(raw_faces))
    else:
        canon, sub = got
    face = _lookup(canon[raw_faces[sub]], canon[c])
    face = np.where(face >= 0, sub[np.maximum(face, 0)], -1)
    cc = canon[c]
    found = face >= 0
    out_c, out_b = c.copy(), b.copy()
    f = face[found]
    rc = raw_faces[f]                                          # (k', 3) raw corners
    rcc = canon[rc]
    nb = np.zeros((len(f), 3))
    for q in range(3):
        slot = np.argmax(rcc == cc[found, q][:, None], axis=1)
        nb[np.arange(len(f)), slot] += b[found, q]
    out_c[found], out_b[found] = rc, nb
    corners[rows], bary[rows] = out_c, out_b
    matched[rows] = found
    return corners, bary, matched


def bilinear(image, uv):
    """Bilinear texel lookup: image (H, W, 3), uv (k, 2) (u right, v up, [0, 1]) -> (k, 3).

    Texel (i, j) is centred at u = (j + 0.5) / W, v = 1 - (i + 0.5) / H; reads
    beyond the outer texel centres clamp to the edge."""
    H, W = image.shape[:2]
    x = np.clip(uv[:, 0] * W - 0.5, 0, W - 1)
    y = np.clip((1.0 - uv[:, 1]) * H - 0.5, 0, H - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2 if W > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2 if H > 1 else 0)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    img = np.asarray(image, np.float64)
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def normalise_colours(srgb, valid, params):
    """The per-scan normalisation (``params.normalise``): (sRGB (V, 3), gain (3,))."""
    gain = np.ones(3)
    if params.normalise == "none" or not valid.any():
        return srgb, gain
    lin = srgb_to_linear(srgb[valid])
    if params.normalise == "gain":
        y = float(np.median(lin @ _LUMA))
        gain = np.full(3, params.target_luminance / max(y, 1e-6))
    else:
        med = np.median(lin, axis=0)
        gain = np.asarray(params.target, np.float64) / np.maximum(med, 1e-6)
    out = srgb.copy()
    out[valid] = np.clip(linear_to_srgb(np.clip(lin * gain, 0, 1)), 0, 1)
    return out, gain


def colour(valid, corners, bary, matched=None, kind=None, *, vertex_colours=None, uv=None,
           image=None, params=ColourParams()):
    """Colour of the registered vertices from the scan's per-vertex colours or texture.

    Parameters
    ----------
    valid : (V,) bool
        Registered vertices found on the scan (resample ``valid``).
    corners : (V, 3) int
        Scan-file vertex ids of each vertex's triangle (:func:`map_back`; -1 missing).
    bary : (V, 3) float
        Barycentric coordinates in ``corners``' order.
    matched : (V,) bool, optional
        From :func:`map_back`; unmatched textured vertices are checked for seams.
    kind : (V,) int, optional
        Resample's ``kind`` (1 ray hit, 2 rim, 3 back of a thin sheet); with
        ``params.rims`` False only kind 1 is coloured.
    vertex_colours : (n, 3) float, optional
        sRGB in [0, 1] per scan-file vertex.
    uv : (n, 2) float, optional
        Per scan-file vertex texture coordinates (with ``image``).
    image : (H, W, 3) float, optional
        sRGB in [0, 1], row 0 at the top.
    params : ColourParams

    Returns
    -------
    ColourResult

    Raises
    ------
    ScanError
        Stage ``colour``: ``no_colour`` (neither colours nor a texture given),
        ``bad_colours`` / ``bad_uv`` (a corner beyond the colour arrays).
    """
    valid = np.asarray(valid, bool)
    corners = np.asarray(corners, np.int64)
    bary = np.asarray(bary, np.float64)
    V = len(valid)
    ok = valid & (corners >= 0).all(1)
    if kind is not None and not params.rims:
        ok &= np.asarray(kind) == 1
    src = vertex_colours if vertex_colours is not None else uv
    if src is None or (vertex_colours is None and image is None):
        raise ScanError("colour", "no_colour", "the scan carries no colour")
    n = len(src)
    if ok.any() and corners[ok].max() >= n:
        what = "bad_colours" if vertex_colours is not None else "bad_uv"
        raise ScanError("colour", what, f"{n} colour entries for a scan whose registration "
                        f"uses vertex {int(corners[ok].max())}")
    out = np.zeros((V, 3))
    rows = np.flatnonzero(ok)
    c, b = corners[rows], bary[rows]
    n_seam = 0
    if vertex_colours is not None:
        vc = np.asarray(vertex_colours, np.float64)
        out[rows] = np.einsum("kj,kjc->kc", b, vc[c])
    else:
        t = np.asarray(uv, np.float64)[c]                      # (k, 3, 2)
        if matched is not None:
            seam = ~np.asarray(matched, bool)[rows]
            if seam.any():                      # the UV spread of the unmatched triangles
                seam[seam] = np.ptp(t[seam], axis=1).max(1) > params.max_uv_spread
            n_seam = int(seam.sum())
            if n_seam:
                ok[rows[seam]] = False
                rows, b, t = rows[~seam], b[~seam], t[~seam]
        uvi = np.einsum("kj,kjc->kc", b, t)
        out[rows] = bilinear(image, uvi)
    out = np.clip(out, 0, 1)
    out[~ok] = 0
    out, gain = normalise_colours(out, ok, params)
    n_unmatched = 0 if matched is None else int((~np.asarray(matched, bool) & valid).sum())
    return ColourResult(colour=out.astype(np.float32), valid=ok, gain=gain,
                        n_unmatched=n_unmatched, n_seam=n_seam)


def colour_at_points(points, vertices, faces, max_distance=2.0, *, vertex_colours=None,
                     uv=None, image=None):
    """The scan's colour at its surface point closest to each of ``points`` (a fitted
    face, mm, the scan's frame): colour (k, 3) sRGB and valid (k,) (closest point within
    ``max_distance`` mm; farther points, e.g. a filled hole, get none).

    ``vertices`` (n, 3) mm / ``faces`` (m, 3): the scan as read (``read_mesh``), whose
    vertex order the colours or UVs follow. libigl's exact closest point."""
    import igl                      # lazy: as stages.geometry.surface

    p = np.ascontiguousarray(np.asarray(points, np.float64))
    v = np.ascontiguousarray(np.asarray(vertices, np.float64))
    f = np.ascontiguousarray(np.asarray(faces, np.int64))
    d2, fi, cp = igl.point_mesh_squared_distance(p, v, f)
    fi = np.asarray(fi, np.int64).ravel()
    tri = v[f[fi]]
    # barycentric coordinates of the closest points (least squares in the triangle's plane)
    e1, e2, r = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], np.asarray(cp) - tri[:, 0]
    d00, d01, d11 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d20, d21 = (r * e1).sum(1), (r * e2).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 ** 2) > 1e-30, d00 * d11 - d01 ** 2, 1.0)
    b1 = (d11 * d20 - d01 * d21) / den
    b2 = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack([1 - b1 - b2, b1, b2], 1), 0, 1)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-12)
    near = np.sqrt(np.maximum(np.asarray(d2).ravel(), 0)) <= max_distance
    res = colour(near, f[fi], bary, None, None, vertex_colours=vertex_colours, uv=uv,
                 image=image)
    return res.colour, res.valid
