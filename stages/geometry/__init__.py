"""Geometry primitives on ``(V, F)`` arrays (mm): the floor every other floor of
``stages`` stands on; it imports nothing else of ``stages`` but ``errors``/``params``.

Modules: ``mesh`` (face/vertex normals, boundaries, edge graphs), ``nearest``
(k-d trees, pykdtree), ``rays`` (ray casting, Embree), ``surface`` (closest points
on triangles, barycentric coordinates, point-to-surface distance), ``icp``
(point-to-plane ICP: rigid, similarity, affine), ``procrustes`` (similarity
Procrustes and its generalised form), ``colour`` (colour spaces and CIEDE2000: the
colour primitives beside the geometric ones).
"""
