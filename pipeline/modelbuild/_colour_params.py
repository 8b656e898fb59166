"""The colour model's parameters (catalog ``model: colour:``; DESIGN.md §2.8): a frozen
dataclass validated here, apart from :mod:`._colour` so that the catalog's ``model:``
check (:func:`._params.model_params`) can validate it without the model's machinery."""
import dataclasses
from dataclasses import dataclass

from stages.errors import InputError

#: the colour spaces a catalog may name (``linear_rgb`` is ``linear``)
SPACE_NAMES = {"lab": "lab", "linear_rgb": "linear", "linear": "linear", "srgb": "srgb"}


@dataclass(frozen=True)
class ColourModelParams:
    """Parameters of the colour model (catalog ``model: colour:``; DESIGN.md §2.8).

    Attributes
    ----------
    space : str
        The colour space of the PCA: ``lab`` (CIELAB, the default: the lowest held-out
        ΔE, benchmarks/results/colour.json), ``linear_rgb`` (or ``linear``) or ``srgb``.
    components : int
        Colour components per region (>= 1, at most ``rank``).
    rank : int
        Rank kept by the incremental summaries.
    fill_rounds : int
        PCA passes (>= 1): the first fills missing colour from the mean, each later one
        from the previous pass's model.
    beta : float
        Prior weight of the model fill (space units², >= 0).
    min_scans : int
        Fewer coloured scans than this: no colour model.
    chunk : int
        Scans per task of the reduction.
    """

    space: str = "lab"
    components: int = 5
    rank: int = 64
    fill_rounds: int = 2
    beta: float = 1.0
    min_scans: int = 3
    chunk: int = 32

    def __post_init__(self):
        if self.space not in SPACE_NAMES:
            raise ValueError(f"model.colour.space must be one of {', '.join(SPACE_NAMES)}, "
                             f"not {self.space!r}")
        object.__setattr__(self, "space", SPACE_NAMES[self.space])
        for k in ("components", "rank", "fill_rounds", "min_scans", "chunk"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"model.colour.{k} must be an integer >= 1, not {v!r}")
        if self.rank < self.components:
            raise ValueError(f"model.colour.rank ({self.rank}) must be >= components "
                             f"({self.components})")
        b = self.beta
        if isinstance(b, bool) or not isinstance(b, (int, float)) or not b >= 0:
            raise ValueError(f"model.colour.beta must be a number >= 0, not {b!r}")
        object.__setattr__(self, "beta", float(b))

    def to_dict(self):
        return dict(self.__dict__)


def colour_model_params(catalog):
    """:class:`ColourModelParams` of the catalog's ``model: colour:`` mapping (absent: the
    defaults). InputError, one line naming the key, when it is not a mapping, has an
    unknown key or a bad value."""
    sec = ((catalog or {}).get("model") or {}).get("colour")
    if sec is None:
        return ColourModelParams()
    if not isinstance(sec, dict):
        raise InputError("catalog model.colour must be a mapping (space, components, ...), "
                         f"not {sec!r}")
    known = [f.name for f in dataclasses.fields(ColourModelParams)]
    bad = set(sec) - set(known)
    if bad:
        raise InputError(f"catalog model.colour: unknown key(s) {', '.join(sorted(map(str, bad)))}"
                         f" (known: {', '.join(known)})")
    try:
        return ColourModelParams(**sec)
    except ValueError as exc:
        raise InputError(f"catalog {exc}")
