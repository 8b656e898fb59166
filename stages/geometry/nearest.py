"""Nearest-neighbour queries on 3D points (and the landmark stage's 6-D oriented points):
the k-d tree of the ICP and the resampling.

A thin wrapper over pykdtree's ``KDTree`` with scipy's ``cKDTree.query``
conventions (float64 distances, int64 indices, ``len(points)`` and ``inf``
where nothing lies within ``distance_upper_bound``). pykdtree answers the
stages' many small nearest-vertex queries about 1.5x faster than cKDTree on
one core (``benchmarks/nearest.py``); the results are the same nearest
vertices. Queries use OpenMP threads when ``OMP_NUM_THREADS`` allows.
"""
import numpy as np
from pykdtree.kdtree import KDTree as _PyKDTree

__all__ = ["KDTree"]


class KDTree:
    """k-d tree over ``points`` (n, 3) float, or (n, ``dim``) with ``dim`` given.

    Attributes
    ----------
    data : (n, dim) float64, the indexed points (not copied when already float64
        and C-contiguous)

    ``leafsize``: points per leaf (pykdtree's, default 16); larger leaves build
    faster and answer the same neighbours (a tree over many points queried a few
    times: 64 builds + queries ~25% faster on 437k points).
    """

    def __init__(self, points, dim=3, leafsize=16):
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != dim:
            raise ValueError(f"points must have shape (n, {dim}), got {pts.shape}")
        if len(pts) == 0:
            raise ValueError("cannot index zero points")
        self.data = pts
        self._tree = _PyKDTree(pts, leafsize=int(leafsize))

    def __len__(self):
        return len(self.data)

    def query(self, points, k=1, distance_upper_bound=np.inf, eps=0.0):
        """The ``k`` nearest indexed points of each of ``points`` (q, dim).

        ``eps`` > 0: approximate, each returned point is within (1 + eps) times the
        distance of the true nearest one (faster).

        Returns
        -------
        distance : (q,) or (q, k) float, mm (``inf`` if none within the bound)
        index : (q,) or (q, k) int64 (``len(self)`` if none)
        """
        q = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, self.data.shape[1])
        if len(q) == 0:
            shape = (0,) if k == 1 else (0, k)
            return np.zeros(shape), np.zeros(shape, np.int64)
        ub = float(distance_upper_bound)
        d, i = self._tree.query(q, k=int(k), eps=float(eps),
                                distance_upper_bound=ub if np.isfinite(ub) else None)
        return np.asarray(d, dtype=np.float64), i.astype(np.int64)
