"""Faces from outside the ICT model's span (issue 29 item 4): the ``beyond`` population.

The landmark stage must work on real scans of any population, not only on faces the
generator's 100 identity modes can make. :func:`beyond_face` deforms an ICT head (face,
head and neck, neutral frame, mm) in ways no combination of those modes reaches, each
drawn per scan from its own random stream (:func:`population_rng`, so the geometry's
other draws, and every other profile, are unchanged):

- **extrapolated identity**: the first ``n_extreme`` identity weights at 2-3.5 sigma
  (the ICT model is fitted to a few hundred people; real databases hold faces beyond);
- **independent regions**: the upper face (brows, eyes, nose root) and the lower face
  (mouth, chin, jaw) from two different identities, blended across the cheeks;
- **scaled parts**: the face wider or narrower (x 0.88-1.12), longer or shorter
  (x 0.9-1.12), the nose scaled about its root (x 0.8-1.35: small to big noses), the
  lips thinner or fuller (vertical scale about the mouth x 0.65-1.5);
- **smooth random deformations**: 3-6 Gaussian bumps (2-5 mm, widths 20-45 mm)
  anywhere on the face.

Every deformation is a smooth map of the vertex positions, so the truth (reference
vertices and landmarks: ICT vertex ids) follows the surface exactly. The profiles
``beyond-extreme``, ``beyond-mixed``, ``beyond-scaled`` and ``beyond-bumps`` apply one
kind each (the same draws), to tell which one the landmark stage does not follow.
"""
import numpy as np

from .face import N_IDENTITY, load_ict, neutral_face

POPULATIONS = ("ict", "beyond")
KINDS = ("extreme", "mixed", "scaled", "bumps")   # the deformations of the module docstring

# ICT Multi-PIE landmark ids used as anchors (0-based)
_NOSE_ROOT, _NOSE_TIP, _MOUTH = 27, 30, (48, 54, 51, 57)


def population_rng(seed):
    """The population's own random stream for scan seed ``seed`` (independent of the
    geometry's ``default_rng(seed)`` and of the colour's)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0xB0D1E5]))


def _falloff(points, centre, radius):
    """(n,) smooth weight 1 at ``centre`` falling to 0 at ``radius`` mm."""
    r = np.linalg.norm(points - centre, axis=1) / radius
    x = np.clip(1.0 - r, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def beyond_face(identity, expression, rng, n_extreme=4, kinds=KINDS):
    """A face of the ``beyond`` population (module docstring).

    Parameters
    ----------
    identity : (100,) float
        The scan's drawn identity weights (kept for the modes not extrapolated).
    expression : (53,) float or None
    rng : numpy.random.Generator
        :func:`population_rng` of the scan seed.
    n_extreme : int
        Identity weights pushed to 2-3.5 sigma.
    kinds : tuple of str
        The deformations applied (of :data:`KINDS`; every one is drawn, so the random
        stream and the others' draws do not depend on the choice).

    Returns
    -------
    vertices : (11248, 3) float64
        Face, head and neck in the neutral frame, mm.
    record : dict
        What was drawn (for the truth's ``defects`` record).
    """
    ict = load_ict()
    lm = ict["landmarks"]
    w = np.array(identity, np.float64).reshape(N_IDENTITY)
    ext = rng.choice(12, n_extreme, replace=False)          # among the strongest modes
    bad = set(kinds) - set(KINDS)
    if bad:
        raise ValueError(f"unknown population kind(s) {sorted(bad)} (use {', '.join(KINDS)})")
    w_ext = rng.choice([-1.0, 1.0], n_extreme) * rng.uniform(2.0, 3.5, n_extreme)
    if "extreme" in kinds:
        w[ext] = w_ext
    upper = neutral_face(w, expression)
    w2 = rng.standard_normal(N_IDENTITY) * 1.5
    lower = neutral_face(w2, expression) if "mixed" in kinds else upper
    # blend upper / lower across the cheeks (between the nose tip and the mouth)
    y0 = 0.5 * (upper[lm[_NOSE_TIP], 1] + upper[lm[list(_MOUTH)], 1].mean())
    t = np.clip((upper[:, 1] - (y0 - 15.0)) / 30.0, 0.0, 1.0)
    t = t * t * (3 - 2 * t)
    v = t[:, None] * upper + (1 - t[:, None]) * lower
    rec = dict(extreme_modes=[int(i) for i in ext],
               extreme_weights=[round(float(x), 2) for x in w[ext]])
    # scaled parts ---------------------------------------------------------------
    centre = v[lm[17:]].mean(0)
    sx, sy = rng.uniform(0.88, 1.12), rng.uniform(0.9, 1.12)
    face_w = _falloff(v, centre, 160.0)[:, None]            # the head follows, the neck less
    sn, sl = rng.uniform(0.8, 1.35), rng.uniform(0.65, 1.5)
    if "scaled" in kinds:
        v = v + face_w * (v - centre) * np.array([sx - 1.0, sy - 1.0, 0.0])
        root = v[lm[_NOSE_ROOT]]
        nose_len = np.linalg.norm(v[lm[_NOSE_TIP]] - root)
        v = v + _falloff(v, 0.5 * (root + v[lm[_NOSE_TIP]]), 1.6 * nose_len)[:, None] \
            * (v - root) * (sn - 1.0)
        mouth = v[lm[list(_MOUTH)]].mean(0)
        width = np.linalg.norm(v[lm[48]] - v[lm[54]])
        v = v + _falloff(v, mouth, 0.7 * width)[:, None] * (v - mouth) \
            * np.array([0.0, sl - 1.0, 0.0])
    # smooth random bumps ------------------------------------------------------------
    nb = int(rng.integers(3, 7))
    face_ids = lm[rng.integers(0, 68, nb)]
    for k in range(nb):
        c = v[face_ids[k]] + rng.normal(0, 10.0, 3)
        amp = rng.uniform(2.0, 5.0) * rng.choice([-1.0, 1.0])
        width_k = rng.uniform(20.0, 45.0)
        g = np.exp(-0.5 * (np.linalg.norm(v - c, axis=1) / width_k) ** 2)
        direction = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.3, 3)
        if "bumps" in kinds:
            v = v + amp * g[:, None] * direction / np.linalg.norm(direction)
    rec.update(kinds=list(kinds), face_scale=[round(float(sx), 3), round(float(sy), 3)], nose_scale=round(float(sn), 3),
               lip_scale=round(float(sl), 3), bumps=nb)
    return v, rec
