"""Pose of the model on a scan from a piece of a face (DESIGN.md §2.7 fit, item 3 of
issue 13): hypotheses, each refined by the surface fit and ranked.

Where the landmark stage fails or gives an implausible pose (scale, χ², loose fit),
the pose is searched with the model's mean face: the scan (or the piece of a face it
holds) is matched against patches of the mean face around anchors spread over it —
the scan's vector-area normal onto the patch's mean normal (the outward one when the
scan's winding is known, :func:`._surface.outward_orientation`, else both), rolls
about it, centroid onto the patch centroid, at the model's size — every hypothesis is
scored by a truncated point-to-plane residual of the scan points against the mean
face, the best overall and the best of every scan seed are polished together by a few
rigid point-to-plane ICP steps (batched over the hypotheses), the best distinct ones
are refined by :func:`._surface.surface_fit`, and the
results are ranked by :func:`hypothesis_score`: robust residual of the scan and prior
plausibility (χ² of the parameters, log-scale prior).
"""
from dataclasses import dataclass, replace

import numpy as np

from stages.geometry.icp import rotation_from_vector, rotations_from_vectors
from stages.geometry.mesh import vertex_normals
from stages.geometry.nearest import KDTree
from stages.geometry.procrustes import invert_similarity

from ._surface import SurfaceFitParams, _pose_face, refine, robust_scale_rows, surface_fit


@dataclass(frozen=True)
class PoseSearchParams:
    """Parameters of :func:`search_pose`.

    n_anchors : int         anchors on the mean face (farthest-point spread)
    n_seeds : int           patches of the scan (farthest-point spread seeds)
    patch_mm : float        radius of the scan's and the mean face's patches
    n_rolls : int           rolls about the patch normal per seed, anchor and orientation
    search_points : int     scan points that score a hypothesis
    n_polish : int          best hypotheses polished by rigid ICP
    per_seed_polish : int   and the best of each scan seed's
    polish_iterations : int
    n_refine : int          distinct polished hypotheses refined by the surface fit's
                            first ``quick_levels`` levels
    quick_levels : int      levels of that quick refinement
    n_full : int            best quick ones refined by the remaining levels
    score_sigma_mm : float  σ₀ of the truncated residual of the coarse search
    score_cap : float       truncation τ (in σ₀) of a point's score; unmatched points count τ²
    rank_sigma_mm : float   σ₀ of :func:`hypothesis_score` (a face placed right fits its
                            scan to the noise and the model's error, ~0.5 mm; one placed
                            on the side of a head or a neck only loosely)
    distinct_mm : float     hypotheses whose posed mean faces differ by less (RMS) are one
    turn_deg : float        a doubtful landmark start also tried turned by ± this about each
                            axis (:func:`._fit.start_turns`; 0 = not)
    piece_share : float     a plausible landmark fit that measures less of the face holds a
                            piece of it, which can fit closely in more than one place
    piece_shift_mm : float  such a start also tried moved by ± this along the face's
                            left-right axis (:func:`._fit.start_shifts`; 0 = not): a half
                            face the landmark stage took for a whole face turned 21° and
                            moved 33 mm fitted plausibly 20 mm off
    """

    n_anchors: int = 24
    n_seeds: int = 16
    patch_mm: float = 30.0
    n_rolls: int = 8
    search_points: int = 200
    n_polish: int = 24
    per_seed_polish: int = 16
    polish_iterations: int = 8
    n_refine: int = 6
    quick_levels: int = 2
    n_full: int = 2
    score_sigma_mm: float = 1.0
    score_cap: float = 3.0
    rank_sigma_mm: float = 0.5
    distinct_mm: float = 8.0
    turn_deg: float = 30.0
    piece_share: float = 0.5
    piece_shift_mm: float = 30.0


def _farthest_points(points, k, seed=0):
    """Indices (k,) of a farthest-point sample of points (n, 3)."""
    rng = np.random.default_rng(seed)
    idx = [int(rng.integers(len(points)))]
    d = np.linalg.norm(points - points[idx[0]], axis=1)
    for _ in range(1, min(k, len(points))):
        i = int(np.argmax(d))
        idx.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.array(idx)


def _rotation_between(a, b):
    """Rotation (3, 3) taking unit a onto unit b (the shortest arc)."""
    v = np.cross(a, b)
    c = float(a @ b)
    sn = np.linalg.norm(v)
    if sn < 1e-9:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, np.eye(3)[np.argmin(np.abs(a))])
        return rotation_from_vector(axis / np.linalg.norm(axis) * np.pi)
    return rotation_from_vector(v / sn * np.arctan2(sn, c))


def _score_points(tree, normals, border, pts, cap_mm, sigma, tau, pts_normals=None):
    """Truncated point-to-plane cost (n,) of points (n, 3) against a surface given by
    its vertices' KDTree, normals and border mask (model frame). With ``pts_normals``
    (n, 3) (an oriented scan's outward normals in the model frame) a point whose normal
    faces away from the surface's is unmatched: the model would sit inside out."""
    d, k = tree.query(pts, distance_upper_bound=cap_mm)
    ok = np.isfinite(d)
    k = np.where(ok, k, 0)
    ok &= ~border[k]
    if pts_normals is not None:
        ok &= np.einsum("ij,ij->i", normals[k], pts_normals) > 0.0
    r = np.einsum("ij,ij->i", normals[k], pts - tree.data[k])
    e = np.minimum((r / sigma) ** 2, tau * tau)
    return np.where(ok, e, tau * tau), ok, k, r


def hypothesis_score(ms, scan, fit, scan_ids, params=PoseSearchParams(),
                     data_weight=SurfaceFitParams.data_weight, scale_sd=SurfaceFitParams.scale_sd):
    """Rank value of a refined hypothesis (lower is better).

    ν V / n Σ_i min(r_i²/σ₀², τ²) + ‖z‖² + (log s / σ_s)²: the scan points ``scan_ids``
    against the fitted face (unmatched or on its border: τ²), as the surface fit weighs
    its data, plus the prior. Returns (score, dict of its parts)."""
    s, R, t = fit.pose
    si, Ri, ti = invert_similarity(s, R, t)
    face = ms.face(fit.z)
    pts = si * scan.vertices[scan_ids] @ Ri.T + ti             # scan -> model frame
    tree = KDTree(face)
    nrm = vertex_normals(face, ms.triangles)
    e, ok, _, _ = _score_points(tree, nrm, ms.border, pts, params.score_cap * params.rank_sigma_mm
                                * 3, params.rank_sigma_mm / s, params.score_cap,
                                scan.normals[scan_ids] @ Ri.T if scan.oriented else None)
    data = data_weight * len(face) / max(len(scan_ids), 1) * float(e.sum())
    prior = fit.chi2 + (np.log(s) / scale_sd) ** 2
    return data + prior, dict(data=data, chi2=fit.chi2, log_scale=float(np.log(s)),
                              explained=float(np.mean(e < 1.0)))


def _polish(tree, normals, border, pts, Rs, ts, n_iter, cap, pts_normals=None):
    """Rigid point-to-plane ICP of pts (n, 3) (scan) onto the mean face for H poses at
    once: x -> R_h x + t_h, Rs (H, 3, 3), ts (H, 3); robust weights per hypothesis
    (:func:`._surface.robust_scale_rows`). ``pts_normals``: an oriented scan's normals, matches
    facing away are dropped. Returns the polished Rs, ts."""
    Rs, ts = np.array(Rs, float), np.array(ts, float)
    H, n = len(Rs), len(pts)
    live = np.ones(H, bool)
    for _ in range(n_iter):
        x = np.einsum("hab,nb->hna", Rs, pts) + ts[:, None]
        d, k = tree.query(x.reshape(-1, 3), distance_upper_bound=cap)
        ok = np.isfinite(d)
        k = np.where(ok, k, 0)
        ok &= ~border[k]
        nk = normals[k].reshape(H, n, 3)
        ok = ok.reshape(H, n)
        if pts_normals is not None:
            ok &= np.einsum("hna,hab,nb->hn", nk, Rs, pts_normals) > 0.0
        live &= ok.sum(1) >= 10
        if not live.any():
            break
        r = np.where(ok, np.einsum("hna,hna->hn", nk, x - tree.data[k].reshape(H, n, 3)), 0.0)
        _, w, _ = robust_scale_rows(r, ok, cap, 0.3, 10)
        c = np.einsum("hn,hna->ha", ok, x) / np.maximum(ok.sum(1), 1)[:, None]
        J = np.concatenate([nk, np.cross(x - c[:, None], nk)], axis=2)        # (H, n, 6)
        A = np.einsum("hni,hn,hnj->hij", J, w, J) + 1e-6 * np.eye(6)
        dlt = np.linalg.solve(A, -np.einsum("hni,hn->hi", J, w * r)[..., None])[..., 0]
        dlt[~live] = 0.0
        Rd = rotations_from_vectors(dlt[:, 3:])
        ts = np.einsum("hab,hb->ha", Rd, ts - c) + c + dlt[:, :3]
        Rs = Rd @ Rs
    return Rs, ts


def search_pose(ms, scan, params=PoseSearchParams(), fit_params=SurfaceFitParams(),
                extra=(), known=()):
    """Model-based pose hypotheses for a scan that holds (a piece of) a face.

    Parameters
    ----------
    ms : ModelSurface
    scan : ScanSurface
    extra : iterable of (name, (s, R, t), z or None)  further starts (e.g. the landmark
        stage's pose), refined and ranked with the others
    known : iterable of (V, 3) float  posed faces of hypotheses refined already: a start
        whose first level lands within ``distinct_mm`` (RMS) of one is not refined further
    Returns
    -------
    list of dict (best first): name, fit (SurfaceFit), score, parts
    """
    rng = np.random.default_rng(fit_params.seed)
    sv, sn = scan.vertices, scan.normals
    usable = np.flatnonzero(~scan.border)
    if len(usable) < 10:
        usable = np.arange(len(sv))
    sub = usable[rng.choice(len(usable), min(params.search_points, len(usable)), replace=False)]
    mean = ms.mean
    mn = vertex_normals(mean, ms.triangles)
    interior = np.flatnonzero(~ms.border)
    anchors = interior[_farthest_points(mean[interior], params.n_anchors)]
    tree = KDTree(mean)
    # scan seeds: the scan may hold much more than the face (hair, neck) or only a piece
    # of it; each seed's patch (radius patch_mm) is matched against the anchors' patches
    seeds = usable[_farthest_points(sv[usable], params.n_seeds, fit_params.seed)]
    scan_tree = KDTree(sv[usable])
    apatch = []
    for a in anchors:
        near = np.linalg.norm(mean - mean[a], axis=1) < params.patch_mm
        na = mn[near].sum(0)
        apatch.append((na / max(np.linalg.norm(na), 1e-12), mean[near].mean(0)))
    cands, seed_of = [], []
    for sd in seeds:
        ids = usable[scan_tree.query(sv[sd][None], k=min(400, len(usable)))[1].reshape(-1)]
        ids = ids[np.linalg.norm(sv[ids] - sv[sd], axis=1) < params.patch_mm]
        if len(ids) < 10:
            continue
        vs = sn[ids].sum(0)
        view = vs / max(np.linalg.norm(vs), 1e-12)
        c_scan = sv[ids].mean(0)
        for na, ca in apatch:
            for sign in ((1.0,) if scan.oriented else (1.0, -1.0)):   # outward known?
                R0 = _rotation_between(sign * view, na)          # scan -> model
                for roll in np.linspace(0, 2 * np.pi, params.n_rolls, endpoint=False):
                    R = rotation_from_vector(na * roll) @ R0
                    cands.append((R, ca - c_scan @ R.T))
                    seed_of.append(sd)
    Rs = np.array([c[0] for c in cands])
    ts = np.array([c[1] for c in cands])
    X = np.einsum("hab,nb->hna", Rs, sv[sub]) + ts[:, None]
    cap = 3 * params.score_cap * params.score_sigma_mm * 3
    NX = np.einsum("hab,nb->hna", Rs, sn[sub]).reshape(-1, 3) if scan.oriented else None
    e, _, _, _ = _score_points(tree, mn, ms.border, X.reshape(-1, 3), cap,
                               3 * params.score_sigma_mm, params.score_cap, NX)
    e = e.reshape(len(cands), -1).mean(1)
    # polished: the best overall and the best of every scan seed (a piece of a face far
    # from the scan's bulk, e.g. half a face beside a head, has its right pose among
    # its own seeds' best, not among the best of the whole scan)
    seed_of = np.asarray(seed_of)
    best = set(np.argsort(e, kind="stable")[:params.n_polish].tolist())
    for sd in np.unique(seed_of):
        ids = np.flatnonzero(seed_of == sd)
        best.update(ids[np.argsort(e[ids], kind="stable")[:params.per_seed_polish]].tolist())
    best = np.array(sorted(best))
    nsub = sn[sub] if scan.oriented else None
    PR, PT = _polish(tree, mn, ms.border, sv[sub], Rs[best], ts[best], params.polish_iterations,
                     15.0, nsub)
    x = np.einsum("hab,nb->hna", PR, sv[sub]) + PT[:, None]
    NP = None if nsub is None else np.einsum("hab,nb->hna", PR, nsub).reshape(-1, 3)
    sc, _, _, _ = _score_points(tree, mn, ms.border, x.reshape(-1, 3), cap,
                                params.score_sigma_mm * 2, params.score_cap, NP)
    sc = sc.reshape(len(best), -1).mean(1)
    polished = sorted(zip(sc.tolist(), PR, PT), key=lambda p: p[0])
    chosen = []
    for sc, R, t in polished:
        pose = invert_similarity(1.0, R, t)                    # model -> scan
        face = pose[0] * mean @ pose[1].T + pose[2]
        if all(np.sqrt(np.mean(np.sum((face - f) ** 2, 1))) > params.distinct_mm
               for _, f, _ in chosen):
            chosen.append((sc, face, pose))
        if len(chosen) >= params.n_refine:
            break
    starts = [(f"search {i + 1}", p, None) for i, (_, _, p) in enumerate(chosen)]
    return rank_starts(ms, scan, list(extra) + starts, params, fit_params, known)


def rank_starts(ms, scan, starts, params=PoseSearchParams(), fit_params=SurfaceFitParams(),
                known=()):
    """Starts (name, (s, R, t), z or None) refined coarse to fine and ranked by
    :func:`hypothesis_score`: every start through the surface fit's first level, those that
    land within ``distinct_mm`` (RMS) of an earlier one or of a ``known`` face (V, 3) are
    dropped, the rest through the first ``quick_levels``, the best ``n_full`` through the
    rest. Returns list of dict (best first): name, fit (SurfaceFit), score, parts."""
    rng = np.random.default_rng(fit_params.seed)
    usable = np.flatnonzero(~scan.border)
    if len(usable) < 10:
        usable = np.arange(len(scan.vertices))
    rng.choice(len(usable), min(params.search_points, len(usable)), replace=False)   # search's
    score_ids = usable[rng.choice(len(usable), min(3000, len(usable)), replace=False)]

    def refined(name, pose, z, levels):
        fit = surface_fit(ms, scan, pose, z, replace(fit_params, levels=levels))
        score, parts = hypothesis_score(ms, scan, fit, score_ids, params, fit_params.data_weight,
                                        fit_params.scale_sd)
        return dict(name=name, fit=fit, score=float(score), parts=parts)

    # every start through the first level; those that land where an earlier one (or a
    # ``known`` face) did are dropped (a turned landmark start often turns back); the rest
    # through the first levels, the best ones through the rest (coarse to fine)
    quick, rest = fit_params.levels[:params.quick_levels], fit_params.levels[params.quick_levels:]
    kept, faces = [], [np.asarray(f) for f in known]
    for name, pose, z in starts:
        pose, z, _ = refine(ms, scan, pose, z, replace(fit_params, levels=quick[:1]))
        face = _pose_face(ms, pose, z)
        if all(np.sqrt(np.mean(np.sum((face - f) ** 2, 1))) > params.distinct_mm for f in faces):
            kept.append((name, pose, z))
            faces.append(face)
    out = sorted((refined(name, pose, z, quick[1:] or quick) for name, pose, z in kept),
                 key=lambda h: h["score"])
    if rest:
        out[:params.n_full] = [refined(h["name"], h["fit"].pose, h["fit"].z, rest)
                               for h in out[:params.n_full]]
    out.sort(key=lambda h: h["score"])
    return out
