"""Colour spaces and CIEDE2000 (DESIGN.md §2.8, §4 "Colour error"): the colour
primitives the colour stage (``stages.registration.colour``) and the colour model
(``stages.model.colour``) stand on.

Colours are (..., 3) float arrays. ``srgb`` is the display encoding in [0, 1] (what
files store, 8/16-bit divided by 255/65535); ``linear`` is linear-light RGB in
[0, 1] (sRGB primaries, D65); ``lab`` is CIE 1976 L*a*b* (D65 white, L* in
[0, 100]). Formulas: IEC 61966-2-1 (sRGB), CIE 15 (Lab), Sharma, Wu & Dalal
2005 (CIEDE2000, including their test data in tests/test_colour.py).
"""
import numpy as np

VERSION = "1"

SPACES = ("linear", "lab", "srgb")

# sRGB (D65) linear RGB -> XYZ, IEC 61966-2-1
_M = np.array([[0.4124564, 0.3575761, 0.1804375],
               [0.2126729, 0.7151522, 0.0721750],
               [0.0193339, 0.1191920, 0.9503041]])
_M_INV = np.linalg.inv(_M)
_WHITE = _M @ np.ones(3)                       # D65 white of the matrix (Y = 1)
_EPS, _KAPPA = 216 / 24389, 24389 / 27


def srgb_to_linear(c):
    """sRGB-encoded (..., 3) in [0, 1] -> linear RGB (..., 3) (IEC 61966-2-1)."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((np.maximum(c, 0) + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c):
    """Linear RGB (..., 3) -> sRGB encoding (..., 3) (not clipped)."""
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.maximum(c, 0) ** (1 / 2.4) - 0.055)


def linear_to_lab(c):
    """Linear RGB (..., 3) -> CIELAB (..., 3), D65 white."""
    xyz = np.asarray(c, np.float64) @ _M.T / _WHITE
    f = np.where(xyz > _EPS, np.cbrt(xyz), (_KAPPA * xyz + 16) / 116)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]),
                     200 * (f[..., 1] - f[..., 2])], axis=-1)


def lab_to_linear(lab):
    """CIELAB (..., 3) -> linear RGB (..., 3) (not clipped)."""
    lab = np.asarray(lab, np.float64)
    fy = (lab[..., 0] + 16) / 116
    f = np.stack([fy + lab[..., 1] / 500, fy, fy - lab[..., 2] / 200], axis=-1)
    xyz = np.where(f ** 3 > _EPS, f ** 3, (116 * f - 16) / _KAPPA)
    xyz[..., 1] = np.where(lab[..., 0] > _KAPPA * _EPS, fy ** 3, lab[..., 0] / _KAPPA)
    return (xyz * _WHITE) @ _M_INV.T


def srgb_to_lab(c):
    """sRGB (..., 3) in [0, 1] -> CIELAB."""
    return linear_to_lab(srgb_to_linear(c))


def lab_to_srgb(lab):
    """CIELAB -> sRGB (..., 3) (not clipped)."""
    return linear_to_srgb(lab_to_linear(lab))


def to_space(srgb, space):
    """sRGB (..., 3) -> the model space ``space`` (one of :data:`SPACES`)."""
    if space == "linear":
        return srgb_to_linear(srgb)
    if space == "lab":
        return srgb_to_lab(srgb)
    if space == "srgb":
        return np.asarray(srgb, np.float64)
    raise ValueError(f"unknown colour space {space!r} (use one of {', '.join(SPACES)})")


def from_space(c, space):
    """The model space ``space`` (..., 3) -> sRGB (..., 3), clipped to [0, 1]."""
    if space == "linear":
        out = linear_to_srgb(np.clip(c, 0, 1))
    elif space == "lab":
        out = lab_to_srgb(c)
    elif space == "srgb":
        out = np.asarray(c, np.float64)
    else:
        raise ValueError(f"unknown colour space {space!r} (use one of {', '.join(SPACES)})")
    return np.clip(out, 0.0, 1.0)


def ciede2000(lab1, lab2, kL=1.0, kC=1.0, kH=1.0):
    """CIEDE2000 colour difference ΔE00 between CIELAB colours (..., 3) -> (...).

    Sharma, Wu & Dalal (2005), eqs. (1)-(21); symmetric; hue angles in degrees."""
    L1, a1, b1 = np.moveaxis(np.asarray(lab1, np.float64), -1, 0)
    L2, a2, b2 = np.moveaxis(np.asarray(lab2, np.float64), -1, 0)
    C1, C2 = np.hypot(a1, b1), np.hypot(a2, b2)
    Cm7 = ((C1 + C2) / 2) ** 7
    G = 0.5 * (1 - np.sqrt(Cm7 / (Cm7 + 25.0 ** 7)))
    a1p, a2p = (1 + G) * a1, (1 + G) * a2
    C1p, C2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.degrees(np.arctan2(b1, a1p)) % 360
    h2p = np.degrees(np.arctan2(b2, a2p)) % 360
    h1p = np.where((a1p == 0) & (b1 == 0), 0.0, h1p)
    h2p = np.where((a2p == 0) & (b2 == 0), 0.0, h2p)
    dLp = L2 - L1
    dCp = C2p - C1p
    zero = (C1p * C2p) == 0
    dh = h2p - h1p
    dh = np.where(dh > 180, dh - 360, np.where(dh < -180, dh + 360, dh))
    dh = np.where(zero, 0.0, dh)
    dHp = 2 * np.sqrt(C1p * C2p) * np.sin(np.radians(dh / 2))
    Lm = (L1 + L2) / 2
    Cm = (C1p + C2p) / 2
    hs = h1p + h2p
    hm = np.where(np.abs(h1p - h2p) <= 180, hs / 2,
                  np.where(hs < 360, (hs + 360) / 2, (hs - 360) / 2))
    hm = np.where(zero, hs, hm)
    T = (1 - 0.17 * np.cos(np.radians(hm - 30)) + 0.24 * np.cos(np.radians(2 * hm))
         + 0.32 * np.cos(np.radians(3 * hm + 6)) - 0.20 * np.cos(np.radians(4 * hm - 63)))
    dtheta = 30 * np.exp(-(((hm - 275) / 25) ** 2))
    Cm7 = Cm ** 7
    RC = 2 * np.sqrt(Cm7 / (Cm7 + 25.0 ** 7))
    SL = 1 + 0.015 * (Lm - 50) ** 2 / np.sqrt(20 + (Lm - 50) ** 2)
    SC = 1 + 0.045 * Cm
    SH = 1 + 0.015 * Cm * T
    RT = -np.sin(np.radians(2 * dtheta)) * RC
    tL, tC, tH = dLp / (kL * SL), dCp / (kC * SC), dHp / (kH * SH)
    return np.sqrt(tL ** 2 + tC ** 2 + tH ** 2 + RT * tC * tH)


def delta_e(srgb1, srgb2):
    """ΔE00 between sRGB colours (..., 3) in [0, 1] (the §4 colour error)."""
    return ciede2000(srgb_to_lab(srgb1), srgb_to_lab(srgb2))


def error_summary(de):
    """median, mean, p95 (and n) of a ΔE array (NaN ignored): dict of floats."""
    de = np.asarray(de, np.float64).ravel()
    de = de[np.isfinite(de)]
    if not len(de):
        return dict(n=0, median=float("nan"), mean=float("nan"), p95=float("nan"))
    return dict(n=int(len(de)), median=float(np.median(de)), mean=float(de.mean()),
                p95=float(np.percentile(de, 95)))
