"""Building the regional model over the store (DESIGN.md §2.5–2.6): generalised
Procrustes, missing-vertex filling, the incremental PCA as a Dask tree reduction
over chunks of scans, the LSFM-style χ² quality control, the ``model/`` group.

Every pass over the data is a ``dask.bag`` over chunks of scan ids split into P
partitions (P = the workers' threads): inside a partition each chunk is loaded,
aligned, filled and summarised in turn and merged into the partition's running
summary at once; the P partials are combined by ``Bag.reduction(..., split_every=2)``
(a binary tree). Memory is O(chunk · V + P · r · 3V_k), independent of the number of
scans. Passes:

1. Procrustes means (``procrustes_rounds``): align every face (valid vertices) to
   the current target (round 0: the reference), sum and count → new mean,
   re-aligned to the reference (frame and scale stay the reference's).
2. PCA (``fill_rounds``): align to the final mean; fill the missing vertices —
   round 0 from the warp (``registered`` already holds the warp fills), later rounds
   from the previous model (``project_partial`` on the valid vertices); per region
   ``summarize`` at rank r; ``merge`` pairwise.
3. QC: project every face; score its whitened parameters (Mahalanobis over the K·c
   values, χ²_{Kc}-type p-value, see ``stages.model.model_quality``); flag p < ``outlier_p``
   (at most ``outlier_max_fraction`` of the scans, the worst first), rebuild
   without them, score again with the clean model.

Modules (private; every public name is importable from ``pipeline.modelbuild``):
``_params`` (:class:`ModelParams`), ``_reduce`` (face sources, the Dask reduction),
``_store`` (the ``model/`` group, build and load), ``_export`` (``model.npz``, PLY),
``_evaluate`` (C, G, S, DESIGN.md §4).
"""
from ._evaluate import (evaluate_faces, evaluate_store, plot_evaluation, split_model,
                        split_train_test)
from ._export import export_model
from ._params import DEFAULTS, MODEL_FLAG, VERSION, ModelParams, as_model_params, model_params
from ._reduce import ArrayFaces, StoreFaces, _prepared, build_from_arrays, reduce_model
from ._store import (build_model, load_model, load_training_faces, model_fingerprint, model_info,
                     usable_scans, write_model)

__all__ = [
    "VERSION", "MODEL_FLAG", "DEFAULTS", "ModelParams", "as_model_params", "model_params",
    "StoreFaces", "ArrayFaces", "reduce_model", "build_from_arrays",
    "usable_scans", "model_fingerprint", "write_model", "build_model", "load_model",
    "model_info", "load_training_faces", "export_model",
    "evaluate_faces", "split_train_test", "split_model", "evaluate_store", "plot_evaluation",
]
