"""First hits of rays on a triangle mesh with Intel Embree (embreex bindings).

The resampling casts thousands of reference normals into each warped scan; this
builds Embree's BVH once per mesh and answers first-hit queries. Embree works in
float32, so the mesh is shifted to its own bounding-box corner before the
conversion (coordinates stay small, precision ~1e-5 mm for face scans); callers
re-intersect the hit triangles in float64 (see :mod:`stages.resample`).
"""
import numpy as np

__all__ = ["RayScene"]


class RayScene:
    """Embree scene of a triangle mesh.

    Parameters
    ----------
    vertices : (n, 3) float, mm
    faces : (m, 3) int
    """

    def __init__(self, vertices, faces):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"vertices (n, 3) and faces (m, 3) expected, got {v.shape}, {f.shape}")
        if len(f) == 0:
            raise ValueError("cannot build a ray scene without faces")
        self.n_faces = len(f)
        # only the vertices the faces use go to Embree (its copy costs per vertex)
        used = np.zeros(len(v), bool)
        used[f.ravel()] = True
        remap = np.cumsum(used, dtype=np.int64) - 1
        v = v[used]
        self._origin = v.min(0)
        self._scene = rtcore_scene.EmbreeScene()
        # the TriangleMesh registers itself in the scene; keep a reference alive
        self._mesh = TriangleMesh(scene=self._scene,
                                  vertices=(v - self._origin).astype(np.float32),
                                  indices=remap[f].astype(np.int32))

    def first_hits(self, origins, directions):
        """Index of the first triangle hit by each ray (t > 0), -1 for none.

        Parameters
        ----------
        origins, directions : (k, 3) float (directions need not be unit)

        Returns
        -------
        (k,) int64
        """
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if len(o) == 0:
            return np.zeros(0, np.int64)
        hit = self._scene.run(np.ascontiguousarray(o - self._origin, dtype=np.float32),
                              np.ascontiguousarray(d, dtype=np.float32))
        return np.asarray(hit, dtype=np.int64)
