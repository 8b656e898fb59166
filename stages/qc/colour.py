"""Colour QC (DESIGN.md §2.6, §2.8): a registered scan's colour signals and the rules that
flag its colour as suspect.

Pure functions on arrays. Per scan (:func:`colour_signals`): the share of the valid
registered vertices that got a colour, the mean colour in CIELAB and the median
per-vertex chroma C*ab = √(a*² + b*²). Over the database (:func:`colour_flags`):

- ``colour_grey``: the scan's chroma is near zero while the other scans' median is not
  (a greyscale image or texture in a coloured database);
- ``colour_outlier``: the scan's mean colour is far from the database's on one of L*,
  a*, b* (or its chroma C*: a colourful non-skin image), by a robust z-score z_c = |x_c − med_c| / max(1.4826 MAD_c, s_min) (skin
  tone spreads L* widely and a*, b* little: one z per channel, not one ΔE);
- ``colour_model``: the colour model's outlier p-value (:func:`colour_whitened`,
  the shape model's χ²-type test of ``stages.model.model_quality`` on the whitened
  colour parameters) is below its bound (a texture of the right colours in the wrong
  places);
- ``colour_coverage``: too few of the valid registered vertices got a colour.

A colour flag is not a failure and not a shape flag: the scan's shape stays registered
and in the shape model.
"""
import numpy as np

from stages.geometry.colour import lab_to_srgb, srgb_to_lab
from stages.model.pca import project_partial, whitened

COLOUR_REASONS = {
    "colour_grey": "the scan's colours have (almost) no chroma (median C*ab below "
                   "colour_grey_chroma) while the other scans' have: a greyscale image?",
    "colour_outlier": "the scan's mean colour is far from the database's on L*, a*, b* or "
                      "its chroma C* (robust z-score above colour_max_z): a wrong texture, "
                      "swapped channels?",
    "colour_model": "the colour model's outlier p-value of the scan's colours is below "
                    "colour_outlier_p: colours in the wrong places (a wrong texture or UVs?)",
    "colour_coverage": "fewer than colour_min_coverage of the valid registered vertices "
                       "got a colour",
}

_MAD_SD = 1.4826            # MAD -> standard deviation of a normal distribution


def colour_signals(srgb, colour_valid, valid):
    """The colour signals of one registered scan.

    Parameters
    ----------
    srgb : (V, 3) float
        The colour stage's sRGB colours in [0, 1] at the reference vertices.
    colour_valid : (V,) bool
        The vertices the colour stage coloured.
    valid : (V,) bool
        The valid registered vertices (resample).

    Returns
    -------
    dict of floats: colour_coverage (coloured share of the valid vertices, nan when none
    is valid), n_coloured, colour_L, colour_a, colour_b (mean CIELAB of the coloured
    vertices), colour_chroma (median C*ab), colour_srgb (3,) list: the mean colour as
    sRGB in [0, 1] (nan where nothing is coloured).
    """
    valid = np.asarray(valid, bool)
    cv = np.asarray(colour_valid, bool) & valid
    n_valid, n = int(valid.sum()), int(cv.sum())
    out = dict(colour_coverage=n / n_valid if n_valid else float("nan"), n_coloured=n)
    if n == 0:
        out.update(colour_L=float("nan"), colour_a=float("nan"), colour_b=float("nan"),
                   colour_chroma=float("nan"), colour_srgb=[float("nan")] * 3)
        return out
    lab = srgb_to_lab(np.clip(np.asarray(srgb, np.float64)[cv], 0, 1))
    m = lab.mean(0)
    out.update(colour_L=float(m[0]), colour_a=float(m[1]), colour_b=float(m[2]),
               colour_chroma=float(np.median(np.hypot(lab[:, 1], lab[:, 2]))),
               colour_srgb=[float(x) for x in np.clip(lab_to_srgb(m), 0, 1)])
    return out


def robust_z(x, min_spread):
    """|x − median| / max(1.4826 · MAD, ``min_spread``) per column of x (N, d), NaN rows
    ignored in the statistics (and NaN in the result)."""
    x = np.asarray(x, np.float64)
    ok = np.isfinite(x).all(1)
    if not ok.any():
        return np.full(x.shape, np.nan)
    med = np.median(x[ok], axis=0)
    mad = np.median(np.abs(x[ok] - med), axis=0)
    return np.abs(x - med) / np.maximum(_MAD_SD * mad, min_spread)


def colour_whitened(model, colour, valid, beta=1.0):
    """The whitened colour parameters of one scan (the colour model's outlier test, the
    shape model's of DESIGN.md §2.6 on colour): W = project_partial(model, c, valid, β)
    (§2.7: only the coloured vertices), z = W / σ, region-major as
    ``stages.model.model_quality.whitened_parameters`` (z[k·c + j] = W[j, k] / σ_kj).
    Their scores over the database: ``stages.model.model_quality.outlier_scores``.

    model : RegionalModel in the colour space's units; colour : (V, 3) in that space;
    valid : (V,) bool, the coloured vertices; beta : prior weight (space units²).
    Returns (K·c,) float, unitless."""
    W = project_partial(model, np.asarray(colour, np.float64), np.asarray(valid, bool), beta)
    return whitened(model, W).T.reshape(-1)


def colour_flags(signals, thresholds, model_p=None):
    """The colour flags of a database's scans.

    Parameters
    ----------
    signals : list of dict
        :func:`colour_signals` of each scan (None or n_coloured 0: a scan without colour,
        never flagged and left out of the database's statistics).
    thresholds : stages.qc.quality.QualityThresholds
        Its ``colour_*`` fields.
    model_p : (N,) float, optional
        The colour model's outlier p-values (:func:`colour_whitened`, then
        ``stages.model.model_quality.outlier_scores``; NaN: not scored).

    Returns
    -------
    reasons : list of list of str, ``"code: detail"`` per broken rule (codes of
    :data:`COLOUR_REASONS`)
    z : (N,) float, the largest robust z-score of the mean colour's L*, a*, b* and the
    median chroma C* (NaN
    without colour or when fewer than ``colour_min_scans`` scans have colour)
    """
    t = thresholds
    N = len(signals)
    has = np.array([bool(s) and (s.get("n_coloured") or 0) > 0 for s in signals], bool)
    def g(k):              # a stored (JSON) NaN comes back as None
        return np.array([float(s[k]) if s and isinstance(s.get(k), (int, float)) else np.nan
                         for s in signals])

    chroma, cover = g("colour_chroma"), g("colour_coverage")
    lab = np.stack([g("colour_L"), g("colour_a"), g("colour_b"), chroma], axis=1)
    lab[~has] = np.nan
    z = np.full(N, np.nan)
    zc = np.full((N, 4), np.nan)
    if has.sum() >= t.colour_min_scans:
        zc = robust_z(lab, t.colour_min_spread)
        z = np.nanmax(np.where(np.isfinite(zc), zc, -np.inf), axis=1)
        z[~has] = np.nan
    med = np.nanmedian(lab[has], axis=0) if has.any() else np.full(4, np.nan)
    reasons = [[] for _ in range(N)]
    big = has.sum() > 50          # one scan moves the median by one rank: the median of all
    med_all = float(np.median(chroma[has])) if has.any() else np.nan
    for i in np.flatnonzero(has):
        others = chroma[has] if big else chroma[has & (np.arange(N) != i)]
        m_o = med_all if big else (float(np.median(others)) if len(others) else np.nan)
        if (len(others) >= 2 and chroma[i] < t.colour_grey_chroma
                and m_o >= 2 * t.colour_grey_chroma):
            reasons[i].append(f"colour_grey: chroma {chroma[i]:.1f} (others' median "
                              f"{m_o:.1f})")
        if z[i] > t.colour_max_z:
            c = int(np.argmax(zc[i]))
            reasons[i].append(f"colour_outlier: {'LabC'[c]}* {lab[i, c]:.1f} vs median "
                              f"{med[c]:.1f}, z {z[i]:.1f}")
        if model_p is not None and np.isfinite(model_p[i]) and model_p[i] < t.colour_outlier_p:
            reasons[i].append(f"colour_model: p={model_p[i]:.1e}")
        if cover[i] < t.colour_min_coverage:
            reasons[i].append(f"colour_coverage: {cover[i]:.2f} of the valid vertices coloured")
    return reasons, z
