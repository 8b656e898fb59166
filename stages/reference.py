"""The reference template: the fixed topology of every registered face."""
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class Reference:
    """The annotated reference face (ICT narrow face area, mm).

    Attributes
    ----------
    vertices : (V, 3) float
        Reference vertices in mm (V = 6706 for the shipped template).
    faces : (F, 3) int
        Triangles among the vertices.
    normals : (V, 3) float
        Unit vertex normals, pointing out of the face.
    landmarks : (L, ) int
        Vertex indices of the L = 68 Multi-PIE landmarks p_1..p_L (for a landmark
        given as a surface point: the vertex nearest to it, which anchors its
        geodesic patch).
    landmark_names : (L, ) str
    extras : dict
        Optional named arrays shipped with the reference (e.g. region weights).
    landmark_triangles : (L, ) int or None
        Landmarks as points on the reference surface: the triangle of each
        (``mfm calibrate``); None = the landmarks are the vertices ``landmarks``.
    landmark_barycentric : (L, 3) float or None
        Barycentric coordinates of each landmark in its triangle (rows sum to 1).

    Quantities the stages derive from the reference alone (geodesic distances,
    its k-d tree) are computed once per object by :meth:`derived`; the arrays
    above are never changed.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    landmarks: np.ndarray
    landmark_names: np.ndarray
    extras: dict = field(default_factory=dict)
    landmark_triangles: np.ndarray = None
    landmark_barycentric: np.ndarray = None
    _derived: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def derived(self, key, compute):
        """``compute(self)``, memoised under the hashable ``key`` (which must name
        every argument of the computation). Not pickled: a copy sent to a worker
        recomputes its own."""
        try:
            return self._derived[key]
        except KeyError:
            value = self._derived[key] = compute(self)
            return value

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_derived"] = {}
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    @property
    def landmark_points(self):
        """(L, 3) float: the landmark positions p_i in mm (vertices, or surface
        points ``Σ_k b_ik v_{f_ik}`` when the landmarks are given as triangle +
        barycentric coordinates)."""
        if self.landmark_triangles is None:
            return self.vertices[self.landmarks]
        return surface_points(self.vertices, self.faces, self.landmark_triangles,
                              self.landmark_barycentric)

    @property
    def n_vertices(self):
        return len(self.vertices)


def surface_points(vertices, faces, triangles, barycentric):
    """Points on a mesh surface from triangle ids and barycentric coordinates.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int
    triangles : (n, ) int
        Triangle of each point.
    barycentric : (n, 3) float
        Its barycentric coordinates (rows sum to 1).

    Returns
    -------
    points : (n, 3) float
        ``Σ_k barycentric[:, k] · vertices[faces[triangles, k]]``.
    """
    corners = np.asarray(vertices, np.float64)[np.asarray(faces)[np.asarray(triangles)]]
    return np.einsum("nk,nkd->nd", np.asarray(barycentric, np.float64), corners)


def with_surface_landmarks(reference, triangles, barycentric):
    """A copy of ``reference`` whose landmarks are the given surface points.

    Parameters
    ----------
    reference : Reference
    triangles : (L, ) int
        Triangle of each landmark on the reference.
    barycentric : (L, 3) float
        Barycentric coordinates in it (rows sum to 1; clipped to >= 0 and renormalised).

    Returns
    -------
    Reference
        Same mesh, names and extras; ``landmarks`` = the vertex nearest to each point.
    """
    tri = np.asarray(triangles, np.int64).copy()
    L = len(reference.landmark_names)
    bary = np.clip(np.asarray(barycentric, np.float64), 0.0, None)
    if tri.shape != (L,) or bary.shape != (L, 3):
        raise ValueError(f"expected ({L},) triangles and ({L}, 3) barycentric coordinates, "
                         f"got {tri.shape} and {bary.shape}")
    if tri.min() < 0 or tri.max() >= len(reference.faces):
        raise ValueError("landmark triangle index out of range")
    bary = bary / bary.sum(axis=1, keepdims=True)
    points = surface_points(reference.vertices, reference.faces, tri, bary)
    corners = np.asarray(reference.faces)[tri]
    d = np.linalg.norm(np.asarray(reference.vertices)[corners] - points[:, None], axis=2)
    nearest = corners[np.arange(L), d.argmin(axis=1)].astype(np.int64)
    for a in (tri, bary, nearest):
        a.setflags(write=False)
    return Reference(vertices=reference.vertices, faces=reference.faces,
                     normals=reference.normals, landmarks=nearest,
                     landmark_names=reference.landmark_names, extras=reference.extras,
                     landmark_triangles=tri, landmark_barycentric=bary)
