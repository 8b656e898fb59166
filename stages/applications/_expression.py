"""Identity + expression together (DESIGN.md §2.7, §2.9; issue 28 item 5): the joint fit
of the identity model and the expression model, the neutral face it gives, and the
transfer of an expression onto another face.

The joint model in the model frame is affine in θ = [w; e]:

    x(θ) = φ + B w + E e,          B (3V, cK) the blended identity basis (:mod:`._basis`),
                                   E (3V, m) the expression components,

with the prior θ ~ N(0, blockdiag(Σ_w, diag σ²_e)). Every fit of the identity model works
on it unchanged (:class:`._basis.ModelBasis` with the stacked basis): the surface fit
(:func:`._fit.fit_scan`) and, for a registered face, the regularised least squares
θ = (Bᵥᵀ Bᵥ + β Σ⁻¹)⁻¹ Bᵥᵀ (m_v − φ_v) alternated with the similarity pose
(:func:`fit_expression`). The neutral face is φ + B w (the expression dropped), posed
like the fit.
"""
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from stages.errors import InputError
from stages.geometry.procrustes import apply_similarity, invert_similarity, similarity_procrustes

from ._basis import ModelBasis, _check_face, model_basis, prior_root
from ._fit import fit_scan


@dataclass(frozen=True, eq=False)
class ExpressionFit:
    """A fit of identity + expression.

    Attributes
    ----------
    params : (c, K) float, mm        identity parameters W
    expression : (m,) float, mm      expression coefficients e
    face : (V, 3) float, mm          φ + B w + E e, in the input's frame
    neutral : (V, 3) float, mm       φ + B w (identity only), in the same frame and pose
    offset : (V, 3) float, mm        E e in the model frame (the expression, to transfer)
    pose : (s, R, t)                 similarity model frame -> input frame
    fit : object                     the surface fit's :class:`._fit.ScanFit` (identity params
                                     in ``params``), or None for a registered face
    """

    params: np.ndarray
    expression: np.ndarray
    face: np.ndarray
    neutral: np.ndarray
    offset: np.ndarray
    pose: tuple
    fit: object = None


def _check(model, expr):
    if expr.n_vertices != model.n_vertices:
        raise InputError(f"the expression model has {expr.n_vertices} vertices, the identity "
                         f"model {model.n_vertices}: they must share the template")


def joint_basis(model, expr, identity_basis=None, prior_cov=None):
    """(ModelBasis of [w; e] with shape (cK + m,), its prior covariance (cK + m)² or None).

    ``prior_cov``: the identity prior Σ_w (cK, cK) (None: the per-region variances); the
    expression prior is diag σ²_e."""
    _check(model, expr)
    mb = identity_basis if identity_basis is not None else model_basis(model)
    basis = np.hstack([mb.basis, expr.components])
    sd_e = np.sqrt(np.maximum(expr.variances, 0.0))
    sd = np.r_[mb.prior_sd, sd_e]
    cov = None
    if prior_cov is not None:
        cov = scipy.linalg.block_diag(np.asarray(prior_cov, float), np.diag(sd_e ** 2))
    return ModelBasis(mb.mean, basis, sd, (basis.shape[1],)), cov


def _split(theta, mb_shape):
    c, K = mb_shape
    return np.asarray(theta[:c * K]).reshape(c, K), np.asarray(theta[c * K:])


def fit_expression(model, expr, registered, valid=None, *, prior_cov=None, beta=1.0,
                   rounds=4, basis=None):
    """Joint fit of identity + expression to a registered face (module docstring).

    Parameters
    ----------
    model : RegionalModel;  expr : ExpressionModel (same template)
    registered : (V, 3) float, mm (any frame);  valid : (V,) bool, optional
    prior_cov : (cK, cK) float, optional — the identity prior Σ_w
    beta : float, mm² — weight of the prior (the residual variance it is weighed against)
    rounds : int — alternations of pose (similarity to the current joint face) and θ
    Returns
    -------
    ExpressionFit
    """
    x, valid = _check_face(model, registered, valid, "registered face")
    mb = basis if basis is not None else model_basis(model)
    jb, cov = joint_basis(model, expr, mb, prior_cov)
    L = prior_root(jb, cov)
    rows = (3 * np.flatnonzero(valid)[:, None] + np.arange(3)).reshape(-1)
    A = jb.basis[rows] @ L                      # whitened: θ = L z, prior ‖z‖²
    current = jb.mean
    z = np.zeros(A.shape[1])
    for _ in range(max(rounds, 1)):
        T = similarity_procrustes(x[valid], current[valid])
        r = (apply_similarity(x, *T) - jb.mean)[valid].reshape(-1)
        z = np.linalg.solve(A.T @ A + beta * np.eye(len(z)), A.T @ r)
        current = jb.mean + (jb.basis @ (L @ z)).reshape(-1, 3)
    theta = L @ z
    W, e = _split(theta, mb.shape)
    inv = invert_similarity(*T)
    neutral = mb.mean + (mb.basis @ W.reshape(-1)).reshape(-1, 3)
    return ExpressionFit(W, e, apply_similarity(current, *inv), apply_similarity(neutral, *inv),
                         expr.offset(e), inv)


def fit_scan_expression(model, expr, scan_vertices, scan_faces, start=None, *, prior_cov=None,
                        search="auto", params=None, search_params=None, basis=None):
    """Joint fit of identity + expression to a scan's surface: :func:`._fit.fit_scan` on the
    joint basis (pose, robust point-to-plane both ways, pose search) — ``start`` as there
    ((s, R, t) model -> scan, z or None). Returns an :class:`ExpressionFit` whose ``fit`` is
    the ScanFit with the identity parameters (c, K) in ``params``."""
    mb = basis if basis is not None else model_basis(model)
    jb, cov = joint_basis(model, expr, mb, prior_cov)
    sf = fit_scan(model, scan_vertices, scan_faces, start, basis=jb, prior_cov=cov,
                  search=search, params=params, search_params=search_params)
    W, e = _split(np.asarray(sf.params).reshape(-1), mb.shape)
    neutral = apply_similarity(mb.mean + (mb.basis @ W.reshape(-1)).reshape(-1, 3), *sf.pose)
    return ExpressionFit(W, e, sf.face, neutral, expr.offset(e), sf.pose,
                         replace(sf, params=W))


def apply_offset(face, offset, frame, weights=None, strength=1.0):
    """A face with an expression offset added: face + strength · s D Rᵀ.

    face (V, 3) mm (any frame); offset D (V, 3) mm in the model frame (a label's mean
    offset, or ``ExpressionFit.offset`` of another face); frame (V, 3) the model frame's
    face (the model mean or the reference); (s, R) of the similarity frame -> face on
    ``weights`` (V,) (default: every vertex): the offset scaled to the face's size and
    turned into its pose (as :func:`._animate.animate` does with blendshapes)."""
    face = np.asarray(face, float)
    D = np.asarray(offset, float)
    if face.shape != D.shape or np.asarray(frame).shape != D.shape:
        raise InputError(f"face has {len(face)} vertices; the expression is on a template of "
                         f"{len(D)} vertices (use a face on the store's template, e.g. from mfm fit)")
    s, R, _ = similarity_procrustes(np.asarray(frame, float), face, weights)
    return face + strength * s * D @ R.T


def transfer(model, expr, source, target, source_valid=None, target_valid=None, *,
             prior_cov=None, beta=1.0, strength=1.0):
    """The expression of ``source`` (a registered face with one) onto ``target`` (a face on
    the same template): the joint fit of the source gives its expression offset E e
    (:func:`fit_expression`), added to the target (:func:`apply_offset`, posed by the
    similarity of the model mean onto the target on its valid vertices). Returns
    (target with the expression (V, 3) mm, the source's ExpressionFit)."""
    f = fit_expression(model, expr, source, source_valid, prior_cov=prior_cov, beta=beta)
    w = None if target_valid is None else np.asarray(target_valid, float)
    return apply_offset(target, f.offset, model.mean_face(), w, strength), f
