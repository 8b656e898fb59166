"""Small helpers shared by the landmark stage's modules: the stage's errors, the
input check and the geometry of directions."""
import numpy as np

from stages.geometry import icp
from stages.errors import ScanError
from stages.geometry.mesh import _cross

from ._params import LandmarkParams

STAGE = "landmarks"


def _fail(reason, message):
    return ScanError(STAGE, reason, message)


def _vector_area(v, f):
    """Vector area (3,) of a mesh, mm²: half the sum of the face cross products."""
    a = v[f[:, 0]]
    return 0.5 * _cross(v[f[:, 1]] - a, v[f[:, 2]] - a).sum(0)


def _rotation_between(a, b):
    """Rotation (3, 3) taking unit vector a onto unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(a @ b)
    if s < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.eye(3)[np.argmin(np.abs(a))]
        axis = np.cross(a, perp)
        return icp.rotation_from_vector(np.pi * axis / np.linalg.norm(axis))
    return icp.rotation_from_vector(axis / s * np.arctan2(s, c))


def _check_inputs(vertices, faces, reference, params):
    if not isinstance(params, LandmarkParams):
        raise TypeError(f"params must be LandmarkParams, got {type(params).__name__}")
    for name in ("vertices", "normals", "landmarks", "faces"):
        if not hasattr(reference, name):
            raise TypeError("reference must be a stages.template.reference.Reference")
    try:
        v, f = icp.check_mesh(vertices, faces, min_vertices=0)
    except ValueError as e:
        if "NaN" in str(e):
            raise _fail("nan", "scan vertices contain NaN or Inf") from None
        if "out of range" in str(e):
            raise _fail("bad_faces", str(e)) from None
        raise
    if len(v) < params.min_vertices or len(f) < params.min_vertices // 2:
        raise _fail("too_little_data",
                    f"scan has {len(v)} vertices and {len(f)} faces; at least "
                    f"{params.min_vertices} vertices are needed")
    return v, f
