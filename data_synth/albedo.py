"""Synthetic per-identity albedo on the ICT surface, and the colours a scanner records.

An identity's albedo (true surface colour, no light) is built in CIELAB on the
11,248 ICT vertices from a few drawn traits:

- skin tone across a population: a tone t ~ U(0, 1) from light (L* ~ 72) to dark
  (L* ~ 36), with correlated a*/b* and a drawn undertone;
- lips: darker and redder (ΔL* -6..-14, Δa* +8..+18) inside the outer lip contour
  (Multi-PIE landmarks 48-59), with a soft ~1.5 mm edge;
- brows: hair colour (L* 12..45) along the brow landmarks 17-26, a drawn density;
- cheeks: a drawn blush (Δa* 0..7) on two Gaussian patches;
- fine variation: a smooth random field (Gaussian bumps, ~8 mm) and a small
  per-vertex term.

The colour a scan records at a hit is the albedo interpolated on the hit's
source triangle (linear RGB), optionally times a baked Lambert shading, times a
per-scan exposure and white balance (per-channel gains), then sRGB-encoded.
Everything is drawn from its own random stream (``colour_rng``), so a scan's
geometry does not depend on whether colour is made.
"""
from functools import lru_cache

import numpy as np

from stages.model.colour import lab_to_linear, linear_to_srgb
from .face import N_SYNTH, load_ict

N_BUMPS = 160          # smooth fine-variation basis functions
BUMP_SIGMA = 8.0       # mm
LIP_EDGE = 1.5         # mm: width of the lip border's soft edge
BROW_HALF = 5.0        # mm: half-height of a brow
BROW_EDGE = 1.5        # mm
CHEEK_SIGMA = 16.0     # mm


def colour_rng(seed):
    """The colour's own random stream for scan seed ``seed`` (independent of the
    geometry's ``default_rng(seed)``)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0xC0108]))


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _polygon_signed_distance(p, poly):
    """2-D signed distance (negative inside) of points p (n, 2) to a closed polygon (k, 2)."""
    from matplotlib.path import Path

    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("nkj,kj->nk", p[:, None] - a[None], ab) / (ab ** 2).sum(1), 0, 1)
    d = np.linalg.norm(p[:, None] - (a[None] + t[..., None] * ab[None]), axis=2).min(1)
    inside = Path(poly).contains_points(p)
    return np.where(inside, -d, d)


@lru_cache(maxsize=None)
def features():
    """Fixed geometric weights on the mean neutral ICT surface (read-only arrays).

    Returns
    -------
    dict
        ``lip`` (11248,) in [0, 1]; ``brow`` (11248,) in [0, 1]; ``cheek`` (11248,)
        in [0, 1]; ``bumps`` (N_BUMPS, 11248) smooth unit-peak bumps; ``front``
        (11248,) bool (front-facing face vertices, where these traits live).
    """
    from scipy.spatial import cKDTree

    ict = load_ict()
    x, lm = ict["neutral"], ict["landmarks"]
    L = x[lm]
    # lips: inside the outer contour seen from the front, near the mouth in depth
    mouth = L[48:60]
    sd = _polygon_signed_distance(x[:, :2], mouth[:, :2])
    near = np.abs(x[:, 2] - mouth[:, 2].mean()) < 18.0
    lip = np.where(near, 1.0 - _smoothstep((sd + LIP_EDGE) / (2 * LIP_EDGE)), 0.0)
    # brows: distance to the brow polylines (slightly above the landmarks)
    seg = np.linspace(0, 1, 16)
    pts = []
    for ids in (range(17, 22), range(22, 27)):
        p = L[list(ids)] + [0.0, 1.5, 0.0]
        pts += [a + seg[:, None] * (b - a) for a, b in zip(p[:-1], p[1:])]
    d, _ = cKDTree(np.concatenate(pts)).query(x)
    brow = 1.0 - _smoothstep((d - BROW_HALF + BROW_EDGE) / (2 * BROW_EDGE))
    # cheeks: between the jaw, the nose wing and the lower eyelid
    cheek = np.zeros(len(x))
    for ids in ((2, 31, 41), (14, 35, 46)):
        c = L[list(ids)].mean(0)
        cheek = np.maximum(cheek, np.exp(-0.5 * (np.linalg.norm(x - c, axis=1) / CHEEK_SIGMA) ** 2))
    # fine variation: smooth bumps centred on face vertices (fixed, farthest-point spread)
    rng = np.random.default_rng(12345)
    centres = x[rng.choice(6706, N_BUMPS, replace=False)]
    d2 = ((x[None] - centres[:, None]) ** 2).sum(-1)
    bumps = np.exp(-0.5 * d2 / BUMP_SIGMA ** 2)
    out = dict(lip=lip, brow=brow, cheek=cheek, bumps=bumps)
    for a in out.values():
        a.setflags(write=False)
    return out


def draw_traits(rng):
    """One identity's colour traits from ``rng`` (a dict of floats/arrays)."""
    t = rng.uniform(0.0, 1.0)
    return dict(
        tone=t,
        skin=np.array([72.0 - 36.0 * t + rng.normal(0, 2.0),
                       11.0 + 4.0 * t + rng.normal(0, 1.5),
                       15.0 + 5.0 * t + rng.normal(0, 2.0)]),
        lip=np.array([-rng.uniform(6, 14), rng.uniform(8, 18), rng.uniform(-4, 2)]),
        hair=np.array([rng.uniform(12, 45), rng.uniform(1, 6), rng.uniform(3, 14)]),
        brow_density=rng.uniform(0.5, 0.95),
        blush=np.array([-rng.uniform(0, 3), rng.uniform(0, 7), rng.uniform(0, 2)]),
        fine=rng.normal(0, 1, (N_BUMPS, 3)) * [1.4, 0.8, 0.8],
        grain=rng.normal(0, 1, (N_SYNTH, 3)) * [0.5, 0.3, 0.3],
    )


def albedo_lab(traits):
    """CIELAB albedo (11248, 3) of an identity from its traits (see module doc)."""
    f = features()
    lab = np.broadcast_to(traits["skin"], (N_SYNTH, 3)).copy()
    lab += f["cheek"][:, None] * traits["blush"]
    lab += f["bumps"].T @ traits["fine"] + traits["grain"]
    lab += f["lip"][:, None] * traits["lip"]
    hair = np.minimum(traits["hair"], [lab[:, 0].min() - 5, 99, 99])
    w = (traits["brow_density"] * f["brow"])[:, None]
    lab = (1 - w) * lab + w * np.broadcast_to(hair, lab.shape)
    return lab


def albedo_linear(traits):
    """Linear-RGB albedo (11248, 3) in [0, 1] of an identity."""
    return np.clip(lab_to_linear(albedo_lab(traits)), 0.0, 1.0)


def draw_capture(rng, exposure=0.0, white_balance=0.0, shading=False):
    """A scan's lighting: per-channel gain (3,) and an optional light direction.

    ``exposure``: the log2 gain spread (gain = 2**U(-e, e)); ``white_balance``:
    per-channel relative spread (U(-w, w)); ``shading``: a light direction near
    the viewpoint (scanner frame, unit (3,)) for Lambert shading, else None."""
    g = 2.0 ** rng.uniform(-exposure, exposure) if exposure else 1.0
    wb = 1.0 + (rng.uniform(-white_balance, white_balance, 3) if white_balance else np.zeros(3))
    light = None
    if shading:
        d = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.3, 0.6), 1.0])
        light = d / np.linalg.norm(d)
    return g * wb, light


def hit_colours(albedo, faces, triangle, barycentric, gain=1.0, light=None, normals=None,
                ambient=0.35):
    """Linear RGB (n, 3) the scanner records at hits on source ``triangle`` with
    ``barycentric`` coordinates: interpolated albedo × shading × gain (not clipped).

    ``normals`` (n, 3): the surface normals at the hits (scanner frame), used with
    ``light``: shading = ambient + (1 - ambient) max(0, n·l)."""
    c = np.einsum("ij,ijk->ik", barycentric, albedo[faces[triangle]])
    if light is not None:
        c = c * (ambient + (1 - ambient) * np.clip(normals @ light, 0, None))[:, None]
    return c * gain


def encode(linear, bits=8):
    """Linear RGB -> sRGB integer codes (uint8 or uint16), clipped."""
    top = 255 if bits == 8 else 65535
    s = np.clip(linear_to_srgb(np.clip(linear, 0, 1)), 0, 1)
    return np.round(s * top).astype(np.uint8 if bits == 8 else np.uint16)
