"""Landmarks by three-stage ICP of the annotated reference (DESIGN.md §2.2; paper §2 step 1).

The reference (with landmarks p_1..p_68) is moved onto the cleaned scan by

0. an **initial pose** search (:mod:`._start`): the reference's forward direction
   onto the scan's view direction, rolls, yaws and pitches, translations scored
   on a distance field, batched ICP of the best starts, two-sided ranking;
1. **rigid** (similarity) ICP ``T_r`` and
2. **affine** ICP ``T_a`` from the best start, with plausibility checks; an
   implausible fit sends the next-ranked starts through (:mod:`._global`,
   ``max_restarts``); when none is plausible, or the first plausible one explains
   the scan poorly (two-sided score below ``doubt_score``), every start is ranked
   and ``wide_restarts`` more are fitted (those that repeat a start already fitted,
   within ``same_start_mm``, skipped), keeping the best two-sided fit; the score
   counts the reference points that float in the scanner's free space (more than
   ``free_space_mm`` in front of the scan surface along the line of sight) as
   ``free_space_weight`` misfits each: a face shrunk onto the cheek of a turned
   head fits as many points as the right pose, but floats its nose in front;
   a poor (two-sided score below ``turned_score``) or failed answer sends a second
   search with the yaws and pitches of a face turned far from the scanner
   (``turned_search``), the better answer kept;
2b. with a reference that has expression blendshapes (``extras["expression_modes"]``:
   the ICT ones of the built-in template), an **expression prior**: bounded weights
   w of the blendshapes fitted to the scan, the affine refitted on the reference
   deformed by them, the weights again (``expression_rounds``; :mod:`._expression`);
   the landmarks p_i become those of the deformed reference (each vertex offset
   shortened by ``expression_shrink``);
3. a **local affine** ICP ``T_a,i`` per landmark patch, each blended with its
   neighbours' by patch support (:mod:`._local`), from the (deformed) reference.

Then ``q_i = T_a,i · T_a · T_r · p_i``. Correspondences (reference -> scan
nearest vertex) are point-to-plane with distance (multiple of the median),
normal-angle and scan-boundary rejection (:mod:`stages.geometry.icp`); in the local stage
the nearest in (position, ``local_normal_weight`` x normal). The parameters are
documented field by field in :class:`LandmarkParams`.
"""
import dataclasses

import numpy as np

from stages.errors import ScanError

from ._common import STAGE, _check_inputs
from ._expression import (deformed_reference, expression_sample, fit_expression,
                          reference_modes, refit_affine)
from ._global import _affine_sample, choose_fit, doubtful, fit_starts, wide_search
from ._local import blend, local_stage
from ._params import LandmarkParams, LandmarkResult
from ._samples import reference_data
from ._start import ScanSide, best_per_group, rank_starts, scan_frame, start_poses

__all__ = ["find_landmarks", "LandmarkParams", "LandmarkResult", "VERSION", "STAGE"]

VERSION = "13"   # 13: the reference's expression blendshapes as a prior before the local stage


def find_landmarks(vertices, faces, reference, params=LandmarkParams()):
    """Find the reference landmarks on a cleaned scan by three-stage ICP.

    Parameters
    ----------
    vertices : (n, 3) float
        Cleaned scan vertices, mm, any pose.
    faces : (m, 3) int
        Its triangles.
    reference : stages.template.reference.Reference
        The annotated reference (vertices, normals, landmarks, mm); with
        ``extras["expression_modes"]`` (E, V, 3) blendshape displacements (mm) the
        expression prior (stage 2b) runs.
    params : LandmarkParams

    Returns
    -------
    LandmarkResult
        ``q_i = T_a,i · T_a · T_r · p_i`` (DESIGN.md §2.2; p_i of the reference
        deformed by ``expression_weights`` when the prior ran) with residuals,
        confidences and every transform (``affine``: the refitted one).

    Raises
    ------
    ValueError
        Wrong array shapes or dtypes.
    ScanError
        Stage ``landmarks``: ``too_little_data`` (too few vertices, or too small
        a part of the face matched although the fit is good), ``not_a_face``
        (no plausible fit of the reference: residual, inlier fraction, scale or
        stretch out of bounds), ``units`` (scan size far from a face's in mm),
        ``nan``, ``bad_faces``.
    """
    p = params
    v, f = _check_inputs(vertices, faces, reference, p)
    rv = np.asarray(reference.vertices, float)
    rn = np.asarray(reference.normals, float)
    scan = scan_frame(v, f, rv, p)                          # size (units), view direction
    frame, S = reference_data(reference, p)                 # cached per reference
    scan_side = ScanSide(scan, reference, p)
    modes = reference_modes(reference)                      # None: no expression prior
    fit, error = _global_search(scan, rv, rn, frame, S, p, scan_side)   # 0.-2.
    if p.turned_search and (fit is None or fit.score < p.turned_score):
        # 0b. a poor or failed answer: the face may be turned far from the scanner
        fit2, error2 = _global_search(scan, rv, rn, frame, S, _turned(p), scan_side)
        if fit2 is not None and (fit is None or fit2.score > fit.score):
            fit = fit2
        elif fit is None and error.reason != "too_little_data":
            error = error2
    if fit is None:
        raise error
    ref_l, weights, G = reference, (), fit.global_
    if modes is not None and p.expression_iterations > 0:   # 2b. the expression prior
        ref_l, weights, G = _expression_prior(fit, reference, modes, S, p)
        rv, rn = ref_l.vertices, ref_l.normals
    loc = local_stage(fit.rigid, G, fit.target, rv, rn, ref_l, S, p)   # 3.
    Tl, q, res, frac_l = loc.local, loc.landmarks, loc.residual, loc.inlier_fraction
    if p.blend_sigma > 0:                                   # 3b. support-weighted blending
        Tl, q, res, frac_l = blend(loc, fit.target, ref_l, S["geodesic"], p)
    conf = np.clip(frac_l * (1.0 - res / p.residual_cap), 0.0, 1.0)
    return LandmarkResult(
        landmarks=q, residual=res, confidence=conf, rigid=fit.rigid,
        affine=G @ np.linalg.inv(fit.rigid),
        local=Tl, local_used=loc.used, rms=fit.rms, inlier_fraction=fit.inlier_fraction,
        inner_inlier_fraction=fit.inner_inlier_fraction, scale=fit.scale,
        n_iterations=dict(rigid=fit.n_rigid, affine=fit.n_affine, local=loc.n_iterations),
        free_space_fraction=fit.free_space_fraction, expression_weights=weights,
        reference_landmarks=ref_l.landmark_points if weights else None)


def _global_search(scan, rv, rn, frame, S, p, scan_side):
    """Stages 0-2: start search, ranking, the global fits (the wide search when the
    first answer is doubted). Returns (GlobalFit, None) or (None, ScanError)."""
    starts = start_poses(scan, rv, rn, frame, S, p)
    order = best_per_group(starts, p)
    ranked = rank_starts(starts, order, rv, rn, S, p, scan_side)
    fits, errors = fit_starts(ranked[:1 + p.max_restarts], rv, rn, S, p, scan_side,
                              first_only=not p.restart_best)   # 1-2, next starts if implausible
    wide = doubtful(fits, errors, p)
    if wide:                                  # the next hypotheses: every start, ranked
        fits, errors = wide_search(starts, order, ranked, fits, errors, rv, rn, S, p,
                                   scan_side)
    try:
        return choose_fit(fits, errors, p, wide), None
    except ScanError as e:
        return None, e


def _expression_prior(fit, reference, modes, S, p):
    """Stage 2b: the blendshape weights w fitted at G = T_a T_r, then
    (``expression_rounds`` > 1) the affine stage again on the reference deformed by
    them and the weights again, and so on. Returns (the reference deformed by w with
    every vertex offset shortened by ``expression_shrink``, w as a tuple, G)."""
    sel = reference.derived(("landmarks.expression", p.seed, p.expression_points),
                            lambda r: expression_sample(r, p))
    G, ref_l = fit.global_, reference
    asel = (_affine_sample(len(reference.vertices), S["inner"], p)
            if p.affine_inner_fraction >= 0 else S["gsel"])    # as in the affine stage
    for r in range(p.expression_rounds):
        if r:                        # the affine again, on the last round's full deformation
            G = refit_affine(fit.rigid, fit.target,
                             deformed_reference(reference, modes, w), asel, p)
        w = fit_expression(G, fit.target, reference, modes, sel, p)
    # the local stage's reference (with expression_shrink: small offsets dropped)
    ref_l = deformed_reference(reference, modes, w, p.expression_shrink)
    return ref_l, tuple(float(x) for x in w), G


def _turned(p):
    """The parameters of the turned-face start search (``turned_yaws``,
    ``turned_pitches``, ``turned_keep``)."""
    return dataclasses.replace(p, init_yaws=p.turned_yaws, init_pitches=p.turned_pitches,
                               coarse_keep=p.turned_keep)
