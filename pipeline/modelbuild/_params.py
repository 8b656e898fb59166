"""The model build's parameters (catalog ``model:``): one frozen dataclass, validated
in one place."""
from dataclasses import dataclass, fields

from stages.errors import InputError
from stages.params import StageParams

from ._colour_params import colour_model_params

VERSION = "2"   # 2: model/prior_cov (the joint prior of fit, repair, sample)
MODEL_FLAG = "model_outlier"

_INT_FIELDS = ("components", "rank", "chunk", "procrustes_rounds", "fill_rounds", "min_scans")
_FLOAT_FIELDS = ("beta", "outlier_p", "outlier_max_fraction")


def _is_int(v):
    return isinstance(v, int) and not isinstance(v, bool)


@dataclass(frozen=True)
class ModelParams(StageParams):
    """Parameters of the model build (catalog ``model:``; DESIGN.md §2.5–2.6).

    Attributes
    ----------
    components : int
        c, principal components kept per region (>= 1, at most ``rank``).
    rank : int
        r, rank kept by the incremental SVD summaries that the tree reduction merges
        (r >> c; the merged model is exact up to rank r).
    chunk : int
        Scans per leaf of the Dask tree reduction (memory O(chunk · V)).
    procrustes_rounds : int
        Rounds of generalised Procrustes (similarity, valid vertices); 0 aligns every
        face to the reference only.
    fill_rounds : int
        PCA passes (>= 1): the first fills the missing vertices from the warp, each
        later one from the previous pass's model.
    beta : float
        Prior weight β (mm²) of the model fill (``stages.model.pca.project_partial``), >= 0.
    outlier_p : float
        QC: a face whose χ²-type outlier p-value (``stages.model.model_quality``) is below
        this is flagged ``model_outlier`` and left out of the rebuilt model.
    outlier_max_fraction : float
        At most this fraction of the scans is flagged by the QC (the worst first).
    qc : bool
        LSFM-style QC: score every face, flag the outliers, rebuild without them.
    min_scans : int
        Fewer usable scans than this: no model (InputError).
    partitions : int or None
        P, partitions folded chunk by chunk and merged by the tree; None: the
        workers' threads (2 without a Dask client).
    """

    components: int = 5
    rank: int = 64
    chunk: int = 32
    procrustes_rounds: int = 3
    fill_rounds: int = 2
    beta: float = 1.0
    outlier_p: float = 1e-4
    outlier_max_fraction: float = 0.1
    qc: bool = True
    min_scans: int = 3
    partitions: int = None

    def __post_init__(self):
        p = self.partitions
        if p is not None and (not _is_int(p) or p < 1):
            raise ValueError(f"model.partitions must be null or an integer >= 1, not {p!r}")
        for k in _INT_FIELDS:
            v = getattr(self, k)
            if not _is_int(v) or v < (0 if k.endswith("rounds") else 1):
                raise ValueError(f"model.{k} must be a positive integer, not {v!r}")
        if self.fill_rounds < 1:
            raise ValueError("model.fill_rounds must be >= 1")
        if self.rank < self.components:
            raise ValueError(f"model.rank ({self.rank}) must be >= components "
                             f"({self.components})")
        for k in _FLOAT_FIELDS:
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise ValueError(f"model.{k} must be a number >= 0, not {v!r}")
            object.__setattr__(self, k, float(v))
        object.__setattr__(self, "qc", bool(self.qc))


#: the defaults as a plain dict (``ModelParams().to_dict()``)
DEFAULTS = ModelParams().to_dict()


def as_model_params(params=None):
    """``params`` as :class:`ModelParams`: None (defaults), a ModelParams, or a mapping
    of fields (missing ones take their defaults; unknown or bad ones: ValueError)."""
    if isinstance(params, ModelParams):
        return params
    return ModelParams.from_dict(params)


def model_params(catalog):
    """:class:`ModelParams` of the catalog's ``model:`` section (InputError if bad)."""
    sec = dict((catalog or {}).get("model") or {})
    if "colour" in sec:             # the colour model's own mapping (._colour_params)
        colour_model_params(catalog)
        sec.pop("colour")
    known = [f.name for f in fields(ModelParams)] + ["colour"]
    bad = set(sec) - set(known)
    if bad:
        raise InputError(f"catalog model: unknown key(s) {', '.join(sorted(bad))} "
                         f"(known: {', '.join(known)})")
    try:
        return ModelParams(**sec)
    except ValueError as exc:
        raise InputError(f"catalog {exc}")
