"""A virtual range scanner: a regular grid of rays from a viewpoint, cast with
Embree (trimesh + embreex) against a triangle mesh. Hits become vertices, grid
neighbours become triangles (two per grid cell), and no triangle spans a depth
jump, so the result has the topology of a range image, not of the source mesh.
"""
from dataclasses import dataclass

import numpy as np


@dataclass
class RangeScan:
    """The raw output of :func:`range_scan` (before defects).

    Attributes
    ----------
    points : (n, 3) float64
        Hit points in mm (exact ray/plane intersections in float64).
    directions : (n, 3) float64
        Unit ray directions of the hits (range noise acts along them).
    ranges : (n,) float64
        Distance from the viewpoint, mm.
    triangle : (n,) int64
        Index of the source triangle each ray hit.
    barycentric : (n, 3) float64
        Barycentric coordinates of the hit in that triangle.
    faces : (m, 3) int64
        Grid triangles among the hits, oriented towards the viewpoint.
    grid : (n, 2) int64
        (row, column) of each hit in the ray grid.
    spacing : float
        Angular grid step (tangent units); the lateral sampling is ``ranges * spacing`` mm.
    origin : (3,) float64
        The viewpoint.
    """

    points: np.ndarray
    directions: np.ndarray
    ranges: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray
    faces: np.ndarray
    grid: np.ndarray
    spacing: float
    origin: np.ndarray


def _cast(intersector, vertices, faces, origin, dirs):
    """First hits of rays from ``origin``: (tri (k,) int, t (k,) float) with -1 / nan for misses.

    The hit distance is recomputed in float64 against the hit triangle's plane
    (Embree works in float32)."""
    tri = intersector.intersects_first(np.broadcast_to(origin, dirs.shape), dirs)
    t = np.full(len(dirs), np.nan)
    hit = tri >= 0
    if hit.any():
        v = vertices[faces[tri[hit]]]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        den = np.einsum("ij,ij->i", n, dirs[hit])
        with np.errstate(divide="ignore", invalid="ignore"):
            t[hit] = np.einsum("ij,ij->i", n, v[:, 0] - origin) / den
    return tri, t


def _grid_dirs(u0, v0, spacing, shape):
    rows, cols = shape
    u = u0 + spacing * np.arange(cols)
    v = v0 + spacing * np.arange(rows)
    uu, vv = np.meshgrid(u, v)                      # (rows, cols)
    d = np.stack([uu, vv, -np.ones_like(uu)], axis=-1).reshape(-1, 3)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def range_scan(vertices, faces, origin, target_points=35000, max_edge=5.0,
               min_cos=0.1):
    """Scan a mesh with a perspective grid of rays looking along -z.

    The field of view is the mesh's projected bounding box; a coarse pass
    measures the fraction of rays that hit, then the grid step is chosen so
    that about ``target_points`` rays hit the surface.

    Parameters
    ----------
    vertices : (V, 3) float
        Mesh in the scanner frame, mm; it must lie in front of (below in z) ``origin``.
    faces : (F, 3) int
    origin : (3,) float
        Viewpoint, mm. Rays look along -z.
    target_points : int
        Wanted number of hits (before grazing hits are dropped).
    max_edge : float
        A grid triangle is dropped when an edge is longer than ``max_edge``
        lateral sample spacings (a depth jump or a grazing surface).
    min_cos : float
        Hits whose surface normal makes an angle with the ray of more than
        ``arccos(min_cos)`` are dropped (grazing), as are back-face hits.

    Returns
    -------
    RangeScan
    """
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    origin = np.asarray(origin, np.float64).reshape(3)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(faces) == 0:
        raise ValueError("range_scan needs a triangle mesh: vertices (V, 3), faces (F, 3)")
    depth = origin[2] - vertices[:, 2]
    if (depth <= 1.0).any():
        raise ValueError("the mesh must lie in front of the viewpoint (z < origin z)")
    if target_points < 100:
        raise ValueError(f"target_points must be >= 100, got {target_points}")

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    ray = RayMeshIntersector(mesh)
    uv = (vertices[:, :2] - origin[:2]) / depth[:, None]     # tangent-plane coordinates
    lo, hi = uv.min(0), uv.max(0)
    ext = hi - lo

    # coarse pass: hit fraction of the field of view
    cs = max(ext) / 96.0
    cshape = (int(ext[1] / cs) + 1, int(ext[0] / cs) + 1)
    ctri, _ = _cast(ray, vertices, faces, origin, _grid_dirs(lo[0], lo[1], cs, cshape))
    frac = max((ctri >= 0).mean(), 1e-3)
    spacing = float(np.sqrt(ext[0] * ext[1] * frac / target_points))
    shape = (int(ext[1] / spacing) + 1, int(ext[0] / spacing) + 1)

    dirs = _grid_dirs(lo[0], lo[1], spacing, shape)
    tri, t = _cast(ray, vertices, faces, origin, dirs)
    hit = tri >= 0
    fn = mesh.face_normals
    cosang = np.full(len(dirs), 0.0)
    cosang[hit] = -np.einsum("ij,ij->i", fn[tri[hit]], dirs[hit])   # > 0: front face
    ok = hit & np.isfinite(t) & (t > 0) & (cosang >= min_cos)

    idx = np.full(len(dirs), -1, np.int64)
    idx[ok] = np.arange(ok.sum())
    grid_idx = idx.reshape(shape)
    a = grid_idx[:-1, :-1].ravel()
    b = grid_idx[:-1, 1:].ravel()
    c = grid_idx[1:, :-1].ravel()
    d = grid_idx[1:, 1:].ravel()
    # image rows grow with +y, columns with +x; (a, b, d) is counter-clockwise seen from +z
    cand = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    cand = cand[(cand >= 0).all(1)]

    points = origin + dirs[ok] * t[ok, None]
    ranges = t[ok]
    e = points[cand] - points[np.roll(cand, 1, axis=1)]
    elen = np.linalg.norm(e, axis=2).max(1)
    lateral = ranges[cand].min(1) * spacing
    tris = cand[elen <= max_edge * lateral]

    ht = tri[ok]
    bary = trimesh.triangles.points_to_barycentric(vertices[faces[ht]], points)
    rc = np.stack(np.unravel_index(np.flatnonzero(ok), shape), 1)
    return RangeScan(points=points, directions=dirs[ok], ranges=ranges, triangle=ht,
                     barycentric=bary, faces=tris.astype(np.int64), grid=rc,
                     spacing=spacing, origin=origin)
