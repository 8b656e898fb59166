"""The reference template and its annotations: the mesh every scan is registered
to, its landmarks (vertices or surface points), its five model regions with their
blending weights, and the calibration of its landmarks to a lab's convention.

Modules: ``reference`` (:class:`~stages.template.reference.Reference`,
``prepare_reference`` for a user's own template), ``regions`` (DESIGN.md §2.5.3),
``calibrate`` (landmarks carried to the reference and averaged). Stands on
``stages.geometry``; the registration, the model and the applications stand on it.
"""
