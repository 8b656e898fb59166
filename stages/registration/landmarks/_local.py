"""Stage 3 of the landmark stage (DESIGN.md §2.2): a **local affine** ICP
``T_a,i`` per landmark patch ``R_i``.

A patch holds the reference vertices within ``patch_radius`` of p_i along the
reference surface (an upper-lip or upper-lid patch does not reach across the
opening to the lower one, and the blending does not pull lips or lids
together). Each starts from ``T_a T_r`` (the jawline patches from ``T_r``: the
affine, fitted on the inner face, extrapolates badly out there; ``jaw_base``),
Tikhonov-regularised towards the global transform, all 68 solved at once, each
patch point paired with the scan vertex nearest in (position, kappa x normal)
(``local_normal_weight``: oriented correspondences, which slide less along the
surface than the nearest vertex in space); a
local result whose patch residual is worse than the global one is rejected
(identity kept). Then each landmark's affine is blended with its neighbours' by
patch support (``blend_sigma``), so landmarks in holes or on smooth areas follow
well-supported neighbours.
"""
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from stages.geometry import icp
from stages.geometry.nearest import KDTree


@dataclass(frozen=True, eq=False)
class LocalFit:
    """The local stage's affines and the patch statistics (L landmarks, k patch points).

    Attributes
    ----------
    local : (L, 4, 4) float
        T_a,i, relative to G = T_a T_r.
    landmarks : (L, 3) float
        q_i = T_a,i G p_i, scan frame, mm.
    residual, inlier_fraction : (L,) float
        Truncated RMS patch residual (mm) and patch inlier fraction.
    used : (L,) bool
        Whether the landmark's own local fit was kept.
    n_iterations : int
        Local ICP iterations, all passes.
    groups : (k,) int
        Landmark of each point of the last pass's patches.
    points, normals : (k, 3) float
        Those patch points and unit normals moved by G.
    centres : (L, 3) float
        The landmarks moved by G, mm.
    residual_start, inlier_fraction_start : (L,) float
        The same statistics at the patches' base transforms.
    """

    local: np.ndarray
    landmarks: np.ndarray
    residual: np.ndarray
    inlier_fraction: np.ndarray
    used: np.ndarray
    n_iterations: int
    groups: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    centres: np.ndarray
    residual_start: np.ndarray
    inlier_fraction_start: np.ndarray


def _local_options(p):
    """Match options of the local stage (:func:`stages.geometry.icp.match`)."""
    return dict(max_distance=p.local_max_distance,
                k_median=p.local_k_median if p.local_k_median > 0 else np.inf,
                min_cutoff=p.min_cutoff, max_angle_deg=p.max_angle)


def _patch_bases(T_r, G, reference, p):
    """(L, 4, 4) start of each patch relative to G: identity (the global affine), or
    for the jawline with ``jaw_base`` ``rigid`` T_r G^-1 (outside the inner face the
    affine was fitted on, where it extrapolates)."""
    L = len(reference.landmarks)
    base = np.tile(np.eye(4), (L, 1, 1))
    if p.jaw_base == "rigid":
        jaw = np.char.startswith(np.asarray(reference.landmark_names, dtype=str), "jaw")
        base[jaw] = T_r @ np.linalg.inv(G)
    return base


def local_stage(T_r, G, target, rv, rn, reference, S, p):
    """Stage 3: the batched local affine ICP of the patches (optional coarser passes
    ``pre_patch_radii`` first; each pass starts from the previous one and is
    regularised towards it; the last uses ``patch_radius``), then the per-landmark
    choice between the local fit and its base. Returns :class:`LocalFit`."""
    L = len(reference.landmarks)
    lopts = _local_options(p)
    centres = icp.apply_transform(G, reference.landmark_points)
    # the local affines stay relative to G (q_i = T_a,i G p_i)
    base = _patch_bases(T_r, G, reference, p)
    Tl = base.copy()
    it_local = 0
    radii = tuple(p.pre_patch_radii) + (p.patch_radius,)
    for (pid, grp), radius in zip(S["patches"], radii):
        x0 = icp.apply_transform(G, rv[pid])
        xn0 = icp.transform_normals(G, rn[pid])
        x, xn = _move_patches(Tl, grp, x0, xn0)
        c_now = np.einsum("lij,lj->li", Tl[:, :3, :3], centres) + Tl[:, :3, 3]
        # patches with little data (holes, border) are held closer to the start
        lam = p.local_regularization
        if p.coverage_power:
            _, frac_start = _truncated_residual(icp.match(target, x, xn, **lopts), grp, L,
                                                p.residual_cap)
            lam = lam / np.maximum(frac_start, 0.1) ** p.coverage_power
        if p.local_normal_weight > 0:
            Tn, m, it = _oriented_affine_icp(x, xn, target, grp, L, c_now, radius, lam, p)
        else:
            Tn, m, it = icp.grouped_affine_icp(
                x, xn, target, grp, L, centres=c_now, radius=radius,
                regularization=lam, point_weight=p.local_point_weight,
                n_iter=p.local_iterations, tol=p.tol, **lopts)
        Tl = Tn @ Tl
        it_local += it
    # last patches at their base transform and at the local fit, matched in space
    xb0, xbn0 = _move_patches(base, grp, x0, xn0)
    m0 = icp.match(target, xb0, xbn0, **lopts)
    if p.local_normal_weight > 0:
        m = icp.match(target, *_move_patches(Tn, grp, x, xn), **lopts)
    res0, frac0 = _truncated_residual(m0, grp, L, p.residual_cap)
    res1, frac1 = _truncated_residual(m, grp, L, p.residual_cap)
    q_glob = np.einsum("lij,lj->li", base[:, :3, :3], centres) + base[:, :3, 3]
    q_loc = np.einsum("lij,lj->li", Tl[:, :3, :3], centres) + Tl[:, :3, 3]
    shift = np.linalg.norm(q_loc - q_glob, axis=1)
    use = (res1 < res0) & (shift <= p.local_max_shift) & np.isfinite(q_loc).all(1)
    Tl[~use] = base[~use]
    q = np.where(use[:, None], q_loc, q_glob)
    res = np.where(use, res1, res0)
    frac_l = np.where(use, frac1, frac0)
    return LocalFit(local=Tl, landmarks=q, residual=res, inlier_fraction=frac_l, used=use,
                    n_iterations=it_local, groups=grp, points=x0, normals=xn0,
                    centres=centres, residual_start=res0, inlier_fraction_start=frac0)


def _oriented_affine_icp(x, xn, target, groups, L, centres, radius, lam, p):
    """The local stage's batched affine ICP (:func:`stages.geometry.icp.grouped_affine_icp`)
    with *oriented* correspondences (:func:`_oriented_match`): each patch point (k, 3),
    with its unit normal, is paired with the scan vertex nearest in (position,
    kappa * normal) space, kappa = ``local_normal_weight`` mm, instead of the nearest
    in space. On curved parts (lids, brow ridge, lips, nose wings) a point then pairs
    with scan points of the same orientation, which pins the patch along the surface
    where plain nearest vertices let it slide (Rusinkiewicz & Levoy 2001, normal
    compatibility). Returns (T (L, 4, 4), Matches at T, iterations)."""
    tree = _oriented_tree(target, p.local_normal_weight)
    return icp.grouped_affine_icp(
        x, xn, target, groups, L, centres=centres, radius=radius, regularization=lam,
        point_weight=p.local_point_weight, n_iter=p.local_iterations, tol=p.tol,
        matcher=lambda y, yn: _oriented_match(target, tree, y, yn, p))


def _oriented_tree(target, kappa):
    """k-d tree (:mod:`stages.geometry.nearest`, pykdtree: the same nearest points as scipy's
    cKDTree at ~0.6 of its time here) of the scan's vertices and scaled unit normals,
    (n, 6)."""
    return KDTree(np.concatenate([target.vertices, kappa * target.normals], axis=1), dim=6)


def _oriented_match(target, tree, points, normals, p):
    """:class:`stages.geometry.icp.Matches` of points (k, 3) with unit normals (k, 3) to the scan
    vertex nearest in (position, ``local_normal_weight`` * normal); rejected: farther
    than ``local_max_distance`` in space, normals more than ``max_angle`` apart, a scan
    boundary vertex, and (``local_k_median`` > 0) beyond that multiple of the median
    distance."""
    kappa = p.local_normal_weight
    pts = np.asarray(points, float)
    nrm = np.asarray(normals, float)
    ub = float(np.hypot(p.local_max_distance, 2.0 * kappa))
    d6, j = tree.query(np.concatenate([pts, kappa * nrm], axis=1), k=1,
                       distance_upper_bound=ub)
    found = np.isfinite(d6)
    jj = np.where(found, j, 0)
    d = np.where(found, np.linalg.norm(pts - target.vertices[jj], axis=1), np.inf)
    tn = target.normals[jj]
    ok = found & ~target.boundary[jj] & (d <= p.local_max_distance)
    ok &= np.einsum("ij,ij->i", nrm, tn) >= np.cos(np.deg2rad(p.max_angle))
    if p.local_k_median > 0 and ok.any():
        ok &= d <= max(p.local_k_median * float(np.median(d[ok])), p.min_cutoff)
    res = np.einsum("ij,ij->i", pts - target.vertices[jj], tn)
    res[~found] = np.inf
    return icp.Matches(np.where(found, j, len(target.vertices)), d, ok, res)


def blend(loc, target, reference, geodesic, p):
    """Stage 3b: each landmark's local affine becomes the support-weighted average of
    its own and its neighbours' (Gaussian in reference distance, ``blend_sigma``;
    along the surface when ``geodesic`` (L, V) is given): a landmark in a hole (eyes)
    or on a smooth area (brows), whose own patch hardly constrains its fit, takes
    the motion of well-supported neighbours. Support = patch inlier fraction x
    (1 - residual / cap); a rejected local fit (identity = the global transform)
    counts half. Returns (local (L, 4, 4), landmarks (L, 3), residual (L,),
    inlier fraction (L,))."""
    L = len(reference.landmarks)
    use, res, Tl = loc.used, loc.residual, loc.local
    if geodesic is None:
        P = np.asarray(reference.landmark_points, float)
        d2 = ((P[:, None] - P[None]) ** 2).sum(-1)
    else:                                       # along the surface (inf: weight 0)
        d2 = geodesic[:, reference.landmarks] ** 2
    sup = (np.where(use, loc.inlier_fraction, 0.5 * loc.inlier_fraction_start)
           * np.clip(1.0 - res / p.residual_cap, 0.05, 1.0) + 1e-6)
    W = np.exp(-d2 / (2 * p.blend_sigma ** 2)) * sup[None, :]
    W[np.arange(L), np.arange(L)] *= p.blend_self
    W /= W.sum(1, keepdims=True)
    Tl = np.einsum("ij,jab->iab", W, Tl)        # affine combination: still affine
    centres = loc.centres
    q = np.einsum("lij,lj->li", Tl[:, :3, :3], centres) + Tl[:, :3, 3]
    xb, xnb = _move_patches(Tl, loc.groups, loc.points, loc.normals)
    res, frac_l = _truncated_residual(icp.match(target, xb, xnb, **_local_options(p)),
                                      loc.groups, L, p.residual_cap)
    return Tl, q, res, frac_l


def _geodesic_from_landmarks(ref, limit):
    """(L, V) float: shortest-path distance (mm) along the reference's edges from each
    landmark vertex, ``inf`` beyond ``limit``. Holes of the reference (eyes, mouth)
    are not crossed, so an upper-lid or upper-lip patch does not reach the lower one."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    f = np.asarray(ref.faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    w = np.linalg.norm(ref.vertices[e[:, 0]] - ref.vertices[e[:, 1]], axis=1)
    n = len(ref.vertices)
    g = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return dijkstra(g, directed=False, indices=np.asarray(ref.landmarks), limit=limit)


def _patches(ref, radius, max_points, rng, geodesic=None):
    """Patch point ids (reference vertices within ``radius`` mm of each landmark, at
    most ``max_points`` each), sorted by landmark: (ids (k,), groups (k,)).
    ``geodesic`` (L, V) float: measure the radius along the surface (else in space)."""
    if geodesic is None:
        lists = cKDTree(ref.vertices).query_ball_point(ref.landmark_points, radius)
    else:
        lists = [np.flatnonzero(d <= radius) for d in geodesic]
    ids, groups = [], []
    for i, lst in enumerate(lists):
        lst = np.asarray(lst, dtype=np.int64)
        if len(lst) > max_points:
            lst = np.sort(rng.choice(lst, max_points, replace=False))
        elif 0 < len(lst) < max_points:      # equal sizes: batched solves (a few repeats)
            lst = np.sort(np.r_[lst, rng.choice(lst, max_points - len(lst))])
        ids.append(lst)
        groups.append(np.full(len(lst), i))
    return np.concatenate(ids), np.concatenate(groups)


def _move_patches(T, groups, points, normals):
    """Patch points (k, 3) and unit normals moved by their landmark's affine
    T[groups] ((L, 4, 4) float; normals by the inverse transpose, renormalised)."""
    return icp.transform_grouped(T, groups, points, normals)


def _truncated_residual(m, groups, G, cap):
    """Per-group RMS of point-to-plane residuals truncated at cap (rejected = cap)."""
    r2 = np.where(m.inlier, np.minimum(m.residual ** 2, cap ** 2), cap ** 2)
    cnt = np.bincount(groups, minlength=G)
    res = np.sqrt(np.bincount(groups, weights=r2, minlength=G) / np.maximum(cnt, 1))
    frac = np.bincount(groups, weights=m.inlier.astype(float), minlength=G) / np.maximum(cnt, 1)
    return res, frac
