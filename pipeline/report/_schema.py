"""The per-scan table's schema (:data:`SCHEMA`) and its check."""
import numpy as np

from stages.errors import InputError

from .. import stagetable


def _stages():
    return stagetable.names()


def _optional():
    return [s.name for s in stagetable.STAGES if not s.required]


STAGES = _stages()           # the stage table's names when this module was imported
STATUSES = ("ok", "flagged", "failed", "pending")


class SchemaError(InputError):
    """The per-scan table breaks :data:`SCHEMA` (a column's type or range)."""


def current_schema():
    """The per-scan table's schema for the stage table as it is now (a stage registered
    at run time adds its columns): column -> kind (str/int/float), nullable, range or
    allowed values. :data:`SCHEMA` is its value at import."""
    return _schema(_stages(), _optional())


def _schema(stages, optional):
    return {
    "scan_id": dict(kind="str", nullable=False),  # a rejected duplicate id repeats an id
    "status": dict(kind="str", nullable=False, allowed=STATUSES),
    "last_stage": dict(kind="str", nullable=True, allowed=stages),
    "failed_stage": dict(kind="str", nullable=True),
    "reasons": dict(kind="str", nullable=False),
    "message": dict(kind="str", nullable=True),
    "cleanup_removed": dict(kind="float", nullable=True, min=0),
    "cleanup_removed_fraction": dict(kind="float", nullable=True, min=0, max=1),
    "coverage": dict(kind="float", nullable=True, min=0, max=1),
    "supported": dict(kind="float", nullable=True, min=0, max=1),
    "fit_coverage": dict(kind="float", nullable=True, min=0, max=1),
    "landmark_median": dict(kind="float", nullable=True, min=0),
    "landmark_worst": dict(kind="float", nullable=True, min=0),
    "worst_landmark": dict(kind="float", nullable=True, min=0, max=67),
    "registration_residual": dict(kind="float", nullable=True, min=0),
    "double_surface": dict(kind="float", nullable=True, min=0, max=1),
    "scale": dict(kind="float", nullable=True, min=0),
    "outlier_chi2": dict(kind="float", nullable=True, min=0),
    "outlier_p": dict(kind="float", nullable=True, min=0, max=1),
    "colour_source": dict(kind="str", nullable=True, allowed=("vertex", "texture", "none")),
    "colour_coverage": dict(kind="float", nullable=True, min=0, max=1),
    "colour_L": dict(kind="float", nullable=True, min=0, max=100),
    "colour_a": dict(kind="float", nullable=True, min=-200, max=200),
    "colour_b": dict(kind="float", nullable=True, min=-200, max=200),
    "colour_chroma": dict(kind="float", nullable=True, min=0),
    "colour_srgb": dict(kind="str", nullable=True, pattern="#[0-9a-f]{6}"),
    "colour_z": dict(kind="float", nullable=True, min=0),
    "colour_chi2": dict(kind="float", nullable=True, min=0),
    "colour_p": dict(kind="float", nullable=True, min=0, max=1),
    "colour_flags": dict(kind="str", nullable=True),
    "subject": dict(kind="str", nullable=True),
    "expression": dict(kind="str", nullable=True),
    "metadata": dict(kind="str", nullable=True),
    **{f"{s}_reason": dict(kind="str", nullable=True) for s in optional},
    **{f"seconds_{s}": dict(kind="float", nullable=True, min=0) for s in stages},
    "seconds_total": dict(kind="float", nullable=False, min=0),
    }


SCHEMA = current_schema()


def validate_table(df, schema=None):
    """Check ``df`` against ``schema`` (columns, kinds, nulls, ranges, allowed values,
    uniqueness, pattern); raises :class:`SchemaError` naming the column and a bad row."""
    import pandas as pd   # lazy: a build whose report is up to date never loads pandas

    schema = current_schema() if schema is None else schema

    missing = [c for c in schema if c not in df.columns]
    if missing:
        raise SchemaError(f"report table lacks column(s) {', '.join(missing)}")
    extra = [c for c in df.columns if c not in schema]
    if extra:
        raise SchemaError(f"report table has undeclared column(s) {', '.join(extra)}")
    for col, rule in schema.items():
        s = df[col]
        null = s.isna()
        if null.any() and not rule.get("nullable", False):
            raise SchemaError(f"report column {col!r}: null in row {int(np.flatnonzero(null)[0])}")
        vals = s[~null]
        if rule["kind"] == "str":
            bad = ~vals.map(lambda x: isinstance(x, str))
            if bad.any():
                raise SchemaError(f"report column {col!r}: not a string: {vals[bad].iloc[0]!r}")
            if "allowed" in rule:
                bad = ~vals.isin(rule["allowed"])
                if bad.any():
                    raise SchemaError(f"report column {col!r}: {vals[bad].iloc[0]!r} not in "
                                      f"{list(rule['allowed'])}")
            if "pattern" in rule:
                bad = ~vals.str.fullmatch(rule["pattern"])
                if bad.any():
                    raise SchemaError(f"report column {col!r}: {vals[bad].iloc[0]!r} does not "
                                      f"match {rule['pattern']}")
        else:
            if not (pd.api.types.is_numeric_dtype(s) and not pd.api.types.is_bool_dtype(s)):
                raise SchemaError(f"report column {col!r} must be numeric, not {s.dtype}")
            v = vals.astype(float)
            if not np.isfinite(v).all():
                raise SchemaError(f"report column {col!r}: non-finite value")
            if rule["kind"] == "int" and (v != np.round(v)).any():
                raise SchemaError(f"report column {col!r}: non-integer value")
            if "min" in rule and (v < rule["min"]).any():
                raise SchemaError(f"report column {col!r}: {v[v < rule['min']].iloc[0]} < "
                                  f"{rule['min']}")
            if "max" in rule and (v > rule["max"]).any():
                raise SchemaError(f"report column {col!r}: {v[v > rule['max']].iloc[0]} > "
                                  f"{rule['max']}")
        if rule.get("unique") and s.duplicated().any():
            raise SchemaError(f"report column {col!r}: duplicate {s[s.duplicated()].iloc[0]!r}")
    return df
