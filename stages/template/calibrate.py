"""Landmark calibration: the reference's landmarks moved to where the user's
annotators put them (DESIGN.md §4, "landmark error after calibration").

Every annotated point of a registered scan is carried onto the reference surface
through that scan's registration (the registered face has the reference topology,
so a point on it has a triangle + barycentric coordinates that name the same
place on the reference); a robust average over the scans (geometric median, then
the closest point of the reference surface) is the calibrated landmark.
"""
import numpy as np

from stages.geometry.surface import closest_surface_points, surface_points  # noqa: F401

#: landmark groups of the Multi-PIE 68 numbering (for reports)
GROUPS = {"jaw": range(0, 17), "brows": range(17, 27), "nose": range(27, 36),
          "eyes": range(36, 48), "mouth": range(48, 68)}


def carry_to_reference(registered, valid, faces, points, max_distance=5.0):
    """Annotated points of one scan → places on the reference surface.

    Parameters
    ----------
    registered : (V, 3) float
        The scan's registration (reference topology, scan frame, mm).
    valid : (V, ) bool
        Vertices measured on the scan: a point is carried through the measured
        triangles when one is near enough, else through the registration's fill.
    faces : (F, 3) int
        Reference triangles.
    points : (L, 3) float
        Annotated points in the scan frame (mm); NaN rows are not annotated.
    max_distance : float
        A point farther than this (mm) from the registered surface is not carried
        (it is not on this face, or in another unit).

    Returns
    -------
    triangles : (L, ) int
        Reference triangle of each point; -1 where not carried.
    barycentric : (L, 3) float
        NaN where not carried.
    distance : (L, ) float
        Distance of each annotated point to the registered surface (NaN if not annotated).
    """
    points = np.asarray(points, np.float64)
    faces = np.asarray(faces)
    L = len(points)
    tri = np.full(L, -1, np.int64)
    bary = np.full((L, 3), np.nan)
    dist = np.full(L, np.nan)
    have = np.isfinite(points).all(axis=1)
    measured = np.flatnonzero(np.asarray(valid, bool)[faces].all(axis=1))
    # measured triangles first; a point over a hole of the scan (a jaw point beyond
    # the scanned rim) takes the registration's fill there
    for usable in (measured, np.arange(len(faces))):
        todo = np.flatnonzero(have & (tri < 0))
        if not len(todo) or not len(usable):
            continue
        t, b, d = closest_surface_points(registered, faces[usable], points[todo])
        dist[todo] = np.fmin(dist[todo], d)
        ok = d <= max_distance
        tri[todo[ok]] = usable[t[ok]]
        bary[todo[ok]] = b[ok]
    return tri, bary, dist


def geometric_median(points, n_iter=50, tol=1e-6):
    """Weiszfeld's geometric median of (n, 3) points (robust to a minority of outliers)."""
    x = np.median(points, axis=0)
    for _ in range(n_iter):
        d = np.maximum(np.linalg.norm(points - x, axis=1), 1e-9)
        w = 1.0 / d
        new = (w[:, None] * points).sum(0) / w.sum()
        if np.linalg.norm(new - x) < tol:
            return new
        x = new
    return x


def calibrate_landmarks(reference_vertices, faces, triangles, barycentric, min_scans=1):
    """Calibrated landmarks: the robust average of the carried places.

    Parameters
    ----------
    reference_vertices : (V, 3) float
    faces : (F, 3) int
    triangles : (S, L) int
        Carried triangle per scan and landmark (-1 = no data), from :func:`carry_to_reference`.
    barycentric : (S, L, 3) float
    min_scans : int
        A landmark carried from fewer scans keeps no calibrated place (-1).

    Returns
    -------
    triangles : (L, ) int
        Reference triangle of each calibrated landmark (-1 where fewer than ``min_scans``).
    barycentric : (L, 3) float
    count : (L, ) int
        Scans that gave each landmark.
    spread : (L, ) float
        Median distance (mm) of the carried places to the calibrated one.
    """
    triangles = np.asarray(triangles)
    S, L = triangles.shape
    out_t = np.full(L, -1, np.int64)
    out_b = np.full((L, 3), np.nan)
    count = (triangles >= 0).sum(axis=0)
    spread = np.full(L, np.nan)
    centres = np.full((L, 3), np.nan)
    for i in range(L):
        ok = triangles[:, i] >= 0
        if ok.sum() < max(1, min_scans):
            continue
        pts = surface_points(reference_vertices, faces, triangles[ok, i], barycentric[ok, i])
        centres[i] = geometric_median(pts)
        spread[i] = float(np.median(np.linalg.norm(pts - centres[i], axis=1)))
    have = np.isfinite(centres).all(axis=1)
    if have.any():
        t, b, _ = closest_surface_points(reference_vertices, faces, centres[have])
        out_t[have], out_b[have] = t, b
    return out_t, out_b, count, spread


def leave_one_out(reference_vertices, faces, triangles, barycentric, registered):
    """Each scan's landmarks from a calibration on the other scans.

    Parameters
    ----------
    reference_vertices : (V, 3) float
    faces : (F, 3) int
    triangles : (S, L) int
    barycentric : (S, L, 3) float
        Carried places of every scan (:func:`carry_to_reference`).
    registered : (S, V, 3) float
        The scans' registrations (scan frames).

    Returns
    -------
    points : (S, L, 3) float
        Scan s's landmarks, calibrated without scan s, on its registered surface
        (NaN where a landmark has no data in the other scans).
    """
    triangles = np.asarray(triangles)
    S, L = triangles.shape
    out = np.full((S, L, 3), np.nan)
    for s in range(S):
        others = np.arange(S) != s
        t, b, _, _ = calibrate_landmarks(reference_vertices, faces, triangles[others],
                                         barycentric[others])
        ok = t >= 0
        out[s, ok] = surface_points(registered[s], faces, t[ok], b[ok])
    return out


def group_errors(errors):
    """{group: median error} of (S, L) errors in mm (NaN ignored), plus ``inner51``."""
    errors = np.asarray(errors, float)
    out = {g: float(np.nanmedian(errors[:, list(r)])) if np.isfinite(errors[:, list(r)]).any()
           else float("nan") for g, r in GROUPS.items()}
    inner = errors[:, 17:]
    out["inner51"] = float(np.nanmedian(inner)) if np.isfinite(inner).any() else float("nan")
    return out
