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
        Vertex indices of the L = 68 Multi-PIE landmarks p_1..p_L.
    landmark_names : (L, ) str
    extras : dict
        Optional named arrays shipped with the reference (e.g. region weights).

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
        """(L, 3) float: the landmark positions p_i in mm."""
        return self.vertices[self.landmarks]

    @property
    def n_vertices(self):
        return len(self.vertices)
