"""Applications of the model: fit, repair, animate, sample (DESIGN.md §2.7, paper §1).

All functions take arrays (mm) and a :class:`stages.model.pca.RegionalModel`; none does
I/O. The model lives in the *model frame* (the reference frame its training faces
were Procrustes-aligned to); a face in a scan's frame is brought there by a
similarity (s, R, t) — applied, inverted and estimated by :mod:`stages.geometry.procrustes`
(``apply_similarity(points, s, R, t)``) — and results go back by its inverse.

Private modules: ``_basis`` (the model as φ + B w and its prior), ``_fit``
(projection fit and the fit of a scan's surface), ``_surface`` (the robust
surface fit), ``_pose`` (pose search from a piece of a face), ``_repair`` (regularised fit of a defective face, β by
cross-validation, transition measured → model), ``_animate``, ``_sample``, ``_expression`` (identity + expression:
joint fit, neutral face, transfer).
"""
from ._animate import animate, expression_weights
from ._expression import (ExpressionFit, apply_offset, fit_expression, fit_scan_expression,
                          joint_basis, transfer)
from ._basis import (MIN_VALID, ModelBasis, effective_measurements, model_basis,
                     parameter_covariance, prior_root, residual_variance)
from ._fit import FitResult, ScanFit, fit, fit_scan, plausible, resurface
from ._pose import PoseSearchParams, search_pose
from ._repair import (BETA_GRID, BETA_POSE_GRID, TRANSITIONS, RepairResult, choose_beta,
                      choose_beta_posed, fit_partial, keep_measured, repair, repair_scan, residual_field,
                      scan_correspondences)
from ._sample import sample
from ._surface import (Level, ModelSurface, ScanSurface, SurfaceFit, SurfaceFitParams,
                       robust_scale, surface_fit)

__all__ = ["MIN_VALID", "ModelBasis", "model_basis", "parameter_covariance", "prior_root",
           "residual_variance", "effective_measurements",
           "FitResult", "fit", "ScanFit", "fit_scan", "plausible", "resurface", "PoseSearchParams",
           "search_pose", "Level", "ModelSurface", "ScanSurface", "SurfaceFit", "SurfaceFitParams",
           "robust_scale", "surface_fit", "BETA_GRID", "BETA_POSE_GRID", "TRANSITIONS", "RepairResult",
           "choose_beta", "choose_beta_posed", "fit_partial", "keep_measured", "repair", "repair_scan",
           "residual_field", "scan_correspondences", "animate", "expression_weights", "sample",
           "ExpressionFit", "apply_offset", "fit_expression", "fit_scan_expression", "joint_basis",
           "transfer"]
