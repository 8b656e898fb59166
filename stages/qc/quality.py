"""Per-scan quality-control signals and the rules that flag a scan (DESIGN.md §2.6).

Pure functions on arrays (mm). The signals come from what the registration
stages already produced (cleanup removals, landmark residuals, resampling hits)
plus two checks of their own: a double-surface detector (rays cast along the
cleaned scan's own normals that meet the scan twice with the same facing: it needs
no registration, so it also explains a scan whose registration failed) and a size
check (similarity scale of the registered face against the reference).
The model's χ² outlier test lives with the model, not here.
"""
from dataclasses import dataclass, fields

import numpy as np

from stages.geometry.mesh import face_normals, vertex_normals
from stages.params import StageParams
from stages.geometry.rays import RayScene

# reason codes written to a scan's ``flags`` (one per rule)
REASONS = {
    "low_coverage": "fraction of reference vertices found on the scan within coverage_distance "
                    "below min_coverage, or near it after the global landmark fit below "
                    "min_fit_coverage",
    "landmark_residual": "median or worst landmark residual above its bound",
    "registration_residual": "median registered-to-scan distance above its bound",
    "double_surface": "lines along the scan's normals meet it twice, same facing "
                      "(two copies of the face)",
    "scale": "registered face much smaller or larger than the reference (wrong units?)",
    "cleanup_removed": "cleanup removed too large a share of the scan",
}

# cleanup removal kinds that count vertices (stages.registration.cleanup.CleanupResult.removed)
REMOVED_VERTEX_KINDS = ("duplicate_vertices", "unreferenced_vertices", "small_components",
                        "spikes")


@dataclass(frozen=True)
class QualityThresholds(StageParams):
    """Bounds beyond which a registered scan is ``flagged`` (catalog ``quality:``;
    DESIGN.md §2.6), and the parameters of the double-surface rays.

    Every value is a number (a numeric string is converted; ``ray_samples`` to int).

    Attributes
    ----------
    min_coverage : float
        Flag ``low_coverage`` when the fraction of reference vertices found on the
        scan within ``coverage_distance`` along their normal is below this.
    coverage_distance : float
        Largest distance (mm) of a resampling hit that counts for the coverage.
    min_fit_coverage : float
        Flag ``low_coverage`` when the fraction of reference vertices placed by the
        global landmark fit within ``fit_coverage_distance`` of the scan is below
        this (needs no resampling).
    fit_coverage_distance : float
        Largest distance (mm) of a placed reference vertex to the scan for the fit
        coverage.
    max_landmark_median : float
        Flag ``landmark_residual`` when the median per-landmark ICP residual (mm)
        is above this.
    max_landmark_worst : float
        Flag ``landmark_residual`` when the worst per-landmark ICP residual (mm) is
        above this (inactive while residuals are capped at ``landmarks.residual_cap``).
    max_registration_residual : float
        Flag ``registration_residual`` when the median |t| (mm) of the resampling
        hits is above this.
    max_double_surface : float
        Flag ``double_surface`` when the share of normal lines meeting the scan
        twice with the same facing is above this.
    min_scale : float
        Flag ``scale`` when the registered face's size over the reference's is
        below this.
    max_scale : float
        Flag ``scale`` when that ratio is above this.
    max_cleanup_removed : float
        Flag ``cleanup_removed`` when cleanup removed more than this share of the
        scan's vertices.
    ray_reach : float
        Double-surface rays: half-length (mm) of the line along each normal.
    ray_gap : float
        Double-surface rays: smallest distance (mm) of a second hit.
    ray_max_angle : float
        Double-surface rays: largest angle (degrees) between the normal and a hit's
        normal to count as the same facing.
    ray_frontal : float
        Double-surface rays: only points whose normal · mean normal exceeds this
        are tested.
    ray_samples : int
        Double-surface rays: at most this many points are tested.
    colour_min_coverage : float
        Colour flag ``colour_coverage`` (``stages.qc.colour``) when fewer than this share
        of the valid registered vertices got a colour.
    colour_grey_chroma : float
        Colour flag ``colour_grey`` when the scan's median chroma C*ab is below this while
        the other scans' median is at least twice it.
    colour_max_z : float
        Colour flag ``colour_outlier`` when the robust z-score of the scan's mean L*, a*
        or b* over the database is above this.
    colour_min_spread : float
        Smallest robust standard deviation (CIELAB units) of the z-score.
    colour_min_scans : int
        The z-score needs at least this many coloured scans.
    colour_outlier_p : float
        Colour flag ``colour_model`` when the colour model's outlier p-value is below this.
    """

    min_coverage: float = 0.35
    coverage_distance: float = 2.0
    min_fit_coverage: float = 0.6
    fit_coverage_distance: float = 5.0
    max_landmark_median: float = 2.6
    max_landmark_worst: float = 8.0
    max_registration_residual: float = 2.0
    max_double_surface: float = 0.15
    min_scale: float = 0.75
    max_scale: float = 1.33
    max_cleanup_removed: float = 0.5
    ray_reach: float = 80.0
    ray_gap: float = 5.0
    ray_max_angle: float = 45.0
    ray_frontal: float = 0.7
    ray_samples: int = 1500
    colour_min_coverage: float = 0.5
    colour_grey_chroma: float = 4.0
    colour_max_z: float = 5.0
    colour_min_spread: float = 1.5
    colour_min_scans: int = 5
    colour_outlier_p: float = 1e-6

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            typ = int if f.type in (int, "int") else float
            if isinstance(v, bool):
                raise ValueError(f"quality threshold {f.name} must be a number, got {v!r}")
            try:
                object.__setattr__(self, f.name, typ(v))
            except (TypeError, ValueError):
                raise ValueError(f"quality threshold {f.name} must be a number, got {v!r}")


def double_surface_fraction(points, normals, scan_vertices, scan_faces, reach=80.0, gap=5.0,
                            max_angle=45.0, samples=1500, frontal=0.7, seed=0):
    """Fraction of surface points whose normal line meets the scan a second time, same facing.

    For each point x with unit normal n, the segment x + t n, t in [-reach, reach], is
    intersected with the scan; a hit counts as a second surface when |t| > ``gap`` and the
    hit triangle's normal is within ``max_angle`` degrees of n. A single face scan is met
    once along the normal; a scan holding two copies of the face some cm apart is met twice.
    Only frontal points are tested (n · mean normal > ``frontal``): lines through the sides
    of the nose or the lips may cross the face itself twice.

    Parameters
    ----------
    points, normals : (k, 3) float
        Points on the face (scan frame, mm: e.g. the scan's own vertices or the registered
        face) and their unit normals.
    scan_vertices : (n, 3) float, scan_faces : (m, 3) int
        The cleaned scan (same frame, mm).
    reach, gap : float
        Ray half-length and the minimum distance of a second hit, mm.
    max_angle : float
        Largest angle (degrees) between n and a hit's normal to count as the same facing.
    samples : int
        At most this many points are tested (a fixed random subset, ``seed``).

    Returns
    -------
    float in [0, 1] (0.0 when no points or no scan faces).
    """
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    ok = np.isfinite(p).all(1) & np.isfinite(n).all(1) & (np.linalg.norm(n, axis=1) > 0.5)
    p, n = p[ok], n[ok]
    faces = np.asarray(scan_faces, dtype=np.int64)
    if len(p) == 0 or len(faces) == 0:
        return 0.0
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    forward = n.mean(0)
    forward /= max(np.linalg.norm(forward), 1e-12)
    keep = n @ forward > frontal
    p, n = p[keep], n[keep]
    if len(p) == 0:
        return 0.0
    if len(p) > samples:
        idx = np.random.default_rng(seed).choice(len(p), samples, replace=False)
        p, n = p[idx], n[idx]
    scan_vertices = np.asarray(scan_vertices, dtype=np.float64)
    # the whole segment [-reach, reach] along n: rays from p - reach n, every crossing
    ray_idx, tri_idx, s = RayScene(scan_vertices, faces).all_hits(p - reach * n, n, 2.0 * reach)
    if len(ray_idx) == 0:
        return 0.0
    t = s - reach
    fn, _ = face_normals(scan_vertices, faces[tri_idx])
    facing = np.einsum("ij,ij->i", fn, n[ray_idx])
    # the scan's winding may be either way round: orient it by the hits next to the points
    near = np.abs(t) < gap
    if near.any() and np.median(facing[near]) < 0:
        facing = -facing
    second = (np.abs(t) > gap) & (np.abs(t) <= reach) & (facing >= np.cos(np.radians(max_angle)))
    return float(np.unique(ray_idx[second]).size / len(p))


def similarity_scale(points, reference_points):
    """Size of ``points`` relative to ``reference_points`` (RMS distance to the centroid ratio).

    points, reference_points : (k, 3) float, corresponding rows -> float (nan when k < 3).
    """
    a = np.asarray(points, dtype=np.float64)
    b = np.asarray(reference_points, dtype=np.float64)
    if len(a) < 3:
        return float("nan")
    ra = np.sqrt(((a - a.mean(0)) ** 2).sum(1).mean())
    rb = np.sqrt(((b - b.mean(0)) ** 2).sum(1).mean())
    return float(ra / rb) if rb > 0 else float("nan")


def quality_signals(*, reference_vertices, reference_faces, registered=None, valid=None,
                    distance=None, landmark_residual=None, global_transform=None, removed=None,
                    n_input_vertices=None, scan_vertices=None, scan_faces=None,
                    thresholds=None):
    """The QC signals of one scan (any input may be missing: its signals are then nan).

    Parameters
    ----------
    reference_vertices : (V, 3) float, reference_faces : (F, 3) int
        The reference template (mm).
    registered : (V, 3) float, optional
        Registered face in the scan's frame (mm); rows of invalid vertices are ignored.
    valid : (V,) bool, optional
        Reference vertices that found the scan (resampling, §2.4).
    distance : (V,) float, optional
        |t| of each resampling hit (mm): the registration residual, warped reference to scan.
    landmark_residual : (L,) float, optional
        Per-landmark ICP residual (mm, §2.2).
    global_transform : (4, 4) float, optional
        The landmark stage's global fit T_a · T_r (reference -> scan, §2.2): with the
        scan, gives ``fit_coverage``, a coverage that needs no resampling.
    removed : dict[str, int], optional
        Cleanup removal counts (§2.1); the kinds in ``REMOVED_VERTEX_KINDS`` are summed.
    n_input_vertices : int, optional
        Vertices of the raw scan (for the removed share).
    scan_vertices : (n, 3) float, scan_faces : (m, 3) int, optional
        Cleaned scan, for the double-surface test (rays along its own vertex normals).
    thresholds : QualityThresholds, optional
        Only the ray parameters are used here.

    Returns
    -------
    dict of plain floats/ints: coverage (valid fraction), supported (fraction valid with
    |t| <= coverage_distance: a far hit is weak evidence), landmark_median, landmark_worst,
    landmark_worst_index, registration_residual (median |t| over valid vertices),
    registration_p95, fit_coverage (fraction of reference vertices mapped by the global fit
    to within fit_coverage_distance of a scan vertex), double_surface, scale, cleanup_removed,
    cleanup_removed_fraction (nan / -1 where an input is missing).
    """
    th = thresholds or QualityThresholds()
    nan = float("nan")
    ref = np.asarray(reference_vertices, dtype=np.float64)
    out = {}
    if registered is not None and valid is not None:
        reg = np.asarray(registered, dtype=np.float64)
        val = np.asarray(valid, dtype=bool) & np.isfinite(reg).all(1)
        out["coverage"] = float(val.mean()) if len(val) else 0.0
        out["scale"] = similarity_scale(reg[val], ref[val]) if val.sum() >= 3 else nan
    else:
        val = None
        out.update(coverage=nan, scale=nan)

    if landmark_residual is not None and len(landmark_residual):
        r = np.asarray(landmark_residual, dtype=np.float64)
        fin = np.where(np.isfinite(r), r, np.inf)
        out["landmark_median"] = float(np.median(fin))
        out["landmark_worst"] = float(fin.max())
        out["landmark_worst_index"] = int(fin.argmax())
    else:
        out.update(landmark_median=nan, landmark_worst=nan, landmark_worst_index=-1)

    d = np.array([])
    out["supported"] = nan
    if distance is not None and val is not None and val.any():
        dist = np.abs(np.asarray(distance, dtype=np.float64))
        close = val & (np.nan_to_num(dist, nan=np.inf) <= th.coverage_distance)
        out["supported"] = float(close.mean())
        d = dist[val]
        d = d[np.isfinite(d)]
    out["registration_residual"] = float(np.median(d)) if len(d) else nan
    out["registration_p95"] = float(np.percentile(d, 95)) if len(d) else nan

    out["fit_coverage"] = nan
    if global_transform is not None and scan_vertices is not None and len(scan_vertices):
        from scipy.spatial import cKDTree

        A = np.asarray(global_transform, dtype=np.float64)
        if A.shape == (4, 4) and np.isfinite(A).all():
            placed = ref @ A[:3, :3].T + A[:3, 3]
            d, _ = cKDTree(np.asarray(scan_vertices, dtype=np.float64)).query(
                placed, distance_upper_bound=th.fit_coverage_distance)
            out["fit_coverage"] = float(np.mean(d <= th.fit_coverage_distance))

    if scan_vertices is not None and scan_faces is not None and len(scan_faces):
        sv = np.asarray(scan_vertices, dtype=np.float64)
        out["double_surface"] = double_surface_fraction(
            sv, vertex_normals(sv, scan_faces), sv, scan_faces, reach=th.ray_reach,
            gap=th.ray_gap, max_angle=th.ray_max_angle, samples=th.ray_samples,
            frontal=th.ray_frontal)
    else:
        out["double_surface"] = nan

    if removed is not None:
        total = int(sum(int(removed.get(k, 0)) for k in REMOVED_VERTEX_KINDS))
        out["cleanup_removed"] = total
        out["cleanup_removed_fraction"] = (float(min(total / n_input_vertices, 1.0))
                                           if n_input_vertices else nan)
    else:
        out.update(cleanup_removed=-1, cleanup_removed_fraction=nan)
    return out


def flag_reasons(signals, thresholds):
    """Reason codes (keys of ``REASONS``) of the rules a scan's signals break; [] when none.

    A missing (nan) signal breaks no rule.
    """
    s, t = signals, thresholds
    g = lambda k: float(s.get(k, float("nan")))  # noqa: E731
    reasons = []
    if (np.fmin(g("coverage"), g("supported")) < t.min_coverage  # fmin ignores a nan
            or g("fit_coverage") < t.min_fit_coverage):
        reasons.append("low_coverage")
    if g("landmark_median") > t.max_landmark_median or g("landmark_worst") > t.max_landmark_worst:
        reasons.append("landmark_residual")
    if g("registration_residual") > t.max_registration_residual:
        reasons.append("registration_residual")
    if g("double_surface") > t.max_double_surface:
        reasons.append("double_surface")
    if g("scale") < t.min_scale or g("scale") > t.max_scale:
        reasons.append("scale")
    if g("cleanup_removed_fraction") > t.max_cleanup_removed:
        reasons.append("cleanup_removed")
    return reasons
