"""Fit of the model (DESIGN.md §2.7 fit): to a registered face by projection,
W = [P_k⁺ (m_k − φ_k)] of the face aligned to the model frame (:func:`fit`), and to a
scan's surface, pose + parameters from the landmark start or a pose search
(:func:`fit_scan`)."""
from dataclasses import dataclass, replace

import numpy as np

from stages.model import pca
from stages.errors import InputError, ScanError
from stages.geometry.icp import rotation_from_vector
from stages.geometry.mesh import face_normals, vertex_normals
from stages.geometry.procrustes import apply_similarity, invert_similarity, similarity_procrustes

from ._basis import ModelBasis, _check_face, model_basis, prior_root
from ._pose import PoseSearchParams, hypothesis_score, rank_starts, search_pose
from ._repair import repair
from ._surface import ModelSurface, ScanSurface, SurfaceFitParams, surface_fit


@dataclass(frozen=True, eq=False)
class FitResult:
    """Result of :func:`fit`.

    Attributes
    ----------
    params : (c, K) float, mm        W = [P_k⁺ (m_k − φ_k)] of the aligned face
    variances : (c, K) float, mm²    the model's σ²_k beside them
    reconstruction : (V, 3) float    model face φ + P w, blended, in the scan frame (mm)
    aligned : (V, 3) float           the face that was projected (model frame, mm)
    transform : (s, R, t)            similarity scan frame -> model frame
    residual : (V,) float, mm        |reconstruction − registered| (NaN where invalid)
    rms : float, mm                  RMS of residual over valid vertices
    filled : (V,) bool               vertices filled by the model before projecting
    """

    params: np.ndarray
    variances: np.ndarray
    reconstruction: np.ndarray
    aligned: np.ndarray
    transform: tuple
    residual: np.ndarray
    rms: float
    filled: np.ndarray


def fit(model, registered, valid=None, *, basis=None, prior_cov=None):
    """Fit the model to a registered face (paper §3; DESIGN.md §2.7 fit).

    The face is similarity-aligned to the model mean on its valid vertices
    (as the training faces were), missing vertices (if any) are filled by
    :func:`repair` (the model itself, DESIGN.md §2.5.2), and the aligned face is
    projected: W[:, k] = P_kᵀ (m_k − φ_k) (:func:`stages.model.pca.project`).
    Reconstruction g_k = φ_k + P_k w_k, blended, is returned in the scan frame.

    Parameters
    ----------
    model : RegionalModel
    registered : (V, 3) float, mm, scan frame
    valid : (V,) bool, optional (default: all finite vertices)
    prior_cov : (cK, cK) float, optional, mm² — prior of the fill (see :func:`repair`)
    Returns
    -------
    FitResult
    """
    x, valid = _check_face(model, registered, valid, "registered face")
    mean = pca.reconstruct(model, np.zeros((model.n_components, model.n_regions)))
    filled = ~valid
    if filled.any():
        rep = repair(model, x, valid, keep_measured=False, basis=basis, prior_cov=prior_cov)
        x = np.where(valid[:, None], x, rep.model_face)
    T = similarity_procrustes(x[valid], mean[valid])
    aligned = apply_similarity(x, *T)
    W = pca.project(model, aligned)
    recon = apply_similarity(pca.reconstruct(model, W), *invert_similarity(*T))
    res = np.linalg.norm(recon - np.asarray(registered, float), axis=1)
    res[~valid] = np.nan
    c = W.shape[0]
    var = np.stack([np.asarray(v[:c], float) for v in model.variances], axis=1)
    return FitResult(W, var, recon, aligned, T, res, float(np.sqrt(np.nanmean(res ** 2))),
                     filled)




# ---------------------------------------------------------------------------
# fit of a scan's surface (DESIGN.md §2.7 fit: pose + parameters on the surface)

SCALE_RANGE = (0.75, 1.33)   # plausible scale of the model in a scan (model frame = reference size)
MIN_P = 1e-6                 # χ² upper-tail probability below which parameters are implausible
MAX_SIGMA_MM = 1.0           # robust inlier scale above which the face does not sit on the scan
MIN_INLIER_SHARE = 0.8       # least share of inlier residuals of a face that sits on its scan
LANDMARK_MARGIN = 0.03       # share of the score any other hypothesis must gain over the landmark pose
MIN_FACE_SHARE = 0.05        # least share of the face a scan must measure
DOUBT_P = 1e-3               # a plausible landmark start with a χ² p below this is searched beside


@dataclass(frozen=True, eq=False)
class ScanFit:
    """Result of :func:`fit_scan`.

    Attributes
    ----------
    face : (V, 3) float, mm       the model face in the scan frame
    params : (c, K) float, mm     W
    pose : (s, R, t)              similarity model frame -> scan frame
    measured : (V,) bool          vertices the scan measures (inlier matches)
    surface : SurfaceFit          the chosen refined hypothesis
    chosen : str                  its name ('landmarks' or 'search k')
    hypotheses : list of dict     every hypothesis tried, best first: name, score, data,
                                  chi2, p, scale, robust_rms_mm, measured_share
    plausible_start : bool or None  whether the landmark start was plausible (None: none given)
    """

    face: np.ndarray
    params: np.ndarray
    pose: tuple
    measured: np.ndarray
    surface: object
    chosen: str
    hypotheses: list
    plausible_start: object


def plausible(fit):
    """Whether a refined pose is plausible: scale in SCALE_RANGE, χ² p ≥ MIN_P under the
    model's prior, a robust inlier scale ≤ MAX_SIGMA_MM (a face placed right fits its
    scan to the noise and the model's error, 0.3–0.8 mm on held-out scans; one placed on
    the side of a head or a neck only loosely, 1.1–2.4 mm) and an inlier share ≥
    MIN_INLIER_SHARE (0.89–1.0 on every plausible start placed right among the 73
    landmark starts of 78 held-out scans of every profile; 0.71 on a piece of a face
    fitted 15 mm off, whose σ and p looked right). A held-out face with an expression is
    unusual under a neutral model (p ~1e-5), not misplaced."""
    return bool(SCALE_RANGE[0] <= fit.pose[0] <= SCALE_RANGE[1] and fit.p >= MIN_P
                and fit.sigma <= MAX_SIGMA_MM and fit.inlier_share >= MIN_INLIER_SHARE)


def start_turns(ms, pose, turn_deg):
    """Starts (name, (s, R, t), None) near a doubtful landmark pose (s, R, t): the posed mean
    face turned by ±``turn_deg`` about each axis of the scan's frame through its centroid
    (a landmark stage misled by a piece of a face is often a turn of the head away)."""
    if turn_deg <= 0:
        return []
    s, R, t = pose
    c = s * ms.mean.mean(0) @ R.T + t
    out = []
    for k, axis in enumerate("xyz"):
        for sign in (1.0, -1.0):
            Rd = rotation_from_vector(np.eye(3)[k] * sign * np.radians(turn_deg))
            out.append((f"landmarks turned {'+' if sign > 0 else '-'}{turn_deg:g} deg about {axis}",
                        (s, Rd @ R, Rd @ (t - c) + c), None))
    return out


def start_shifts(pose, shift_mm):
    """Starts (name, (s, R, t), None) beside a landmark pose (s, R, t) model -> scan: the
    model moved by ±``shift_mm`` along its frame's x axis (the face's left-right), for a
    piece of a face that fits closely in more than one place (one side of a face matched
    to the middle or to the other side). x -> s R (x + d) + t."""
    if shift_mm <= 0:
        return []
    s, R, t = pose
    return [(f"landmarks shifted {sign * shift_mm:+g} mm sideways",
             (s, R, t + s * (R @ np.array([sign * shift_mm, 0.0, 0.0]))), None)
            for sign in (1.0, -1.0)]


def _summary(name, fit, score, parts):
    return dict(name=name, score=float(score), data=float(parts["data"]), chi2=fit.chi2,
                p=fit.p, scale=float(fit.pose[0]), robust_rms_mm=fit.robust_rms,
                sigma_mm=fit.sigma, measured_share=float(fit.measured.mean()),
                scan_used=fit.scan_used)


def _check_scan(vertices, faces):
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(v) < 30 or len(f) < 30 or not np.isfinite(v).all():
        raise ScanError("fit", "too_little_data",
                        f"the scan has {len(v)} vertices and {len(f)} triangles; a surface fit "
                        "needs a meshed piece of a face")
    n, area = face_normals(v, f)
    M = (n * area[:, None]).T @ n / max(area.sum(), 1e-12)
    ev = np.linalg.eigvalsh(M)
    if ev[1] < 2e-3:
        raise ScanError("fit", "not_a_face",
                        f"the scan is flat (normal spread {ev[1]:.1e}): no face to fit")
    return v, f


POSE_MODEL_MIN_KEEP = 0.8     # least share of the placed fit's measured vertices the pose model keeps


def _fit_with_pose_model(model, v, f, start, mb, prior_cov, search, params, search_params,
                         pose_model, model_error=None):
    """:func:`fit_scan` with ``pose_model``: placed by ``model`` (start, search, ranking),
    the pose refined by the larger model from there (its levels with shape), and
    ``model``'s parameters fitted at that pose, held. The refined pose is kept only when
    the larger model still measures at least POSE_MODEL_MIN_KEEP of the vertices the
    placed fit measured (a model free enough to fit a part of the scan closely can slide
    off the rest of it)."""
    big, big_cov = pose_model
    bb = big if isinstance(big, ModelBasis) else model_basis(big)
    if bb.mean.shape != mb.mean.shape:
        raise InputError(f"the pose model has {len(bb.mean)} vertices, the model "
                         f"{len(mb.mean)}: it must be a model of the same topology")
    placed = fit_scan(model, v, f, start, basis=mb, prior_cov=prior_cov, search=search,
                      params=params, search_params=search_params)
    scan = ScanSurface(v, f)
    ms_big = ModelSurface(bb, prior_root(bb, big_cov), model.faces)
    levels = tuple(lv for lv in params.levels if lv.shape) or params.levels
    refined = surface_fit(ms_big, scan, placed.pose, None, replace(params, levels=levels))
    if refined.measured.sum() < POSE_MODEL_MIN_KEEP * placed.measured.sum():
        return placed
    ms = ModelSurface(mb, prior_root(mb, prior_cov), model.faces, model_error)
    best = surface_fit(ms, scan, refined.pose, None, replace(params, fix_pose=True))
    return ScanFit(face=best.face, params=best.params, pose=best.pose, measured=best.measured,
                   surface=best, chosen=placed.chosen + " (pose by the pose model)",
                   hypotheses=placed.hypotheses, plausible_start=placed.plausible_start)


def fit_scan(model, scan_vertices, scan_faces, start=None, *, basis=None, prior_cov=None,
             search="auto", params=None, search_params=None, pose_model=None,
             model_error=None):
    """Fit the model to a scan's surface: pose + 5×5 parameters (DESIGN.md §2.7 fit).

    The start is the landmark stage's pose (``start`` = (s, R, t) model -> scan, with
    optional whitened parameters: ``((s, R, t), z)``); the surface fit
    (:func:`._surface.surface_fit`) refines it, and when there is none, or its result
    is implausible (:func:`plausible`) or doubtful (χ² p < DOUBT_P), or ``search='always'``,
    the model-based pose search (:func:`._pose.search_pose`) adds hypotheses from the
    scan's shape; else, when the start's fit measures less than
    ``search_params.piece_share`` of the face (a piece, which can fit closely in more than
    one place), the start moved sideways (:func:`start_shifts`) is tried beside it. All are
    ranked by :func:`._pose.hypothesis_score`; the landmark pose wins unless beaten by
    LANDMARK_MARGIN.

    Parameters
    ----------
    model : RegionalModel
    scan_vertices : (n, 3) float, mm;  scan_faces : (m, 3) int
    start : ((s, R, t), z or None) or None
    basis : ModelBasis, optional;  prior_cov : (cK, cK) float, optional, mm²
    search : {'auto', 'always', 'never'}
    pose_model : (RegionalModel or ModelBasis, prior_cov or None), optional
        A larger model of the same faces (more components per region, or a global one)
        that refines the pose: ``model`` places the face (start, search, ranking), the
        larger model refines the pose from there, and ``model``'s parameters are fitted
        at that pose, held (``SurfaceFitParams.fix_pose``; :func:`_fit_with_pose_model`).
        On a piece of a face the pose and the shape trade off: a model that cannot
        follow the piece's shape fits it better slid a few mm and turned (at the true
        pose the 5×5 model leaves a 0.6–1.2 mm residual on a 20–30% piece, slid
        0.45 mm); a model that can follow it leaves the pose where it is.
    model_error : (V,) float, mm², optional
        The variance ``model`` cannot explain per vertex (:class:`._surface.ModelSurface`
        ``error_var``; :func:`._basis.residual_variance`): the data term leans on the
        parts of the face the model follows. With ``pose_model`` it weighs the final
        fit at the held pose.
    Returns
    -------
    ScanFit
    Raises
    ------
    ScanError  ``too_little_data`` (no meshed scan, or < MIN_FACE_SHARE of the face
    measured by the best hypothesis), ``not_a_face`` (a flat scan)
    """
    if search not in ("auto", "always", "never"):
        raise InputError(f"search must be auto, always or never, not {search!r}")
    v, f = _check_scan(scan_vertices, scan_faces)
    params = SurfaceFitParams() if params is None else params
    search_params = PoseSearchParams() if search_params is None else search_params
    mb = model_basis(model) if basis is None else basis
    if pose_model is not None:
        return _fit_with_pose_model(model, v, f, start, mb, prior_cov, search, params,
                                    search_params, pose_model, model_error)
    ms = ModelSurface(mb, prior_root(mb, prior_cov), model.faces, model_error)
    scan = ScanSurface(v, f)
    hyps, ok_start = [], None
    if start is not None:
        pose, z = start
        sf = surface_fit(ms, scan, pose, z, params)
        rng = np.random.default_rng(params.seed)
        usable = np.flatnonzero(~scan.border)
        ids = usable[rng.choice(len(usable), min(3000, len(usable)), replace=False)]
        score, parts = hypothesis_score(ms, scan, sf, ids, search_params, params.data_weight,
                                        params.scale_sd)
        hyps.append(dict(name="landmarks", fit=sf, score=float(score), parts=parts))
        ok_start = plausible(sf)
        # a plausible start that is unusual under the prior is searched beside (it keeps
        # its margin): a half face the landmark stage took for a whole face turned 21 deg
        # and shifted 33 mm fitted at σ 0.93 mm, p 2.6e-4 (the faces placed right on the
        # repair benchmark: p >= 0.03 with the global-50 application model)
        doubtful = ok_start and sf.p < DOUBT_P
    if search == "always" or (search == "auto" and (not ok_start or doubtful)):
        turned = [] if start is None else start_turns(ms, start[0], search_params.turn_deg)
        hyps += search_pose(ms, scan, search_params, params, extra=turned,
                            known=[h["fit"].face for h in hyps])
    elif search == "auto" and hyps[0]["fit"].measured.mean() < search_params.piece_share:
        # a piece of a face: the landmark pose moved sideways, ranked with it
        hyps += rank_starts(ms, scan, start_shifts(start[0], search_params.piece_shift_mm),
                            search_params, params, known=[hyps[0]["fit"].face])
    if len(hyps) > 1:
        # ranked by score: it holds the prior (χ², log-scale); plausibility only decides
        # whether to search (a strict χ² cut would drop a right but unusual face). The
        # landmark stage's pose is evidence of its own: any other hypothesis (searched, or
        # the landmark pose turned) wins over it only by a margin (on 80% corrupted data a
        # wrong place can score as well: a turn that put the face 33 mm off scored 0.7%
        # better; turns that fixed a misplaced start gained 9-63%)
        hyps.sort(key=lambda h: h["score"])
        lm = [h for h in hyps if h["name"] == "landmarks"]
        if lm and hyps[0] is not lm[0] and \
                hyps[0]["score"] > (1.0 - LANDMARK_MARGIN) * lm[0]["score"]:
            hyps.remove(lm[0])
            hyps.insert(0, lm[0])
    if not hyps:
        raise ScanError("fit", "no_start", "no start pose: the landmark stage gave none and "
                        "the pose search is off")
    best = hyps[0]["fit"]
    share = float(best.measured.mean())
    if share < MIN_FACE_SHARE:
        raise ScanError("fit", "too_little_data",
                        f"the best model fit measures {100 * share:.1f}% of the face on the scan "
                        f"(at least {100 * MIN_FACE_SHARE:.0f}% needed)")
    return ScanFit(face=best.face, params=best.params, pose=best.pose, measured=best.measured,
                   surface=best, chosen=hyps[0]["name"],
                   hypotheses=[_summary(h["name"], h["fit"], h["score"], h["parts"]) for h in hyps],
                   plausible_start=ok_start)


# ---------------------------------------------------------------------------
# a training face in the model's correspondence (the application model's build)

def resurface(mb, face, valid, triangles, beta=1.0, trim=3.0, trim_min_mm=1.0, rounds=2):
    """A registered face moved into the correspondence of a model: the point-to-plane fit
    of the model g = φ + B w to the face's valid vertices m_i along the model's normals
    n_i (of the mean face, then of the last fit: a noisy face's own normals are not
    trusted), w = argmin Σ_i (n_iᵀ(φ_i + B_i w − m_i))² + β ‖w / σ‖², residuals beyond
    max(``trim`` · 1.4826 MAD, ``trim_min_mm``) left out, ``rounds`` times; then each kept
    vertex is the model face's vertex moved along n_i onto the face's tangent plane,
    g_i + n_i n_iᵀ(m_i − g_i), every other vertex the model face g_i.

    A registration slides along the surface (1.5 mm median, 8 mm at p99 on realistic
    scans) and has a heavy tail along the normal (p99 2.7 mm): the slide is free for a
    point-to-plane fit but, with the fills of the missing vertices, costs a larger model
    much of what it can explain (benchmarks/repair.py --control). The scan says where
    the surface is, not which point of it is vertex i.

    mb : ModelBasis (the descriptor model, model frame); face : (V, 3) mm aligned to the
    model frame; valid : (V,) bool; triangles : (F, 3) int.
    Returns (V, 3) mm and kept (V,) bool."""
    face = np.asarray(face, float)
    ids = np.flatnonzero(np.asarray(valid, bool) & np.isfinite(face).all(1))
    B3 = mb.basis.reshape(len(face), 3, -1)[ids]
    prior = beta / np.maximum(mb.prior_sd ** 2, 1e-12)
    g = mb.mean
    keep = np.ones(len(ids), bool)
    for _ in range(max(rounds, 1)):     # fit, trim the residuals beyond the robust bound
        n = vertex_normals(g, triangles)[ids]
        M = np.einsum("na,nam->nm", n, B3)
        rhs = np.einsum("na,na->n", n, face[ids] - mb.mean[ids])
        w = np.linalg.solve(M[keep].T @ M[keep] + np.diag(prior), M[keep].T @ rhs[keep])
        res = rhs - M @ w
        keep = np.abs(res) <= max(trim * 1.4826 * np.median(np.abs(res[keep])), trim_min_mm)
        g = mb.mean + (mb.basis @ w).reshape(-1, 3)
    n = vertex_normals(g, triangles)
    out = g.copy()
    k = ids[keep]
    out[k] = g[k] + n[k] * np.einsum("na,na->n", n[k], face[k] - g[k])[:, None]
    kept = np.zeros(len(face), bool)
    kept[k] = True
    return out, kept
