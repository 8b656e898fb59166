"""The ICT face/head/neck surface used by the synthetic scanner (shipped data, mm).

``neutral_face(identity, expression)`` gives the face in its *neutral frame*
(ICT coordinates: +y up, +z out of the face, origin near the head's centre),
before any pose.
"""
from functools import lru_cache
from importlib import resources

import numpy as np

N_REF = 6706      # reference template = ICT vertices [0, N_REF)
N_SYNTH = 11248   # face + head + neck surface scanned by data_synth
N_IDENTITY = 100
N_EXPRESSION = 53


def data_path(name):
    """Path of a file shipped in ``data_synth/data`` (ICT-derived, MIT: see NOTICE.md there)."""
    return resources.files("data_synth").joinpath("data", name)


@lru_cache(maxsize=None)
def load_ict():
    """The shipped ICT synthesis data (read once per process).

    Returns
    -------
    dict with
        ``neutral`` (11248, 3) float64 mm, ``faces`` (22288, 3) int64,
        ``identity_modes`` (100, 33744) float64 (mm per unit weight, w ~ N(0, 1)),
        ``expression_modes`` (53, 33744) float64 mm, ``expression_names`` (53,) str,
        ``landmarks`` (68,) int64 vertex ids (Multi-PIE order).
    """
    with data_path("ict_synth_identity.npz").open("rb") as fh:
        d = np.load(fh)
        neutral = d["neutral"].astype(np.float64)
        faces = d["faces"].astype(np.int64)
        idm = d["identity_modes"].astype(np.float64).reshape(N_IDENTITY, -1)
    with data_path("ict_synth_expression.npz").open("rb") as fh:
        e = np.load(fh)
        names = e["names"]
        exm = e["expression_modes"].astype(np.float64).reshape(N_EXPRESSION, -1)
    with data_path("ict_synth_landmarks.npz").open("rb") as fh:
        landmarks = np.load(fh)["landmarks"].astype(np.int64)
    out = dict(neutral=neutral, faces=faces, identity_modes=idm, expression_modes=exm,
               expression_names=names, landmarks=landmarks)
    for a in out.values():
        a.setflags(write=False)
    return out


def neutral_face(identity, expression=None):
    """Face, head and neck in the neutral frame for given coefficients.

    Parameters
    ----------
    identity : (100,) float
        Identity weights (w ~ N(0, I)).
    expression : (53,) float, optional
        Expression blendshape weights (0 = neutral, 1 = full).

    Returns
    -------
    (11248, 3) float64
        Vertices in mm; ``[:6706]`` are the reference vertices.
    """
    ict = load_ict()
    w = np.asarray(identity, np.float64).reshape(-1)
    if w.shape != (N_IDENTITY,):
        raise ValueError(f"identity must have {N_IDENTITY} weights, got {w.shape}")
    flat = ict["neutral"].reshape(-1) + w @ ict["identity_modes"]
    if expression is not None:
        e = np.asarray(expression, np.float64).reshape(-1)
        if e.shape != (N_EXPRESSION,):
            raise ValueError(f"expression must have {N_EXPRESSION} weights, got {e.shape}")
        nz = np.flatnonzero(e)
        if len(nz):
            flat = flat + e[nz] @ ict["expression_modes"][nz]
    return flat.reshape(-1, 3)


def pose_matrix(yaw=0.0, pitch=0.0, roll=0.0, scale=1.0, translation=(0.0, 0.0, 0.0)):
    """Similarity transform neutral frame -> scan frame, x' = s R x + t.

    Parameters
    ----------
    yaw, pitch, roll : float
        Degrees about +y (turn left/right), +x (nod) and +z (tilt), applied
        as R = R_y(yaw) R_x(pitch) R_z(roll).
    scale : float
    translation : (3,) float, mm

    Returns
    -------
    (4, 4) float64
    """
    a, b, c = np.radians([yaw, pitch, roll])
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = scale * (ry @ rx @ rz)
    m[:3, 3] = translation
    return m


def apply_pose(pose, points):
    """``points`` (n, 3) mapped by the (4, 4) ``pose``: (n, 3) float64."""
    p = np.asarray(points, np.float64)
    return p @ pose[:3, :3].T + pose[:3, 3]
