"""Stages 1-2 of the landmark stage (DESIGN.md §2.2): from a start pose,

1. **rigid** (similarity) ICP ``T_r``: rotation, translation, one scale (kept
   within ``scale_range``; a fit at the bound is rejected), on a reference sample
   weighted towards the inner face;
2. **affine** ICP ``T_a`` (12 DoF) started from ``T_r``, lightly regularised
   towards it (with a small point-to-point term, so it cannot collapse), on a
   sample of the inner face (the scan's extra or missing head/neck does not
   bias it);

then the plausibility checks (scale, stretch, residual, inlier fraction). When
the fit from the best start is implausible the next-ranked starts are tried
(``max_restarts``). When no start gives a plausible fit, or the first plausible
fit explains the scan poorly (its two-sided score, reference inliers x scan
explained, below ``doubt_score``: a wrong basin, which the resample stage would
reject as ``poor_fit``), the next hypotheses go through as well: every start of
the start search is refined and ranked, ``wide_restarts`` more are fitted, and
the fit with the best two-sided score is kept.
"""
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from stages.geometry import icp
from stages.errors import ScanError

from ._common import _fail
from ._start import rank_starts


@dataclass(frozen=True, eq=False)
class GlobalFit:
    """A plausible fit of stages 1-2.

    Attributes
    ----------
    rigid : (4, 4) float
        T_r (similarity), reference -> scan, mm.
    affine : (4, 4) float
        T_a, so that ``global_ = affine @ rigid``.
    global_ : (4, 4) float
        G = T_a T_r.
    n_rigid, n_affine : int
        ICP iterations of the two stages.
    inlier_fraction, inner_inlier_fraction : float
        Fractions of the global sample (and of its inner-face part) matched
        within ``face_inlier_distance``.
    rms : float
        RMS point-to-plane residual of those inliers, mm.
    scale : float
        Scale of T_r.
    side_fraction : float
        Fraction of the scan under the fitted reference that it explains
        (:func:`stages.registration.landmarks._start._scan_side_fraction`).
    target : stages.geometry.icp.Target
        The scan target (normal orientation) of the start.
    free_space_fraction, free_space_weight : float
        Fraction of the global sample moved by G in the scanner's free space
        (more than ``free_space_mm`` in front of the scan surface), and its weight
        in :attr:`score`.
    """

    rigid: np.ndarray
    affine: np.ndarray
    global_: np.ndarray
    n_rigid: int
    n_affine: int
    inlier_fraction: float
    inner_inlier_fraction: float
    rms: float
    scale: float
    side_fraction: float
    target: object
    free_space_fraction: float = 0.0
    free_space_weight: float = 0.0

    @property
    def score(self):
        """Two-sided score: (reference inlier fraction - ``free_space_weight`` x
        free-space fraction) x scan side fraction."""
        return (self.inlier_fraction - self.free_space_weight * self.free_space_fraction) * \
            self.side_fraction


def fit_starts(ranked, rv, rn, S, p, scan_side, first_only):
    """Stages 1-2 from each start of ``ranked`` [(rank, T0, target)] in turn, up to the
    first plausible fit when ``first_only``. Returns (fits [GlobalFit], errors
    [ScanError]) in the order tried."""
    gsel, inner = S["gsel"], S["inner"]
    opts = dict(k_median=p.k_median, min_cutoff=p.min_cutoff, max_angle_deg=p.max_angle,
                trim=p.trim)
    errors, fits = [], []
    for _, T0, tg in ranked:
        try:
            fits.append(_global_stages(rv, rn, gsel, inner, tg, T0, p, opts, scan_side.on(tg)))
            if first_only:
                break
        except ScanError as e:
            errors.append(e)
    return fits, errors


def doubtful(fits, errors, p):
    """Whether the first answer calls for the wide search: the first plausible fit's
    two-sided score is below ``doubt_score``, or no start gave a plausible fit and
    none of them a plausible one that lacks data (a ``too_little_data`` verdict: the
    reference lies on face-like data and finds too little of it; a wider search
    would only trade it for a less likely pose)."""
    if p.wide_restarts <= 0:
        return False
    if fits:
        return fits[0].score < p.doubt_score
    return not any(e.reason == "too_little_data" for e in errors)


def wide_search(starts, order, ranked, fits, errors, rv, rn, S, p, scan_side):
    """The first answer is doubted: refine and rank every start of the start search
    not ranked yet, and fit the ``wide_restarts`` best of those and of the ranked
    starts not tried yet, except the starts that repeat a start already fitted
    (:func:`distinct_starts`). Returns all fits and errors so far."""
    tried = len(fits) + len(errors)
    rest = [i for i in np.flatnonzero(starts.scores >= 0) if i not in set(order)]
    more = ranked[tried:] + (rank_starts(starts, rest, rv, rn, S, p, scan_side) if rest else [])
    more.sort(key=lambda t: -t[0])
    picks = distinct_starts(more[:p.wide_restarts], ranked[:tried], rv[S["gsel"]],
                            p.same_start_mm)
    f2, e2 = fit_starts(picks, rv, rn, S, p, scan_side, first_only=False)
    return fits + f2, errors + e2


def distinct_starts(candidates, fitted, points, tol_mm):
    """The ``candidates`` [(rank, T (4, 4), target)] that start a new hypothesis, in
    order: a candidate on the same target (normal orientation) as a start already
    fitted (``fitted``, or an earlier candidate kept) whose pose moves ``points``
    (k, 3) (the reference's global sample, mm) by less than ``tol_mm`` on average
    from it starts the same deterministic ICP from almost the same place, so it
    would only repeat that fit (its basin) at the full cost of a fit.
    ``tol_mm`` <= 0 keeps every candidate."""
    if tol_mm <= 0:
        return list(candidates)
    pts = np.asarray(points, float)
    seen = [(icp.apply_transform(T, pts), tg) for _, T, tg in fitted]
    keep = []
    for cand in candidates:
        x = icp.apply_transform(cand[1], pts)
        if any(tg is cand[2] and np.linalg.norm(x - y, axis=1).mean() < tol_mm
               for y, tg in seen):
            continue
        keep.append(cand)
        seen.append((x, cand[2]))
    return keep


def choose_fit(fits, errors, p, wide):
    """The fit kept: after the wide search (``wide``) the plausible fit with the
    highest two-sided score; else the first plausible one (``restart_best``: the one
    with the most inliers). Without any, raises the ScanError of the failed starts:
    a plausible fit that lacks data (``too_little_data``) before an implausible one
    (scaled to a bound, stretched) from a better-ranked start."""
    if not fits:
        short = [e for e in errors if e.reason == "too_little_data"]
        raise (short or errors)[0]
    if wide:
        return max(fits, key=lambda fit: fit.score)
    # restart_best: the plausible fit with the most inliers
    return max(fits, key=lambda fit: fit.inlier_fraction)


def _global_stages(rv, rn, gsel, inner, target, T0, p, opts, scan_side):
    """Stages 1-2 (similarity ICP T_r, regularised affine ICP T_a) from ``T0`` and the
    plausibility checks; returns :class:`GlobalFit` or raises ScanError
    (``not_a_face``/``too_little_data``). ``scan_side``: the scan side bound to
    ``target`` (:meth:`ScanSide.on`); ``scan_side(T)`` is the fraction of the scan
    under the reference moved by T that it explains."""
    # 1. rigid (similarity) ICP -------------------------------------------------------
    rig = icp.icp(rv[gsel], rn[gsel], target, T0, model=p.rigid_model,
                  n_iter=p.rigid_iterations, tol=p.tol, max_distance=p.max_distance, **opts,
                  scale_bounds=p.scale_range)
    T_r = rig.transform
    scale = float(np.cbrt(abs(np.linalg.det(T_r[:3, :3]))))
    # 2. affine ICP ---------------------------------------------------------------
    # its own sample (a separate random stream: the start search is unchanged),
    # mostly/only from the inner face, so that the scan's extra or missing head, neck
    # and forehead do not bias the inner-face fit
    asel = _affine_sample(len(rv), inner, p) if p.affine_inner_fraction >= 0 else gsel
    xg = icp.apply_transform(T_r, rv[asel])
    Ta, _, it_aff = icp.grouped_affine_icp(
        xg, icp.transform_normals(T_r, rn[asel]), target,
        regularization=p.affine_regularization, point_weight=p.affine_point_weight,
        n_iter=p.affine_iterations, tol=p.tol, max_distance=p.max_distance,
        k_median=p.k_median, min_cutoff=p.min_cutoff, max_angle_deg=p.max_angle)
    G = Ta[0] @ T_r
    T_a = G @ np.linalg.inv(T_r)
    frac, inner_frac, rms = _plausibility(rv, rn, gsel, inner, target, G, T_a, scale, p,
                                          scan_side)
    free = (scan_side.free_space(icp.apply_transform(G, rv[gsel]),
                                 icp.transform_normals(G, rn[gsel]))
            if p.free_space_weight > 0 else 0.0)
    return GlobalFit(rigid=T_r, affine=T_a, global_=G, n_rigid=rig.n_iterations,
                     n_affine=it_aff, inlier_fraction=frac, inner_inlier_fraction=inner_frac,
                     rms=rms, scale=scale, side_fraction=scan_side(G), target=target,
                     free_space_fraction=free,
                     free_space_weight=p.free_space_weight)


def _plausibility(rv, rn, gsel, inner, target, G, T_a, scale, p, scan_side):
    """Inlier fractions (all, inner face) and RMS of the global sample moved by G;
    raises ScanError when the fit is implausible: scale at a bound of
    ``scale_range``, stretch above ``max_stretch``, RMS above ``max_rms`` or inliers
    below ``min_inlier_fraction`` (``too_little_data`` when the reference explains
    ``min_side_fraction`` of the scan under it, else ``not_a_face``)."""
    m = icp.match(target, icp.apply_transform(G, rv[gsel]), icp.transform_normals(G, rn[gsel]),
                  max_distance=p.face_inlier_distance, k_median=np.inf,
                  max_angle_deg=p.max_angle)
    inl = m.inlier
    frac = float(inl.mean())
    inner_frac = float(inl[inner[gsel]].mean())
    rms = float(np.sqrt(np.mean(m.residual[inl] ** 2))) if inl.any() else np.inf
    sv = np.linalg.svd(T_a[:3, :3], compute_uv=False)
    stretch = float(sv[0] / sv[-1])
    lo, hi = p.scale_range
    if not lo * 1.001 < scale < hi * 0.999:   # at a bound of the clamped similarity ICP
        raise _fail("not_a_face", f"best fit needs the reference scaled by {scale:.2f} "
                                  f"(allowed {p.scale_range[0]}-{p.scale_range[1]})")
    if stretch > p.max_stretch:
        raise _fail("not_a_face", f"best fit needs the reference stretched {stretch:.2f}:1 "
                                  f"(allowed {p.max_stretch})")
    if rms > p.max_rms:
        raise _fail("not_a_face", f"reference fits the scan poorly: RMS {rms:.2f} mm "
                                  f"(allowed {p.max_rms}), inliers {frac:.0%}")
    if frac < p.min_inlier_fraction:
        # the scan under the reference fits it (a part of a face: 70-97% of it on crops
        # round the nose; ~40% for a head whose face was cut away but its chin, the
        # ears lying under the reference too): what is missing is data; a noisy plane
        # or random mesh that matches a few reference points by chance is itself
        # unexplained (6-27%)
        side = scan_side(G)
        raise _fail("too_little_data" if side >= p.min_side_fraction else "not_a_face",
                    f"only {frac:.0%} of the reference face matches the scan within "
                    f"{p.face_inlier_distance} mm (need {p.min_inlier_fraction:.0%}; "
                    f"RMS {rms:.2f} mm; the reference explains {side:.0%} of the scan "
                    f"under it): too little of "
                    + ("the face to register" if side >= p.min_side_fraction else
                       "a face to register"))
    return frac, inner_frac, rms


def _global_sample(ref, p, rng):
    """Reference vertex ids for the global stages (sorted): ``inner_fraction`` of
    them from the inner face (within ``inner_radius`` mm of the inner-51
    landmarks: eyes, nose, mouth, which pin the pose), the rest from anywhere;
    and the inner-face mask (V,) bool (start poses are ranked on it)."""
    n = min(p.global_points, len(ref.vertices))
    inner = ref.derived(("landmarks.inner", p.inner_radius), lambda r: np.flatnonzero(
        cKDTree(r.vertices[r.landmarks[17:]]).query(r.vertices)[0] <= p.inner_radius))
    k = min(int(round(p.inner_fraction * n)), len(inner))
    a = rng.choice(inner, k, replace=False)
    rest = np.setdiff1d(np.arange(len(ref.vertices)), a)
    b = rng.choice(rest, n - k, replace=False)
    mask = np.zeros(len(ref.vertices), bool)
    mask[inner] = True
    return np.sort(np.r_[a, b]), mask


def _affine_sample(n_vertices, inner_mask, p):
    """Reference vertex ids (sorted) for the affine stage: ``affine_points`` of them,
    ``affine_inner_fraction`` from the inner face (``inner_mask`` (V,) bool), drawn
    from their own random stream (``seed + 1``)."""
    rng = np.random.default_rng(p.seed + 1)
    n = min(p.affine_points, n_vertices)
    inner = np.flatnonzero(inner_mask)
    k = min(int(round(p.affine_inner_fraction * n)), len(inner))
    a = rng.choice(inner, k, replace=False)
    rest = np.setdiff1d(np.arange(n_vertices), a)
    b = rng.choice(rest, n - k, replace=False)
    return np.sort(np.r_[a, b])
