"""Per-scan state of a build, read back from the store (``mfm status``, the report).

Status of a scan: ``failed`` (a failure is recorded), ``flagged`` (registered,
but ``scans/<id>.attrs['flags']`` is non-empty: written by the model/QC code),
``ok`` (every required stage of the stage table committed) or ``pending`` (not
finished yet). An optional stage that failed on a registered scan has its reason in
the column ``<stage>_reason``.

A store knows what it was built from: :func:`store_catalog` reads back the
catalog the last build recorded in its root attrs (``catalog``, ``catalog_path``,
``scans``), so ``mfm status/report/export/evaluate --store S`` describe S
whatever folder they run from."""
import os
from collections import Counter

import numpy as np

from . import stagetable
from . import store as st


def columns():
    """The status table's columns for the stage table as it is now."""
    optional = [s.name for s in stagetable.STAGES if not s.required]
    return (["scan_id", "status", "last_stage", "reason", "failed_stage", "message", "flags",
             "path", "subject", "expression", "metadata"] + [f"{s}_reason" for s in optional] +
            [f"seconds_{s}" for s in stagetable.names()] + ["seconds_total"])


COLUMNS = columns()      # at import; a stage registered at run time adds its columns


def scan_row(root, scan_id, index=None):
    """The status row (dict) of one scan in the store (read from ``index``, a
    :class:`pipeline.store.ScanIndex`, when given, else from the scan's groups)."""
    if index is None:
        index = st.ScanIndex({}).refresh(root, [scan_id], threads=1)
    return _row(scan_id, index.entries.get(scan_id) or {"attrs": {}, "stages": {}})


def _metadata(sattrs):
    """subject, expression and the further metadata columns (``k=v; ...``) of a scan."""
    md = sattrs.get("metadata") if isinstance(sattrs.get("metadata"), dict) else {}
    more = "; ".join(f"{k}={v}" for k, v in md.items() if k not in ("subject", "expression"))
    return dict(subject=md.get("subject") or None, expression=md.get("expression") or None,
                metadata=more or None)


def _row(scan_id, entry):
    sattrs, stages = entry["attrs"], entry["stages"]
    failure = sattrs.get("failure")
    flags = [str(f) for f in (sattrs.get("flags") or [])]
    row = dict(scan_id=scan_id, last_stage=None, reason=None, failed_stage=None, message=None,
               flags="; ".join(flags), path=sattrs.get("source"), **_metadata(sattrs))
    chain = True            # last_stage: the end of the unbroken run of committed stages
    secs, done = [], True
    optional = sattrs.get("stage_failures") or {}
    for spec in stagetable.STAGES:
        s = spec.name
        a = stages.get(s)
        v = a.get("seconds") if a else None
        row[f"seconds_{s}"] = float(v) if isinstance(v, (int, float)) else np.nan
        secs.append(row[f"seconds_{s}"])
        if spec.required:
            done = done and a is not None
            chain = chain and a is not None
            if chain:
                row["last_stage"] = s
        else:
            f = optional.get(s) if a is None else None
            row[f"{s}_reason"] = f.get("reason") if isinstance(f, dict) else None
    if failure:
        row.update(status="failed", reason=failure.get("reason"),
                   failed_stage=failure.get("stage"), message=failure.get("message"))
    elif done and flags:
        row.update(status="flagged", reason="; ".join(flags))
    elif done:
        row["status"] = "ok"
    else:
        row["status"] = "pending"
    known = [x for x in secs if x == x]
    row["seconds_total"] = float(sum(known)) if known else np.nan
    return row


def store_catalog(root, store=None):
    """The catalog the store's last build recorded (a :class:`pipeline.catalog.Catalog`
    with ``from_store = True``), or None for a store without one.

    ``store``: where the store is now (its ``store`` entry, which may have moved
    since the build); ``path`` is the recorded catalog file, ``folder`` its
    folder when that path is absolute (else None)."""
    from .catalog import SECTIONS, Catalog  # lazy: catalog -> scipy (1 s); `mfm status` runs without

    data = root.attrs.get("catalog")
    if not isinstance(data, dict):
        return None
    data = {k: data.get(k) for k in SECTIONS}
    for sec in ("database", "stages", "model", "quality", "scheduler"):
        data[sec] = dict(data[sec] or {})
    if store is not None:
        data["store"] = os.fspath(store)
    path = root.attrs.get("catalog_path")
    folder = os.path.dirname(path) if isinstance(path, str) and os.path.isabs(path) else None
    cat = Catalog(data, path=path, folder=folder)
    cat.from_store = True
    return cat


def scan_records(root, catalog=None, index=None, found=None):
    """One row (dict, the keys of :data:`COLUMNS`) per scan: scan_id, status (ok/failed/
    flagged/pending), last_stage, reason, failed_stage, message, flags, path, seconds
    per stage (NaN when not run), seconds_total; sorted by scan_id (then path, None last).

    Rows come from the store, plus the files the build rejected (duplicate or
    bad ids, from the store's ``rejected`` attrs), plus ``pending`` rows: the
    scans the store's last build was given (its ``scans`` attrs) that are not
    in the store yet and, with a catalog from a file, that catalog's scans not
    in the store (a catalog read back from the store by :func:`store_catalog`
    adds nothing: its scans are the ``scans`` attrs; ``found``: its
    :func:`pipeline.catalog.find_scans` when the caller has it). The scans' rows come
    from ``index`` (default: :func:`pipeline.store.load_index`, a few requests). Plain
    Python: ``mfm status`` does not import pandas."""
    if index is None:
        index = st.load_index(root)
    rows = [_row(sid, index.entries[sid]) for sid in index.scan_ids()]
    attrs = root.attrs.asdict()
    for rej in attrs.get("rejected") or []:
        rows.append(dict(scan_id=rej["scan_id"], status="failed", last_stage=None,
                         reason=rej["reason"], failed_stage=rej.get("stage", "read"),
                         message=rej.get("message"), flags="", path=rej.get("path")))
    have = {r["scan_id"] for r in rows}
    for sid in attrs.get("scans") or []:
        if sid not in have:
            rows.append(dict(scan_id=sid, status="pending", path=None, flags=""))
            have.add(sid)
    if catalog is not None and not getattr(catalog, "from_store", False):
        if found is None:
            from .catalog import find_scans  # lazy: scipy (1 s), as above

            found = find_scans(catalog)
        for sid, path, problem in found:
            if sid not in have and problem is None:
                rows.append(dict(scan_id=sid, status="pending", path=path, flags=""))
    nan = float("nan")
    out, cols = [], columns()
    for r in rows:
        full = {c: r.get(c) for c in cols}
        for s in list(stagetable.names()) + ["total"]:
            v = full[f"seconds_{s}"]
            full[f"seconds_{s}"] = nan if v is None else float(v)
        out.append(full)
    out.sort(key=lambda r: (r["scan_id"], r["path"] is None, r["path"] or ""))
    return out


def scan_table(root, catalog=None, index=None, found=None):
    """:func:`scan_records` as a pandas DataFrame (columns :data:`COLUMNS`)."""
    import pandas as pd  # lazy: pandas, only the report's tables

    df = pd.DataFrame(scan_records(root, catalog, index, found), columns=columns())
    for s in list(stagetable.names()) + ["total"]:
        df[f"seconds_{s}"] = df[f"seconds_{s}"].astype(float)
    return df


def counts(table):
    """``{status: count}`` for ok, flagged, failed, pending (``table``: a DataFrame or
    :func:`scan_records`' rows)."""
    if isinstance(table, list):
        vc = Counter(r["status"] for r in table)
    else:
        vc = table["status"].value_counts()
    return {k: int(vc.get(k, 0)) for k in ("ok", "flagged", "failed", "pending")}
