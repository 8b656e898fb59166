"""Thin-plate-spline warp of a scan onto the reference (DESIGN.md §2.3, paper §2 step 2).

Known: scan landmarks q_i (where the landmark stage found them) and reference
landmarks p_i. The warp is the 3D thin-plate spline

    f(s) = s + sum_i w_i U(||s - q_i||) + a_0 + A s,    U(r) = r,

with f(q_i) = p_i (up to the smoothing λ), built on the **scan** landmarks q_i.
Its coefficients solve

    [ K + λI   P ] [ W ]   [ D ]
    [ Pᵀ       0 ] [ a ] = [ 0 ],   K_ij = ||q_i - q_j||, P rows [1, q_iᵀ], D rows (p_i - q_i)ᵀ.

Applied to every scan vertex, it lays the scan over the reference; the faces are
kept.

Smoothing sign: for U(r) = r the bending energy is J = −tr(Wᵀ K W) ≥ 0 (−r is the
conditionally positive definite Green's function of Δ² in 3D), so the smoothing
spline minimising Σ||f(q_i) − p_i||² + λ J solves the system with K − λI in the
top-left block. DESIGN.md writes K + λI; with U(r) = r that block is indefinite
on the side-condition subspace and becomes singular at some λ > 0 (landmark
errors of 100 mm were observed), so λ enters here with the sign that makes it a
smoothing parameter. At λ = 0 (the default) both are the same system.

The inverse direction (a TPS fitted p -> q) carries reference points into
the scan frame, e.g. to fill vertices the scan does not cover.
"""
from dataclasses import dataclass

import numpy as np

from stages.errors import ScanError
from stages.params import StageParams

VERSION = "2"


@dataclass(frozen=True)
class WarpParams(StageParams):
    """Parameters of the warp stage.

    Attributes
    ----------
    lam : float
        Smoothing λ ≥ 0 of the TPS, in mm (the diagonal of K is in mm).
        0 interpolates the landmarks exactly.
    min_confidence : float
        Landmarks whose confidence (from the landmark stage, in [0, 1]) is below
        this are left out of the TPS. 0 keeps all.
    """

    lam: float = 0.0
    min_confidence: float = 0.0

    def __post_init__(self):
        if not (np.isfinite(self.lam) and self.lam >= 0):
            raise ValueError(f"WarpParams.lam must be finite and >= 0, got {self.lam!r}")
        if not (0.0 <= self.min_confidence <= 1.0):
            raise ValueError(f"WarpParams.min_confidence must be in [0, 1], got "
                             f"{self.min_confidence!r}")


@dataclass(frozen=True, eq=False)
class TPS:
    """A fitted 3D thin-plate spline f(s) = s + [u_1..u_n, 1, sᵀ] · [W; a].

    Attributes
    ----------
    centers : (n, 3) float
        Kernel centres (the scan landmarks q_i), mm.
    weights : (n, 3) float
        Kernel weights W.
    affine : (4, 3) float
        Affine part a (row 0: a_0; rows 1-3: A, applied as s @ A).
    """

    centers: np.ndarray
    weights: np.ndarray
    affine: np.ndarray


@dataclass(frozen=True, eq=False)
class WarpResult:
    """Result of :func:`warp`.

    Attributes
    ----------
    vertices : (n, 3) float
        The warped scan vertices f(s), mm (reference frame).
    tps : TPS
        The forward warp q -> p.
    inverse : TPS
        A TPS fitted in the other direction (p -> q), same λ: carries reference
        points into the scan frame (:meth:`to_scan`).
    used : (L,) bool
        Landmarks that entered the TPS.
    """

    vertices: np.ndarray
    tps: TPS
    inverse: TPS
    used: np.ndarray

    def to_scan(self, points):
        """Carry (m, 3) points from the reference frame into the scan frame (mm)."""
        return apply_tps(self.inverse, points)


def _as_points(a, name):
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {a.shape}")
    return a


def _kernel(a, b):
    """U(||a_i - b_j||) = ||a_i - b_j||, (len(a), len(b)) float (mm)."""
    d2 = (np.einsum("ij,ij->i", a, a)[:, None] + np.einsum("ij,ij->i", b, b)[None, :]
          - 2.0 * a @ b.T)
    np.maximum(d2, 0.0, out=d2)
    return np.sqrt(d2, out=d2)


def fit_tps(source, target, lam=0.0):
    """Fit the TPS f with f(source_i) = target_i (DESIGN.md §2.3).

    Parameters
    ----------
    source : (n, 3) float
        Centres q_i (mm); n ≥ 4, not all in one plane.
    target : (n, 3) float
        Where the centres go, p_i (mm).
    lam : float or (n,) float
        Smoothing λ ≥ 0 (mm), one for all points or one per point: the block
        is K − diag(λ), see the module notes (0 interpolates).

    Returns
    -------
    TPS

    Raises
    ------
    ValueError
        Bad shapes, non-finite input, fewer than 4 points, or coplanar centres.
    """
    q = _as_points(source, "source")
    p = _as_points(target, "target")
    if q.shape != p.shape:
        raise ValueError(f"source and target shapes differ: {q.shape} vs {p.shape}")
    if not (np.isfinite(q).all() and np.isfinite(p).all()):
        raise ValueError("source/target contain NaN or Inf")
    n = len(q)
    if n < 4:
        raise ValueError(f"a 3D TPS needs at least 4 points, got {n}")
    lam = np.broadcast_to(np.asarray(lam, dtype=np.float64), (n,))
    if (lam < 0).any() or not np.isfinite(lam).all():
        raise ValueError("lam must be finite and >= 0 (a number or one per point)")
    P = np.hstack([np.ones((n, 1)), q])
    centred = q - q.mean(0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[-1] <= 1e-9 * max(sv[0], 1e-300):
        raise ValueError("TPS centres are (nearly) coplanar: the affine part is undetermined")
    L = np.zeros((n + 4, n + 4))
    L[:n, :n] = _kernel(q, q)
    L[np.arange(n), np.arange(n)] -= lam  # smoothing: K - λI (see module notes)
    L[:n, n:] = P
    L[n:, :n] = P.T
    rhs = np.zeros((n + 4, 3))
    rhs[:n] = p - q
    try:
        sol = np.linalg.solve(L, rhs)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"TPS system is singular ({exc}); duplicate centres?") from None
    if not np.isfinite(sol).all():
        raise ValueError("TPS system is singular (duplicate centres?)")
    return TPS(centers=q.copy(), weights=sol[:n], affine=sol[n:])


def apply_tps(tps, points, chunk=16384):
    """Apply f(s) = s + [u_1..u_n, 1, sᵀ] · [W; a], u_i = ||s - q_i|| (DESIGN.md §2.3).

    Parameters
    ----------
    tps : TPS
    points : (m, 3) float
        Points s, mm.
    chunk : int
        Points per block (bounds memory to chunk × n floats).

    Returns
    -------
    (m, 3) float
        f(s), mm.
    """
    s = _as_points(points, "points")
    out = s + tps.affine[0] + s @ tps.affine[1:]
    for i in range(0, len(s), chunk):
        blk = s[i:i + chunk]
        out[i:i + chunk] += _kernel(blk, tps.centers) @ tps.weights
    return out


def warp(vertices, scan_landmarks, reference_landmarks, params=WarpParams(), confidence=None):
    """Warp the scan so that its landmarks land on the reference's (DESIGN.md §2.3).

    Parameters
    ----------
    vertices : (n, 3) float
        Scan vertices in mm (scan frame). Not modified.
    scan_landmarks : (L, 3) float
        q_i, the landmarks found on the scan (mm, scan frame).
    reference_landmarks : (L, 3) float
        p_i, the reference's landmarks (mm).
    params : WarpParams
    confidence : (L,) float, optional
        Landmark confidence in [0, 1]; landmarks below ``params.min_confidence``
        are left out (at least 10 must remain).

    Returns
    -------
    WarpResult

    Raises
    ------
    ScanError
        Stage ``warp``: ``degenerate_landmarks`` when the TPS cannot be fitted.
    """
    v = _as_points(vertices, "vertices")
    q = _as_points(scan_landmarks, "scan_landmarks")
    p = _as_points(reference_landmarks, "reference_landmarks")
    if q.shape != p.shape:
        raise ValueError(f"scan_landmarks {q.shape} and reference_landmarks {p.shape} differ")
    used = np.isfinite(q).all(1)
    if confidence is not None and params.min_confidence > 0:
        c = np.asarray(confidence, dtype=np.float64).reshape(-1)
        if c.shape != (len(q),):
            raise ValueError(f"confidence must have shape ({len(q)},), got {c.shape}")
        used &= c >= params.min_confidence
    if used.sum() < 10:
        raise ScanError("warp", "degenerate_landmarks",
                        f"only {int(used.sum())} of {len(q)} landmarks usable for the TPS (need 10)")
    try:
        fwd = fit_tps(q[used], p[used], params.lam)
        inv = fit_tps(p[used], q[used], params.lam)
    except ValueError as exc:
        raise ScanError("warp", "degenerate_landmarks", f"cannot fit the TPS: {exc}") from None
    out = apply_tps(fwd, v)
    if not np.isfinite(out).all():
        raise ScanError("warp", "degenerate_landmarks", "the TPS gives non-finite vertices")
    return WarpResult(vertices=out, tps=fwd, inverse=inv, used=used)
