"""Scan metadata: the subject and expression of each scan (DESIGN.md §2.9), from a CSV
(``scan_id,subject,expression``; more columns kept) or from a pattern with named groups
matched on the file stems (catalog ``database: metadata:``).

Bad metadata never stops a build: a scan listed twice, a listed scan the database does
not have, a subject without a neutral scan each give one clear line (:attr:`Metadata.problems`)
and the build goes on without that use of the row.
"""
import csv
import os
import re
from dataclasses import dataclass, field

from stages.errors import InputError

#: the expression label of a neutral scan (case-insensitive), unless the catalog names another
NEUTRAL = "neutral"


@dataclass
class Metadata:
    """The metadata of a build's scans.

    Attributes
    ----------
    rows : dict
        scan_id -> {column: str}: ``subject``, ``expression`` and any further columns
        (only scans of the database; a scan without metadata is absent).
    columns : list of str
        The columns, ``subject`` and ``expression`` first.
    problems : list of str
        One line per problem found (duplicate, unknown scan, subject without neutral).
    neutral : str
        The neutral label.
    """

    rows: dict = field(default_factory=dict)
    columns: list = field(default_factory=lambda: ["subject", "expression"])
    problems: list = field(default_factory=list)
    neutral: str = NEUTRAL

    def is_neutral(self, scan_id):
        """True for a scan declared neutral, or one without a declared expression."""
        e = (self.rows.get(scan_id) or {}).get("expression")
        return not e or e.strip().lower() == self.neutral.lower()

    def identity_scans(self, scan_ids):
        """The scans of ``scan_ids`` the identity model is built from: the neutral ones
        (a scan with a declared non-neutral expression is left out)."""
        return [s for s in scan_ids if self.is_neutral(s)]

    def counts(self):
        """{expression: number of scans} of the declared expressions."""
        out = {}
        for r in self.rows.values():
            e = r.get("expression") or ""
            if e:
                out[e] = out.get(e, 0) + 1
        return dict(sorted(out.items()))


def check_spec(spec, folder, where):
    """The catalog's ``database.metadata`` validated: None, ``{"csv": path}`` (a CSV
    file, relative to ``folder``), or ``{"pattern": regex}`` with named groups
    (``subject`` and/or ``expression``), optionally ``neutral: label``. InputError if bad."""
    if spec is None:
        return None
    if isinstance(spec, str):
        spec = {"csv": spec}
    if not isinstance(spec, dict):
        raise InputError(f"catalog {where}: database.metadata must be a CSV path or a mapping "
                         "{csv: FILE} / {pattern: REGEX}")
    bad = set(spec) - {"csv", "pattern", "neutral"}
    if bad or ("csv" in spec) == ("pattern" in spec):
        raise InputError(f"catalog {where}: database.metadata takes one of csv: FILE or "
                         f"pattern: REGEX (and neutral: LABEL)"
                         + (f"; unknown key(s) {', '.join(sorted(bad))}" if bad else ""))
    out = {"neutral": str(spec.get("neutral") or NEUTRAL)}
    if "csv" in spec:
        path = os.path.expanduser(str(spec["csv"]))
        out["csv"] = os.path.normpath(path if os.path.isabs(path) else os.path.join(folder, path))
    else:
        try:
            rx = re.compile(str(spec["pattern"]))
        except re.error as exc:
            raise InputError(f"catalog {where}: database.metadata.pattern is not a regular "
                             f"expression: {exc}")
        if not set(rx.groupindex) & {"subject", "expression"}:
            raise InputError(f"catalog {where}: database.metadata.pattern needs a named group "
                             "(?P<subject>...) or (?P<expression>...)")
        out["pattern"] = rx.pattern
    return out


def read_metadata(spec, scan_ids):
    """The :class:`Metadata` of the database's ``scan_ids`` under ``spec`` (as
    :func:`check_spec` returns it; None: no metadata). An unreadable CSV or one without a
    ``scan_id`` column is an InputError (the catalog is wrong); problems of single rows
    are lines in ``problems``."""
    md = Metadata(neutral=(spec or {}).get("neutral", NEUTRAL))
    if not spec:
        return md
    ids = set(scan_ids)
    if "pattern" in spec:
        rx = re.compile(spec["pattern"])
        for sid in sorted(ids):
            m = rx.fullmatch(sid)
            if m:
                md.rows[sid] = {k: v or "" for k, v in m.groupdict().items()}
        md.columns = ["subject", "expression"] + sorted(set(rx.groupindex) -
                                                        {"subject", "expression"})
    else:
        _read_csv(spec["csv"], ids, md)
    subjects = {}
    for sid, r in md.rows.items():
        r.setdefault("subject", "")
        r.setdefault("expression", "")
        if r["subject"]:
            subjects.setdefault(r["subject"], []).append(sid)
    for subject, sids in sorted(subjects.items()):
        if not any(md.is_neutral(s) for s in sids):
            md.problems.append(f"metadata: subject {subject!r} has no {md.neutral} scan "
                               f"({len(sids)} scan(s)): its expressions are left out of the "
                               "expression model")
    return md


def _read_csv(path, ids, md):
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            header = [h.strip() for h in (reader.fieldnames or [])]
            if "scan_id" not in header:
                raise InputError(f"metadata {path}: no scan_id column (the header is "
                                 f"{','.join(header) or 'empty'})")
            rows = [{(k or "").strip(): (v or "").strip() for k, v in r.items()}
                    for r in reader]
    except OSError as exc:
        raise InputError(f"cannot read the metadata {path!r}: {exc.strerror or exc}")
    except (csv.Error, UnicodeDecodeError) as exc:
        raise InputError(f"metadata {path}: not a readable CSV ({exc})")
    md.columns = ["subject", "expression"] + [h for h in header
                                              if h not in ("scan_id", "subject", "expression")]
    seen = {}
    for line, r in enumerate(rows, start=2):
        sid = r.get("scan_id", "")
        if sid in seen:
            md.problems.append(f"metadata {os.path.basename(path)}:{line}: scan {sid!r} is "
                               f"listed twice (line {seen[sid]} kept)")
            continue
        seen[sid] = line
        if sid not in ids:
            md.problems.append(f"metadata {os.path.basename(path)}:{line}: scan {sid!r} is not "
                               "in the database (row ignored)")
            continue
        md.rows[sid] = {c: r.get(c, "") for c in md.columns}
