"""Stage 2b of the landmark stage (issue 28 item 2): the reference's own **expression
blendshapes** as a prior between the global affine and the local stage.

A smiling, mouth-open or brow-raised scan differs from the neutral reference by more
than a local affine per patch can absorb (mouth corners pulled back and up, the lower
lip 20 mm down with the jaw): the local patches start too far off and slide. With
blendshapes D_j (E, V, 3) of the reference (the ICT ones of the built-in template,
``Reference.extras["expression_modes"]``), the reference is first deformed towards the
scan's expression,

    p' = p + Σ_j w_j D_j,   w = argmin_{0 <= w <= 1} Σ_k (n_k · (G p'_k − y_k))²
                                    + β ‖G p'_k − y_k‖² + λ N ‖w‖²,

by a few rounds (``expression_iterations``) of bounded linear least squares (ridge
λ = ``expression_regularization`` per matched point, N of them) on the correspondences
y_k of a reference sample moved by G = T_a T_r: the scan vertex nearest in (position,
κ x normal) as in the local stage, point-to-plane with the scan normal n_k (plus
``expression_point_weight`` β point-to-point); then the local stage runs from the
deformed reference, whose landmarks (points on its surface) move with it. The weights are the reference's own data, not the
scan's truth; a reference without blendshapes skips this stage.
"""
import dataclasses

import numpy as np
from scipy.optimize import lsq_linear

from stages.geometry import icp
from stages.geometry.mesh import vertex_normals

from ._local import _oriented_match, _oriented_tree

#: ``Reference.extras`` key of the reference's expression blendshapes (E, V, 3), mm
MODES_KEY = "expression_modes"


def reference_modes(reference):
    """The reference's blendshapes (E, V, 3) float or None (none, or E = 0).

    Raises ValueError when they do not match the reference's vertices."""
    modes = (reference.extras or {}).get(MODES_KEY)
    if modes is None:
        return None
    modes = np.asarray(modes)
    if modes.ndim != 3 or modes.shape[1:] != (len(reference.vertices), 3):
        raise ValueError(f"reference.extras[{MODES_KEY!r}] must be (E, {len(reference.vertices)}, "
                         f"3) blendshape displacements, got {modes.shape}")
    if not len(modes):
        return None
    return modes


def expression_sample(reference, p):
    """Reference vertex ids (sorted, ``expression_points`` of them, from their own random
    stream ``seed + 2``) where the stage fits the weights."""
    rng = np.random.default_rng(p.seed + 2)
    n = len(reference.vertices)
    return np.sort(rng.choice(n, min(p.expression_points, n), replace=False))


def fit_expression(G, target, reference, modes, sel, p):
    """Fit blendshape weights of the reference moved by ``G`` (4, 4) to the scan.

    Parameters
    ----------
    G : (4, 4) float
        The global affine T_a T_r, reference -> scan.
    target : stages.geometry.icp.Target
        The scan (the orientation of the global fit).
    reference : Reference
    modes : (E, V, 3) float
        Blendshape displacements on the reference, mm.
    sel : (k,) int
        Reference sample (:func:`expression_sample`).
    p : LandmarkParams

    Returns
    -------
    (E,) float in [0, 1]
        The weights w (zeros when too few points match). Correspondences: the scan
        vertex nearest in (position, ``local_normal_weight`` x normal), as in the local
        stage (plain nearest vertices when it is 0), within ``local_max_distance``.
    """
    rv = np.asarray(reference.vertices, float)
    E = len(modes)
    DA = np.asarray(modes[:, sel, :], float) @ G[:3, :3].T     # (E, k, 3) scan frame
    w = np.zeros(E)
    tree = _oriented_tree(target, p.local_normal_weight) if p.local_normal_weight > 0 else None
    opts = dict(max_distance=p.local_max_distance, k_median=np.inf, min_cutoff=p.min_cutoff,
                max_angle_deg=p.max_angle)
    beta = np.sqrt(p.expression_point_weight)
    for _ in range(p.expression_iterations):
        verts = rv + np.tensordot(w, modes, axes=1)
        x = icp.apply_transform(G, verts[sel])
        xn = icp.transform_normals(G, vertex_normals(verts, reference.faces)[sel])
        m = (_oriented_match(target, tree, x, xn, p) if tree is not None else
             icp.match(target, x, xn, **opts))
        ok = m.inlier
        if ok.sum() < max(10, E):
            break
        j = m.index[ok]
        d = x[ok] - target.vertices[j]                         # (n, 3) at the current w
        nt = target.normals[j]
        J = np.einsum("ekc,kc->ke", DA[:, ok], nt)            # d(n · residual)/dw (n, E)
        rows = [J, np.sqrt(p.expression_regularization * ok.sum()) * np.eye(E)]
        rhs = [J @ w - np.einsum("kc,kc->k", d, nt), np.zeros(E)]
        if beta > 0:                                           # point-to-point
            P = DA[:, ok].transpose(1, 2, 0)                   # (n, 3, E)
            rows.append(beta * P.reshape(-1, E))
            rhs.append(beta * (P @ w - d).reshape(-1))
        sol = lsq_linear(np.concatenate(rows), np.concatenate(rhs), bounds=(0.0, 1.0),
                         method="bvls")
        step = float(np.abs(sol.x - w).max())
        w = sol.x
        if step < 1e-3:
            break
    return w


def deformed_reference(reference, modes, w, shrink=0.0):
    """The reference with its blendshapes applied (``p + Σ w_j D_j``; normals recomputed,
    landmarks as surface points move with it; the same faces, landmark ids, names).

    ``shrink`` (mm): each vertex's displacement d is shortened to max(|d| - shrink, 0)
    (soft threshold): the small displacements by which the blendshapes also fit the
    scan's identity vanish, an expression's large ones stay."""
    d = np.tensordot(w, modes, axes=1)
    if shrink > 0:
        n = np.linalg.norm(d, axis=1, keepdims=True)
        d = d * (np.maximum(n - shrink, 0.0) / np.maximum(n, 1e-12))
    verts = np.asarray(reference.vertices, float) + d
    return dataclasses.replace(reference, vertices=verts,
                               normals=vertex_normals(verts, reference.faces))


def refit_affine(T_r, target, reference, asel, p):
    """The affine stage (:func:`._global._global_stages` step 2) again, on the deformed
    reference: T_a T_r (4, 4) from ``T_r``, sample ``asel`` (k,) int."""
    xg = icp.apply_transform(T_r, reference.vertices[asel])
    Ta, _, _ = icp.grouped_affine_icp(
        xg, icp.transform_normals(T_r, reference.normals[asel]), target,
        regularization=p.affine_regularization, point_weight=p.affine_point_weight,
        n_iter=p.affine_iterations, tol=p.tol, max_distance=p.max_distance,
        k_median=p.k_median, min_cutoff=p.min_cutoff, max_angle_deg=p.max_angle)
    return Ta[0] @ T_r
