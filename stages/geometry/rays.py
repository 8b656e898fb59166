"""Hits of rays on a triangle mesh with Intel Embree (through point-cloud-utils).

The resampling casts thousands of reference normals into each warped scan and the
quality signals cast lines through each cleaned scan; this builds Embree's BVH once
per mesh and answers first-hit queries. point-cloud-utils hands the arrays to Embree
in C++ (a 70,000-triangle scene in ~0.05 s, where embreex's per-element copy took
~0.4 s). Embree works in float32, so the mesh is shifted to its own bounding-box
corner before the conversion (coordinates stay small, precision ~1e-5 mm for face
scans); callers re-intersect the hit triangles in float64 (see :mod:`stages.registration.resample`).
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
        from point_cloud_utils import RayMeshIntersector

        v = np.asarray(vertices, dtype=np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"vertices (n, 3) and faces (m, 3) expected, got {v.shape}, {f.shape}")
        if len(f) == 0:
            raise ValueError("cannot build a ray scene without faces")
        self.n_faces = len(f)
        # only the vertices the faces use go to Embree
        used = np.zeros(len(v), bool)
        used[f.ravel()] = True
        remap = np.cumsum(used, dtype=np.int64) - 1
        v = v[used]
        self._origin = v.min(0)
        self._scene = RayMeshIntersector(np.ascontiguousarray(v - self._origin, dtype=np.float32),
                                         np.ascontiguousarray(remap[f], dtype=np.int32))

    def first_hits(self, origins, directions, t_max=np.inf):
        """Index of the first triangle hit by each ray (0 < t <= t_max), -1 for none.

        Parameters
        ----------
        origins, directions : (k, 3) float (directions need not be unit; t is in
            units of their length)
        t_max : float

        Returns
        -------
        (k,) int64
        """
        return self.first_hits_t(origins, directions, t_max)[0]

    def first_hits_t(self, origins, directions, t_max=np.inf):
        """:meth:`first_hits` and the ray parameter of each hit.

        Returns
        -------
        triangle : (k,) int64
            -1 = no hit.
        t : (k,) float64
            inf where no hit (float32 precision: re-intersect for exact values).
        """
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if len(o) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        f, _, t = self._scene.intersect_rays(
            np.ascontiguousarray(o - self._origin, dtype=np.float32),
            np.ascontiguousarray(d, dtype=np.float32), ray_far=float(t_max))
        # (point-cloud-utils squeezes the result of a single ray)
        f = np.asarray(f, dtype=np.int64).reshape(-1)
        t = np.where(f >= 0, np.asarray(t, dtype=np.float64).reshape(-1), np.inf)
        return f, t

    def all_hits(self, origins, directions, t_max, max_hits=16):
        """Every triangle each ray crosses within 0 < t <= t_max (rays re-cast from
        just beyond each hit, at most ``max_hits`` per ray).

        Parameters
        ----------
        origins, directions : (k, 3) float; directions unit length
        t_max : float, mm

        Returns
        -------
        ray, triangle : (h,) int64
            One row per hit, in order of t within each ray.
        t : (h,) float64
            Distance from the ray's origin, mm (float32 precision).
        """
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        rays, tris, ts = [], [], []
        idx, start = np.arange(len(o)), np.zeros(len(o))
        for _ in range(max_hits):
            if len(idx) == 0:
                break
            f, t = self.first_hits_t(o[idx] + start[:, None] * d[idx], d[idx], t_max)
            t_abs = start + t
            hit = t_abs <= t_max                  # (inf where no hit)
            idx, f, t_abs = idx[hit], f[hit], t_abs[hit]
            rays.append(idx), tris.append(f), ts.append(t_abs)
            start = t_abs + 1e-4                  # step over the hit (mm)
            go = start < t_max
            idx, start = idx[go], start[go]
        if not rays:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        ray, tri, t = (np.concatenate(a) for a in (rays, tris, ts))
        order = np.lexsort((t, ray))
        return ray[order], tri[order], t[order]
