"""The build catalog (``catalog.yaml``): datasets, store, scheduler and the
parameters of the stages, the model and the quality checks that differ from their
defaults (the catalog holds overrides; ``docs/parameters.md`` lists every default).

:func:`load_catalog` reads and validates it; relative paths are resolved against
the catalog's folder. Without a catalog file, ``mfm build --scans GLOB`` runs on the
defaults (:func:`default_catalog`). Any problem is one clear :class:`InputError`."""
import glob
import os
from dataclasses import fields

import yaml

from stages.errors import InputError
from stages.qc.quality import QualityThresholds

from . import stagetable
from .io import MESH_SUFFIXES, UNITS_TO_MM
from .metadata import check_spec as check_metadata
from .modelbuild import model_params
from .reference import read_reference
from .store import SCAN_ID_RE, is_url

SECTIONS = ("database", "reference", "store", "scheduler", "stages", "model", "quality")
SCHEDULERS = ("synchronous", "threads", "processes", "distributed")
DEFAULT_CATALOG = "catalog.yaml"


class Catalog(dict):
    """A validated catalog: a dict of its sections, plus ``path`` (the file, or
    None) and ``folder`` (what relative paths were resolved against).

    ``stage_params`` (stage -> validated parameter object, every stage of the stage
    table) and ``thresholds`` (:class:`stages.qc.quality.QualityThresholds`) are the
    validated objects, made once by :func:`validate` and passed on as they are."""

    def __init__(self, data, path=None, folder=None):
        super().__init__(data)
        self.path = path
        self.folder = folder
        self.stage_params = stagetable.stage_params(self.get("stages"))
        self.thresholds = quality_thresholds(self)

    def __reduce__(self):
        return (Catalog, (dict(self), self.path, self.folder))


def _err(where, msg):
    return InputError(f"catalog {where}: {msg}")


def _resolve(folder, p):
    if p is None or is_url(p):
        return p
    p = os.path.expanduser(str(p))
    return os.path.normpath(p if os.path.isabs(p) else os.path.join(folder, p))


def default_catalog(scans, overrides=None):
    """The catalog of a folder without one: the defaults, the database ``scans`` (a
    folder or glob) and the store beside the scans (``<their folder>/mfm.zarr``)
    unless ``overrides`` name one."""
    ov = dict(overrides or {}, scans=scans)
    scans = os.path.abspath(os.path.expanduser(scans))
    folder = scans if os.path.isdir(scans) else os.path.dirname(scans)
    while glob.has_magic(folder):
        folder = os.path.dirname(folder)
    if ov.get("store") is None:
        ov["store"] = os.path.join(folder, "mfm.zarr")
    return validate({"database": {"scans": scans}}, folder=os.getcwd(), path=None,
                    overrides=ov)


def load_catalog(path=None, overrides=None):
    """Read and validate a catalog file; ``path=None`` -> ``./catalog.yaml``, or, when
    there is none and ``overrides`` name the scans, :func:`default_catalog`.

    ``overrides`` (dict of section -> value, e.g. ``{"store": url}``) replace the
    file's values before validation; relative override paths are resolved
    against the current directory, not the catalog's."""
    if path is None and not os.path.isfile(DEFAULT_CATALOG) and (overrides or {}).get("scans"):
        return default_catalog(overrides["scans"], overrides)
    path = os.fspath(path) if path is not None else DEFAULT_CATALOG
    if not os.path.isfile(path):
        hint = (" (give the scans with --scans GLOB, or write one with `mfm init`)"
                if path == DEFAULT_CATALOG else "")
        raise InputError(f"no catalog file {path!r}{hint}")
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except yaml.YAMLError as exc:
        first = str(exc).replace("\n", " ")
        raise InputError(f"catalog {path!r} is not valid YAML: {first}")
    except OSError as exc:
        raise InputError(f"cannot read catalog {path!r}: {exc.strerror}")
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise InputError(f"catalog {path!r} must be a mapping of sections, not "
                         f"{type(data).__name__}")
    return validate(data, folder=os.path.dirname(os.path.abspath(path)), path=path,
                    overrides=overrides)


def _check_reference(where, path):
    """InputError unless ``path`` is a readable reference (a REF.npz written by
    ``mfm calibrate`` or ``mfm reference``: the shipped topology or the user's own)."""
    if not os.path.isfile(path):
        raise _err(where, f"reference {path!r}: no such file")
    try:
        read_reference(path)
    except InputError as exc:
        raise _err(where, f"reference: {exc}")


def validate(data, folder=".", path=None, overrides=None):
    """Validate a catalog mapping, resolve its paths; returns a :class:`Catalog`."""
    where = repr(path) if path else "(mapping)"
    unknown = set(data) - set(SECTIONS)
    if unknown:
        raise _err(where, f"unknown section(s) {', '.join(sorted(map(str, unknown)))} "
                          f"(known: {', '.join(SECTIONS)})")
    folder = os.path.abspath(folder)
    cwd = os.getcwd()
    out = {k: data.get(k) for k in SECTIONS}

    db = dict(out["database"] or {})
    ov = dict(overrides or {})
    if ov.get("scans") is not None:
        db["scans"] = _resolve(cwd, ov.pop("scans"))
        db["_scans_overridden"] = True
    else:
        ov.pop("scans", None)
    bad = set(db) - {"scans", "truth", "units", "synthesize_if_missing", "metadata",
                     "_scans_overridden"}
    if bad:
        raise _err(where, f"unknown database key(s) {', '.join(sorted(bad))}")
    if not isinstance(db.get("scans"), str) or not db["scans"]:
        raise _err(where, "database.scans must be a folder or glob of scan files")
    if not db.get("_scans_overridden"):
        db["scans"] = _resolve(folder, db["scans"])
    db.pop("_scans_overridden", None)
    db["truth"] = _resolve(folder, db.get("truth")) if db.get("truth") else None
    db["metadata"] = check_metadata(db.get("metadata"), folder, where)
    db["units"] = db.get("units", "mm")
    if db["units"] not in UNITS_TO_MM:
        raise _err(where, f"database.units must be one of {', '.join(UNITS_TO_MM)}, "
                          f"not {db['units']!r}")
    syn = db.get("synthesize_if_missing")
    if syn is not None:
        if not isinstance(syn, dict):
            raise _err(where, "database.synthesize_if_missing must be a mapping")
        syn = dict(syn)
        bad = set(syn) - {"out", "n", "profile", "seed"}
        if bad:
            raise _err(where, f"unknown synthesize_if_missing key(s) {', '.join(sorted(bad))}")
        if not isinstance(syn.get("out"), str):
            raise _err(where, "database.synthesize_if_missing.out must be a folder")
        syn["out"] = _resolve(folder, syn["out"])
        for key, default in (("n", 50), ("seed", 0)):
            v = syn.get(key, default)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "n" else 0):
                raise _err(where, f"database.synthesize_if_missing.{key} must be an integer "
                                  f"{'>= 1' if key == 'n' else '>= 0'}, not {v!r}")
            syn[key] = v
        syn["profile"] = syn.get("profile", "realistic")
        if not isinstance(syn["profile"], str):
            raise _err(where, "database.synthesize_if_missing.profile must be a string")
        db["synthesize_if_missing"] = syn
    out["database"] = db

    ref_override = ov.pop("reference", None)        # --reference: relative to the cwd
    ref = ref_override or out["reference"]
    ref = "builtin" if ref is None else ref
    if ref != "builtin":
        if not isinstance(ref, str) or not ref:
            raise _err(where, f"reference must be 'builtin' or the path of a REF.npz, not {ref!r}")
        ref = _resolve(cwd if ref_override else folder, ref)
        _check_reference(where, ref)
    out["reference"] = ref

    store = ov.pop("store", None)
    if store is not None:
        out["store"] = store if is_url(store) else _resolve(cwd, store)
    else:
        store = out["store"] if out["store"] is not None else "store/mfm.zarr"
        if not isinstance(store, str) or not store:
            raise _err(where, "store must be a path or an fsspec URL")
        out["store"] = _resolve(folder, store)

    sch = dict(out["scheduler"] or {})
    bad = set(sch) - {"kind", "workers"}
    if bad:
        raise _err(where, f"unknown scheduler key(s) {', '.join(sorted(bad))}")
    if ov.get("scheduler") is not None:
        sch["kind"] = ov.pop("scheduler")
    if ov.get("workers") is not None:
        sch["workers"] = ov.pop("workers")
    ov.pop("scheduler", None), ov.pop("workers", None)
    sch["kind"] = sch.get("kind") or "distributed"
    if sch["kind"] not in SCHEDULERS and not str(sch["kind"]).startswith("tcp://"):
        raise _err(where, f"scheduler.kind must be one of {', '.join(SCHEDULERS)} or "
                          f"tcp://HOST:PORT, not {sch['kind']!r}")
    w = sch.get("workers")
    if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
        raise _err(where, f"scheduler.workers must be null or an integer >= 1, not {w!r}")
    sch["workers"] = w
    out["scheduler"] = sch

    stages = out["stages"] if out["stages"] is not None else {}
    if not isinstance(stages, dict):
        raise _err(where, "stages must be a mapping of stage name -> parameters")
    for s, p in stages.items():
        if p is not None and not isinstance(p, dict):
            raise _err(where, f"stages.{s} must be a mapping of parameters")
    out["stages"] = {str(s): dict(p or {}) for s, p in stages.items()}   # the overrides
    for s, p in (ov.pop("stages", None) or {}).items():      # --<stage>-<parameter> options
        out["stages"][s] = dict(out["stages"].get(s) or {}, **p)

    for sec in ("model", "quality"):
        v = out[sec] if out[sec] is not None else {}
        if not isinstance(v, dict):
            raise _err(where, f"{sec} must be a mapping")
        out[sec] = dict(v)
    if ov:
        raise InputError(f"unknown catalog override(s) {', '.join(sorted(ov))}")
    rep = out["quality"].get("report")
    if rep is not None:
        if not isinstance(rep, str) or not rep:
            raise _err(where, "quality.report must be the report's HTML path")
        out["quality"]["report"] = _resolve(folder, rep)
    # the stages:, model: and quality: sections against their parameter classes (the
    # stage table's, pipeline.modelbuild.ModelParams, stages.qc.quality.QualityThresholds)
    try:
        cat = Catalog(out, path=path, folder=folder)
        model_params(cat)
    except InputError as exc:
        raise _err(where, str(exc).removeprefix("catalog "))
    return cat


def quality_thresholds(catalog):
    """:class:`stages.qc.quality.QualityThresholds` of the catalog's ``quality:`` section
    (its ``report`` path aside); InputError if a key is unknown or a value bad."""
    q = {k: v for k, v in ((catalog or {}).get("quality") or {}).items() if k != "report"}
    known = [f.name for f in fields(QualityThresholds)]
    bad = sorted(set(q) - set(known))
    if bad:
        raise InputError(f"catalog quality: unknown quality threshold(s): {', '.join(bad)} "
                         f"(known: {', '.join(known)}, report)")
    try:
        return QualityThresholds(**q)
    except ValueError as exc:
        raise InputError(f"catalog quality: {exc}")


def find_scans(catalog):
    """Scan files of the catalog: a sorted list of ``(scan_id, path, problem)``.

    ``scans`` is a folder (its mesh files) or a glob. ``problem`` is None, or a
    (reason, message) pair for a file that cannot be a scan: a bad id, or a
    second file with an id already taken (``duplicate_id``)."""
    pattern = catalog["database"]["scans"]
    if os.path.isdir(pattern):
        paths = [os.path.join(pattern, f) for f in os.listdir(pattern)
                 if f.lower().endswith(MESH_SUFFIXES)]
    else:
        paths = glob.glob(pattern, recursive=True)
    paths = sorted(p for p in paths if os.path.isfile(p))
    seen, out = {}, []
    for p in paths:
        sid = os.path.splitext(os.path.basename(p))[0]
        problem = None
        if not SCAN_ID_RE.match(sid) or sid in (".", ".."):
            problem = ("bad_id", f"file stem {sid!r} is not a scan id "
                                 "(letters, digits and ._- only)")
        elif sid in seen:
            problem = ("duplicate_id", f"scan id {sid!r} is already taken by {seen[sid]}")
        else:
            seen[sid] = p
        out.append((sid, os.path.abspath(p), problem))
    return out


#: the catalog ``mfm init`` writes (``{scans}``, ``{store}``, ``{units}`` filled in): the
#: settings users change; every other parameter keeps its default (docs/parameters.md)
INIT_TEMPLATE = """\
# mfm catalog: the database, the store, the scheduler and the parameters that differ
# from their defaults. Relative paths are relative to this file's folder. Every
# parameter and its default: docs/parameters.md, or `mfm register --help`.

database:
  scans: {scans}       # folder or glob of raw scans (PLY, OBJ, STL, OFF, GLB); id = file stem
  units: {units}            # units of the scan files: mm | cm | m
  # truth: truth/       # optional ground truth (synthetic databases): <truth>/<id>.npz

reference: builtin     # the shipped ICT face template, or a REF.npz of `mfm calibrate` /
                       # `mfm reference` (your landmark convention, your own template)

store: {store}         # Zarr store: local path or fsspec URL (s3://bucket/path, ...)

scheduler:
  kind: distributed    # synchronous | threads | processes | distributed | tcp://HOST:PORT
  workers: null        # null = one worker process per core

stages: {{}}
  # the parameters users most often change (uncomment to override the default):
  # cleanup:
  #   size_range_mm: [100.0, 800.0]  # plausible face-scan extent; outside -> `units` failure
  #   max_vertices: 50000            # denser scans register on a decimated working copy
  # landmarks:
  #   expression_iterations: 4       # 0: no expression prior (neutral-only databases: faster, ~3% closer)
  # resample:
  #   method: paper                  # paper | refined (smooth non-rigid ICP before casting)
  #   max_residual: 1.3              # mm, median |t| above this fails the scan (poor_fit)
  #   max_bend: 8.0                  # mm, bent beyond an affine map + a squashed patch: wrong_place

model:
  components: 5        # c, principal components per region (the 5x5 parameter matrix)
  # rank: 64           # r, rank kept by the incremental SVD summaries (r >> c)
  # application: {{kind: global, components: 50}}  # what mfm fit / repair use: global | regional | none

quality: {{}}
  # min_coverage: 0.35   # a scan with less of the face found is flagged (kept out of the model)
  # report: report.html  # default: beside the store, <store>.report.html
"""


def init_text(scans="scans", store="mfm.zarr", units="mm"):
    """The text of a new catalog (:data:`INIT_TEMPLATE`); it validates as it is."""
    return INIT_TEMPLATE.format(scans=scans, store=store, units=units)
