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
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    landmarks: np.ndarray
    landmark_names: np.ndarray
    extras: dict = field(default_factory=dict)

    @property
    def landmark_points(self):
        """(L, 3) float: the landmark positions p_i in mm."""
        return self.vertices[self.landmarks]

    @property
    def n_vertices(self):
        return len(self.vertices)
