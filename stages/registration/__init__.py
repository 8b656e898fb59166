"""Semantic registration of one scan to the reference (DESIGN.md §2.1-2.4, paper §2):
``cleanup`` (PyMeshLab), ``workcopy`` (the working copy of a dense scan),
``landmarks`` (three-stage ICP), ``warp`` (thin-plate spline), ``resample`` (normal
ray casting, the map-back), ``register`` (the stages composed, for one scan).
Stands on ``stages.geometry`` and ``stages.template``.
"""
