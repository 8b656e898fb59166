"""Plain helper functions shared by tests (import as ``from helpers import ...``)."""
import numpy as np


def ict_faces(ict, n, seed):
    """n faces neutral + Σ w_i mode_i, w ~ N(0, I_100) (mm, reference frame)."""
    neutral, modes = ict
    w = np.random.default_rng(seed).standard_normal((n, len(modes)))
    return neutral + np.einsum("nm,mvk->nvk", w, modes)


def random_pose(rng):
    """A random similarity (scale, rotation (3,3), translation (3,)) ."""
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    Q *= np.sign(np.linalg.det(Q))
    return rng.uniform(0.9, 1.1), Q, rng.uniform(-200, 200, 3)
