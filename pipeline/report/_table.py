"""The per-scan table of the report (one row per scan, the columns of :data:`SCHEMA`)."""
import math

import numpy as np

from stages.qc.quality import flag_reasons

from .. import stagetable
from .. import store as S
from ..status import scan_records
from ._colour import COLUMNS as COLOUR_COLUMNS, colour_table
from ._qc import quality_fingerprint, scan_quality, thresholds
from ._schema import current_schema


def _num(v, lo=None):
    if v is None or isinstance(v, bool) or not isinstance(v, (int, float)):
        return np.nan
    v = float(v)
    if not math.isfinite(v) or (lo is not None and v < lo):
        return np.nan
    return v


def scan_rows(root, catalog=None, index=None, scans=None):
    """The per-scan table (pandas.DataFrame, columns of :data:`SCHEMA`), one row per scan:
    the rows of :func:`pipeline.status.scan_records` joined with the QC signals and the
    model's outlier score stored in each scan's attrs, and the registered scans' colour
    columns (:func:`pipeline.report._colour.colour_table`: coverage, mean colour, colour
    model score, colour flags; read from their colour stage). A scan that failed after cleanup
    and has no up-to-date stored signals gets them computed here (not stored).
    Everything is read from ``index`` (default: :func:`pipeline.store.load_index`);
    ``scans``: the catalog's :func:`pipeline.catalog.find_scans` when the caller has it."""
    import pandas as pd   # lazy: a build whose report is up to date never loads pandas

    th = thresholds(catalog)
    stages, schema = stagetable.names(), current_schema()
    optional = [s.name for s in stagetable.STAGES if not s.required]
    index = index if index is not None else S.load_index(root)
    base = scan_records(root, catalog if catalog and "database" in catalog else None, index,
                        scans)
    rows = []
    for b in base:
        a = index.attrs(b["scan_id"]) if b["status"] != "failed" or b["last_stage"] else {}
        flags = b["flags"] if isinstance(b["flags"], str) else ""
        if (b["status"] == "failed" and isinstance(b["last_stage"], str) and
                (a.get("quality") or {}).get("fingerprint") != quality_fingerprint(
                    root, b["scan_id"], th, index)):
            sig = scan_quality(root, b["scan_id"], th)
            if sig is not None:
                a = dict(a, quality=sig)
                flags = "; ".join(flag_reasons(sig, th))
        if b["status"] == "failed":
            reasons = "; ".join(x for x in (f"{b['failed_stage'] or 'read'}: {b['reason']}",
                                            flags) if x)
        else:
            reasons = flags
        q = a.get("quality") or {}
        row = dict(scan_id=b["scan_id"], status=b["status"],
                   last_stage=b["last_stage"] if isinstance(b["last_stage"], str) else None,
                   failed_stage=b["failed_stage"] if isinstance(b["failed_stage"], str) else None,
                   reasons=reasons,
                   message=b["message"] if isinstance(b["message"], str) else None,
                   cleanup_removed=_num(q.get("cleanup_removed"), 0),
                   cleanup_removed_fraction=_num(q.get("cleanup_removed_fraction")),
                   coverage=_num(q.get("coverage")),
                   supported=_num(q.get("supported")),
                   fit_coverage=_num(q.get("fit_coverage")),
                   landmark_median=_num(q.get("landmark_median")),
                   landmark_worst=_num(q.get("landmark_worst")),
                   worst_landmark=_num(q.get("landmark_worst_index"), 0),
                   registration_residual=_num(q.get("registration_residual")),
                   double_surface=_num(q.get("double_surface")),
                   scale=_num(q.get("scale")),
                   outlier_chi2=_num(a.get("outlier_chi2")),
                   outlier_p=_num(a.get("outlier_p")))
        row.update(dict.fromkeys(COLOUR_COLUMNS))
        for c in ("subject", "expression", "metadata"):
            row[c] = b.get(c) if isinstance(b.get(c), str) else None
        for s in optional:
            row[f"{s}_reason"] = b.get(f"{s}_reason") if isinstance(b.get(f"{s}_reason"),
                                                                    str) else None
        for s in stages:
            row[f"seconds_{s}"] = _num(b.get(f"seconds_{s}"), 0)
        row["seconds_total"] = float(sum(x for x in (row[f"seconds_{s}"] for s in stages)
                                         if x == x))
        rows.append(row)
    colour = colour_table(root, index, [r["scan_id"] for r in rows
                                        if r["status"] in ("ok", "flagged")], th)
    for r in rows:
        r.update(colour.get(r["scan_id"], {}))
    df = pd.DataFrame(rows, columns=list(schema))
    for col, rule in schema.items():
        df[col] = df[col].astype(object if rule["kind"] == "str" else float)
    df["reasons"] = df["reasons"].fillna("")
    return df
