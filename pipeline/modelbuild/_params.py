"""The model build's parameters (catalog ``model:``, and its ``application:`` mapping):
frozen dataclasses, validated in one place."""
from dataclasses import dataclass, fields

from stages.errors import InputError
from stages.params import StageParams

from ._colour_params import colour_model_params

VERSION = "2"   # 2: model/prior_cov (the joint prior of fit, repair, sample)
MODEL_FLAG = "model_outlier"

APPLICATION_KINDS = ("global", "regional", "none")
APPLICATION_ROLES = ("application", "pose")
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


@dataclass(frozen=True)
class ApplicationModelParams(StageParams):
    """Parameters of the application model (catalog ``model: application:``).

    Attributes
    ----------
    kind : str
        ``global`` (one region, the whole face), ``regional`` (the catalog's regions and
        blending) or ``none`` (fit and repair use the descriptor model alone).
    components : int
        N, components of the application model (per region for ``regional``); >= 1 and
        at most ``model.rank`` (not given: 50, or the rank when it is smaller); a store
        with n < N + 1 training faces keeps n − 1.
    role : str
        How ``mfm fit`` / ``mfm repair`` use it: ``application`` (the face is fitted
        with it; the descriptor is the projection of the fitted face) or ``pose`` (the
        descriptor model is fitted, its pose refined by the application model).
    resurface : bool
        Move each training face into the descriptor model's correspondence first
        (:func:`stages.applications.resurface`: the model's point-to-plane fit to the
        face's surface, each vertex then moved along its normal onto the surface, the
        residual tail left out). Off by default: on held-out scans it lowers the
        true-pose ratio of full fits (0.55 -> 0.46) and halves (0.50 -> 0.46) but not
        the commands' own (partial 0.59 -> 0.76, full fit 0.37 -> 0.40; issue 30,
        benchmarks/results/repair_control.json).
    """

    kind: str = "global"
    components: int = 50
    role: str = "application"
    resurface: bool = False

    def __post_init__(self):
        if self.kind not in APPLICATION_KINDS:
            raise ValueError("model.application.kind must be one of "
                             f"{', '.join(APPLICATION_KINDS)}, not {self.kind!r}")
        c = self.components
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise ValueError(f"model.application.components must be an integer >= 1, "
                             f"not {c!r}")
        if not isinstance(self.resurface, bool):
            raise ValueError(f"model.application.resurface must be true or false, "
                             f"not {self.resurface!r}")
        if self.role not in APPLICATION_ROLES:
            raise ValueError("model.application.role must be one of "
                             f"{', '.join(APPLICATION_ROLES)}, not {self.role!r}")


def application_params(catalog, rank=None):
    """:class:`ApplicationModelParams` of the catalog's ``model: application:`` (InputError,
    one line, when it is not a mapping, has an unknown key or a bad value, or asks for
    more components than ``rank``)."""
    sec = ((catalog or {}).get("model") or {}).get("application")
    if sec is None:
        sec = {}
    if not isinstance(sec, dict):
        raise InputError("catalog model.application must be a mapping (kind, components, "
                         f"role), not {sec!r}")
    known = [f.name for f in fields(ApplicationModelParams)]
    bad = set(sec) - set(known)
    if bad:
        raise InputError(f"catalog model.application: unknown key(s) {', '.join(sorted(bad))} "
                         f"(known: {', '.join(known)})")
    sec = dict(sec)
    if rank is not None and "components" not in sec:
        sec["components"] = min(ApplicationModelParams.components, int(rank))
    try:
        p = ApplicationModelParams(**sec)
    except ValueError as exc:
        raise InputError(f"catalog {exc}")
    if rank is not None and p.kind != "none" and p.components > rank:
        raise InputError(f"catalog model.application.components ({p.components}) must be <= "
                         f"model.rank ({rank}): the summaries keep rank {rank}")
    return p


def model_params(catalog):
    """:class:`ModelParams` of the catalog's ``model:`` section (InputError if bad; its
    ``application:`` mapping is :func:`application_params`', validated here too)."""
    sec = dict((catalog or {}).get("model") or {})
    if "colour" in sec:             # the colour model's own mapping (._colour_params)
        colour_model_params(catalog)
        sec.pop("colour")
    has_app = "application" in sec
    sec.pop("application", None)
    known = [f.name for f in fields(ModelParams)] + ["colour"] + ["application"]
    bad = set(sec) - set(known)
    if bad:
        raise InputError(f"catalog model: unknown key(s) {', '.join(sorted(bad))} "
                         f"(known: {', '.join(known)})")
    try:
        p = ModelParams(**sec)
    except ValueError as exc:
        raise InputError(f"catalog {exc}")
    if has_app:
        application_params(catalog, p.rank)
    return p
