"""Stage parameters: frozen dataclasses with a plain-dict round trip (catalog, CLI,
fingerprints)."""
from dataclasses import asdict, fields


class StageParams:
    """Mixin for a stage's frozen parameter dataclass.

    ``to_dict()`` gives plain values (tuples as lists) for YAML/JSON and
    fingerprints; ``from_dict(d)`` is its inverse (lists become tuples) and
    rejects unknown keys with ``ValueError``."""

    def to_dict(self):
        """Plain dict (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d):
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        d = dict(d or {})
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} parameter(s): {', '.join(sorted(unknown))}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
