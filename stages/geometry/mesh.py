"""Free functions on triangle meshes (libigl style): ``vertices (n, 3) float``,
``faces (m, 3) int``. Shared by the stages; pure numpy."""
import numpy as np

__all__ = ["face_normals", "vertex_normals", "boundary_vertices"]

def face_normals(vertices, faces):
    """Unit face normals (m, 3) and areas (m,) (mm²); zero normal for degenerate faces."""
    tri = vertices[faces]
    cr = _cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(cr, axis=1)
    out = np.zeros_like(cr)
    ok = norm > 0
    out[ok] = cr[ok] / norm[ok, None]
    return out, 0.5 * norm


def vertex_normals(vertices, faces):
    """Area-weighted unit vertex normals.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    (n, 3) float
        Unit normals (right-hand rule of the face winding); vertices in no
        (non-degenerate) face get a zero vector.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    a = v[f[:, 0]]
    fn = _cross(v[f[:, 1]] - a, v[f[:, 2]] - a)                  # |fn| = 2 area
    idx = f.ravel()
    vn = np.empty_like(v)
    for c in range(3):
        vn[:, c] = np.bincount(idx, weights=np.repeat(fn[:, c], 3), minlength=len(v))
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, norm, out=np.zeros_like(vn), where=norm > 0)


def boundary_vertices(faces, n_vertices):
    """Vertices on the mesh border or on a hole rim.

    A vertex is on the boundary when it belongs to an edge used by exactly one
    face (also edges used by more than two faces are counted: non-manifold).

    Returns
    -------
    (n_vertices,) bool
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    out = np.zeros(int(n_vertices), dtype=bool)
    if len(f) == 0:
        return out
    a = f.ravel()                                     # edge (a, b) of each corner
    b = np.roll(f, -1, axis=1).ravel()
    key = np.minimum(a, b) * np.int64(n_vertices) + np.maximum(a, b)
    key.sort()
    # run lengths of equal keys
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    bad = key[starts[counts != 2]]
    out[bad // n_vertices] = True
    out[bad % n_vertices] = True
    return out


def _cross(a, b):
    """Row-wise cross product of (k, 3) arrays (faster than np.cross for small rows)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out
