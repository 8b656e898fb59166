"""The build: a Dask graph of per-(scan, stage) tasks over the database, every
output in the Zarr store, resumable by fingerprints, fault-isolated per scan.

The stage table (:mod:`pipeline.stagetable`) says, per stage, what it reads from the
store, the pure function it calls (in ``stages/``) and whether a scan needs it. A task
gets only the scan id, the file path, the build context (store URL, validated
parameters, the reference's path: one dependency shipped once per worker) and its
upstream tasks' small result dicts (status and content hashes): arrays travel
through the store, never through the scheduler.
"""
import os
import socket
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from data_synth import write_database
from stages.errors import InputError, MfmError, ScanError

from . import __version__ as code_version
from . import fingerprint as fp
from . import scheduler as sch
from . import stagetable as ST
from . import store as st
from .catalog import find_scans
from .metadata import read_metadata
from .modelbuild import build_model
from .modelbuild._expression import build_expression_model
from .reference import reference_hash, task_reference
from .report import (apply_colour_quality, apply_quality_flags, quality_task, report_path,
                     write_report)


# ----------------------------------------------------------------------------- context

@dataclass(frozen=True)
class BuildContext:
    """What every task needs, small and picklable (no arrays): it is one dependency of
    every task of a build (shipped once to each worker, not once per task).

    Attributes
    ----------
    store : str
        The store's URL.
    units : str
        The scan files' units.
    params : dict
        Stage name -> its validated parameter object (:func:`pipeline.stagetable.stage_params`).
    storage_options : dict or None
    reference : str
        ``builtin`` or a REF.npz path: each process reads it once (:meth:`ref`).
    quality : stages.qc.quality.QualityThresholds or None
        The QC thresholds of the per-scan QC tasks.
    table : tuple of pipeline.stagetable.Stage
        The stage table of this build (default: :data:`pipeline.stagetable.STAGES`).
    """

    store: str
    units: str = "mm"
    params: dict = None
    storage_options: dict = None
    reference: str = "builtin"
    quality: object = None
    table: tuple = None

    def __post_init__(self):
        table = ST.STAGES if self.table is None else ST.check_table(self.table)
        object.__setattr__(self, "table", table)
        given = dict(self.params or {})
        missing = [s for s in table if s.name not in given]
        if missing:   # the defaults of the stages not given
            given.update(ST.stage_params({}, [s for s in missing]))
        object.__setattr__(self, "params", given)

    def ref(self):
        """The reference (read once per process)."""
        return task_reference(self.reference)

    def stage(self, name):
        """The table row named ``name``."""
        return ST.get(name, self.table)


@lru_cache(maxsize=256)
def _stage_static(name, module, adapter, params):
    """(params dict, the fingerprint's tail, code version) of a stage with its parameter
    object: what its fingerprint hashes besides the inputs, computed once per process
    and parameter set (planning 10,000 scans fingerprints 40,000 (scan, stage) pairs)."""
    pd = params.to_dict()
    version = ST.Stage(name, "", module, None, adapter=adapter).code_version()
    tail = (f',"params":{fp.canonical_json(pd)},"stage":{fp.canonical_json(name)},'
            f'"version":{fp.canonical_json(str(version))}}}')
    return pd, tail, version


def _static(ctx, stage):
    """:func:`_stage_static` of a table row in the build context ``ctx``."""
    return _stage_static(stage.name, stage.module, stage.adapter, ctx.params[stage.name])


_PLAIN = fp.PLAIN


def _fingerprint(tail, inputs):
    """``fingerprint.stage_fingerprint(stage, version, params, inputs)``, the same
    string (canonical JSON, sorted keys: inputs, params, stage, version), with the
    part after the inputs given (:func:`_stage_static`)."""
    if all(isinstance(v, str) and _PLAIN.match(v) and _PLAIN.match(k) for k, v in inputs.items()):
        head = ",".join(f'"{k}":"{inputs[k]}"' for k in sorted(inputs))
        head = f'{{"inputs":{{{head}}}'
    else:
        head = f'{{"inputs":{fp.canonical_json(inputs)}'
    return fp.hash_bytes((head + tail).encode())


def task_store(ctx):
    """The store opened in this process (cached per process)."""
    return st.open_store_cached(ctx.store, "a", ctx.storage_options)


# ----------------------------------------------------------------------------- the task

class _Truth:
    """The per-scan groups, read one look-up at a time (a task's view of the store);
    :class:`pipeline.store.ScanIndex` has the same two methods from the index."""

    def __init__(self, root):
        self.root = root

    def attrs(self, scan_id):
        return st.scan_attrs(self.root, scan_id)

    def stage(self, scan_id, stage):
        return st.stage_attrs(self.root, scan_id, stage)


def _file_hash(root, scan_id, path, view=None, slot="file"):
    """Content hash of an input file of the scan (``slot`` ``file``: the scan file;
    others: a stage's further ``files``), cached in the scan group's attrs
    (``file_cache`` for the scan file, ``file_cache_<slot>`` for the others: stat key
    + hash, see ``fingerprint.cached_file_hash``): read and hashed only when its size,
    mtime or inode (an object's ETag) changed. The entry is a fact about the file,
    right whatever happens to the build. ``view``: where the cached entry is read
    (default: the scan group)."""
    view = view if view is not None else _Truth(root)
    attr = "file_cache" if slot == "file" else f"file_cache_{slot}"
    entry = view.attrs(scan_id).get(attr)
    digest, new = fp.cached_file_hash(path, entry)
    if new is not None:
        try:
            st.update_scan_attrs(root, scan_id, **{attr: new})
        except Exception:     # a read-only store: the hash is right, only not cached
            pass
    return digest


def _inputs(ctx, root, scan_id, path, spec, upstream, view):
    """The fingerprint's inputs of one (scan, stage): name -> content hash."""
    inputs = {u: upstream[u]["output_hash"] for u in spec.reads}
    if spec.scan_file:
        inputs.update(file=_file_hash(root, scan_id, path, view), units=ctx.units)
    if spec.files is not None:
        for name, f in sorted(spec.files(ctx, path).items()):
            inputs[f"file_{name}"] = _file_hash(root, scan_id, f, view, slot=name)
    if spec.uses_reference:
        inputs["reference"] = reference_hash(ctx.reference)
    if not all(isinstance(v, str) for v in inputs.values()):
        raise TypeError("inputs must map names to content-hash strings")
    return inputs


def _failure_of(attrs, spec):
    """The recorded failure of ``spec`` among a scan's ``attrs`` (or None): a required
    stage's in ``failure``, an optional stage's in ``stage_failures``."""
    if spec.required:
        f = attrs.get("failure")
        return f if f is not None and f.get("task") == spec.name else None
    return (attrs.get("stage_failures") or {}).get(spec.name)


def _check(ctx, root, scan_id, path, stage, upstream, view=None):
    """Fingerprint one (scan, stage) and compare with the store (``view``: the
    :class:`pipeline.store.ScanIndex` the driver plans from; default: the scan's
    groups, one look-up each).

    Returns ``(out, params, inputs, key)``; ``out["status"]`` is ``skipped`` (up to
    date), ``failed`` (a cached deterministic failure, or the inputs cannot be
    hashed), ``blocked`` (an upstream stage did not finish) or None (must run)."""
    spec = ctx.stage(stage)
    view = view if view is not None else _Truth(root)
    out = dict(scan=scan_id, stage=stage, status="blocked", output_hash=None,
               seconds=0.0, fingerprint=None, reason=None)
    if any(u is None or u.get("status") not in ("done", "skipped") for u in upstream.values()):
        return out, None, None, None
    try:
        params, tail, version = _static(ctx, spec)
        inputs = _inputs(ctx, root, scan_id, path, spec, upstream, view)
        key = _fingerprint(tail, inputs)
    except Exception as exc:     # unreadable file, bad parameter, missing stage code
        fail = st.record_failure(root, scan_id, stage, exc, optional=not spec.required)
        out.update(status="failed", reason=fail["reason"])
        return out, None, None, None
    out.update(fingerprint=key, status=None)
    attrs = view.stage(scan_id, stage)
    if attrs is not None and attrs.get("fingerprint") == key:
        out.update(status="skipped", output_hash=attrs["output_hash"],
                   seconds=attrs.get("seconds", 0.0))
        return out, params, inputs, key
    failure = _failure_of(view.attrs(scan_id), spec)
    if failure is not None and failure.get("fingerprint") == key and \
            failure.get("reason") != "exception":
        out.update(status="failed", reason=failure["reason"], cached=True)
    return out, params, inputs, key


def _dependents(table, name):
    """``name`` and the stages after it that must go when its output goes: for a
    required stage every later stage (as the registration is a chain); for an
    optional one the stages that read it, directly or not."""
    at = ST.names(table).index(name)
    if ST.get(name, table).required:
        return [s.name for s in table[at:]]
    gone = {name}
    for s in table[at + 1:]:
        if gone & set(s.reads):
            gone.add(s.name)
    return [s.name for s in table if s.name in gone]


def run_task(ctx, scan_id, path, stage, upstream):
    """Run (or skip) one (scan, stage); never raises for a bad scan.

    ``upstream``: stage -> result dict of the tasks this one reads from. Returns
    a small dict: scan, stage, status (``done``/``skipped``/``failed``/
    ``blocked``), output_hash, seconds, fingerprint, reason."""
    spec = ctx.stage(stage)
    root = task_store(ctx)
    out, params, inputs, key = _check(ctx, root, scan_id, path, stage, upstream)
    if out["status"] is not None:
        return out
    if _failure_of(st.scan_attrs(root, scan_id), spec) is not None:
        st.clear_failure(root, scan_id, None if spec.required else stage)   # retried
    t0 = time.perf_counter()
    try:
        arrays, extra = spec.run(ctx, scan_id, path, ST.read_inputs(root, scan_id, spec))
        seconds = time.perf_counter() - t0
        meta = dict(extra, version=spec.code_version(), params=params, inputs=inputs,
                    seconds=seconds, output_hash=fp.hash_arrays(arrays),
                    host=socket.gethostname(), pid=os.getpid())
        if spec.scan_file:
            st.update_scan_attrs(root, scan_id, source=path, file_hash=inputs["file"])
        st.write_stage(root, scan_id, stage, arrays, meta, key)
    except Exception as exc:
        for later in _dependents(ctx.table, stage):
            st.remove_stage(root, scan_id, later)
        fail = st.record_failure(root, scan_id, stage, exc, fingerprint=key,
                                 optional=not spec.required)
        out.update(status="failed", reason=fail["reason"], seconds=time.perf_counter() - t0)
        return out
    out.update(status="done", output_hash=meta["output_hash"], seconds=seconds)
    return out


def plan_scan(ctx, root, scan_id, path, index=None):
    """The results of a scan's stages if nothing needs to run (every stage up to
    date, or a cached failure, or blocked by one), else None. Cheap: a stat of the
    file (hashed only when it changed) and the entry of ``index`` (a
    :class:`pipeline.store.ScanIndex`; default: the scan's groups, ~6 look-ups)."""
    results = {}
    for spec in ctx.table:
        up = {u: results[u] for u in spec.reads}
        out, *_ = _check(ctx, root, scan_id, path, spec.name, up, index)
        if out["status"] is None:
            return None
        results[spec.name] = out
    return results


class _UpToDate:
    """The common case of planning, fast: a scan whose file's stat key is the one cached
    in its index entry and whose stages are committed with the fingerprints
    :func:`_check` would compute (the same strings as :func:`_fingerprint`, from a
    format made once per stage). Anything else (a changed or new file, a failure, a
    stage to run) is left to :func:`plan_scan`; nothing is hashed or written here."""

    def __init__(self, ctx, index):
        self.ctx, self.index, self.units = ctx, index, ctx.units
        self.ref = reference_hash(ctx.reference)
        # _check's way with a non-string unit is a failure: plan_scan's business
        self.off = not (isinstance(ctx.units, str) and _PLAIN.match(ctx.units) and
                        _PLAIN.match(self.ref))
        self.specs = []
        for spec in ctx.table:
            tail = _static(ctx, spec)[1]
            names = sorted(set(spec.reads) | ({"file", "units"} if spec.scan_file else set()) |
                           ({"reference"} if spec.uses_reference else set()))
            self.specs.append((spec, names, tail))

    def _files(self, spec, path, attrs, known):
        """The further files' cached hashes into ``known`` (False: one is not cached
        or changed)."""
        if spec.files is None:
            return True
        for name, f in spec.files(self.ctx, path).items():
            cache = attrs.get(f"file_cache_{name}")
            if not isinstance(cache, dict) or not isinstance(cache.get("hash"), str) or \
                    fp.file_stat_key(f) != cache.get("stat"):
                return False
            known[f"file_{name}"] = cache["hash"]
        return True

    def __call__(self, scan_id, path):
        e = None if self.off else self.index.entries.get(scan_id)
        cache = e["attrs"].get("file_cache") if e else None
        if not isinstance(cache, dict) or not isinstance(cache.get("hash"), str) or \
                not _PLAIN.match(cache["hash"]):
            return None
        try:
            if fp.file_stat_key(path) != cache.get("stat"):
                return None
        except Exception:         # gone or unreadable: plan_scan records why
            return None
        known = {"file": cache["hash"], "units": self.units, "reference": self.ref}
        results, stages = {}, e["stages"]
        for spec, names, tail in self.specs:
            if any(results[u]["status"] != "skipped" for u in spec.reads):
                results[spec.name] = dict(scan=scan_id, stage=spec.name, status="blocked",
                                          output_hash=None, seconds=0.0, fingerprint=None,
                                          reason=None)
                continue
            inputs = {k: known[k] for k in names}
            try:
                if not self._files(spec, path, e["attrs"], inputs):
                    return None
            except Exception:     # a further file gone: plan_scan records why
                return None
            if not all(_PLAIN.match(v) for v in inputs.values()):
                return None
            key = _fingerprint(tail, inputs)
            done = stages.get(spec.name)
            if done is None or done.get("fingerprint") != key:
                f = None if spec.required else _failure_of(e["attrs"], spec)
                if f is None or f.get("fingerprint") != key or f.get("reason") == "exception":
                    return None
                results[spec.name] = dict(scan=scan_id, stage=spec.name, status="failed",
                                          output_hash=None, seconds=0.0, fingerprint=key,
                                          reason=f["reason"], cached=True)
                continue       # an optional stage's cached failure: its readers are blocked
            out = done.get("output_hash")
            if not isinstance(out, str) or not _PLAIN.match(out):
                return None
            known[spec.name] = out
            results[spec.name] = dict(scan=scan_id, stage=spec.name, status="skipped",
                                      output_hash=out, seconds=done.get("seconds", 0.0),
                                      fingerprint=key, reason=None)
        return results


def plan(ctx, root, scans, threads=8, index=None):
    """Split ``scans`` into up-to-date ones (``{(sid, stage): result}``) and those
    with work to do, checking fingerprints in the driver against ``index`` (a
    :class:`pipeline.store.ScanIndex`; default: :func:`pipeline.store.load_index`:
    a few requests for the whole store). An unchanged scan costs a stat of its file
    and four short hashes (:class:`_UpToDate`); the others go through
    :func:`plan_scan`. Threads for scan files behind URLs (their stats are
    requests); a local file's stat takes microseconds."""
    if index is None:
        index = st.load_index(root)
    fast = _UpToDate(ctx, index)

    def one(sid, path):
        return fast(sid, path) or plan_scan(ctx, root, sid, path, index)
    if threads > 1 and len(scans) > 64 and any(st.is_url(p) for _, p in scans):
        with ThreadPoolExecutor(threads) as ex:
            plans = list(ex.map(lambda sp: one(*sp), scans))
    else:
        plans = [one(*sp) for sp in scans]
    done, todo = {}, []
    for (sid, path), p in zip(scans, plans):
        if p is None:
            todo.append((sid, path))
        else:
            done.update({(sid, s): r for s, r in p.items()})
    return done, todo


# ----------------------------------------------------------------------------- the graph

def run_quality(ctx, scan_id, upstream):
    """A scan's QC signals and flags (:func:`pipeline.report.quality_task`), on the
    worker that ran its stages, once they ended; never raises. ``upstream``: stage ->
    result dict of the scan's four tasks. Returns a small dict: scan, stage
    (``quality``), status (``done``/``skipped``/``blocked``/``failed``), reason. A
    failed QC task is left to the driver's QC step, which computes it again."""
    out = dict(scan=scan_id, stage=QUALITY, status="blocked", reason=None)
    if (upstream.get("cleanup") or {}).get("status") not in ("done", "skipped"):
        return out
    try:
        out["status"] = quality_task(task_store(ctx), scan_id, ctx.quality, ctx.ref())
    except Exception as exc:   # the driver's pass recomputes it: a bug shows there
        out.update(status="failed", reason=f"{type(exc).__name__}: {exc}")
    return out


QUALITY = "quality"     # the name of the per-scan QC task after the stages


def build_graph(ctx, scans, token, quality=False):
    """Dask delayed objects of every (scan, stage) task.

    ``scans``: list of (scan_id, path). Returns ``{(scan_id, stage): Delayed}``;
    keys are ``<stage>-<scan_id>-<token>`` so two builds never share a key.
    ``quality``: also a ``(scan_id, "quality")`` task per scan (:func:`run_quality`),
    after its required stages: the QC signals computed on the cluster, beside the
    registrations of other scans, instead of in the driver after them. The context
    is one dependency of every task (shipped once to each worker)."""
    if not scans:
        return {}
    from dask import delayed  # lazy: dask, only a build's task graph (not an up-to-date build)

    context = delayed(ctx, traverse=False, name=f"context-{token}")
    tasks = {}
    for sid, path in scans:
        for spec in ctx.table:
            up = {u: tasks[(sid, u)] for u in spec.reads}
            tasks[(sid, spec.name)] = delayed(run_task, pure=False)(
                context, sid, path, spec.name, up, dask_key_name=f"{spec.name}-{sid}-{token}")
        if quality:
            up = {s.name: tasks[(sid, s.name)] for s in ctx.table if s.required}
            tasks[(sid, QUALITY)] = delayed(run_quality, pure=False)(
                context, sid, up, dask_key_name=f"{QUALITY}-{sid}-{token}")
    return tasks


@dataclass
class BuildResult:
    """Summary of one build (returned by :func:`build`)."""

    ok: list
    failed: dict               # scan_id -> reason (a required stage failed)
    flagged: list
    executed: Counter          # stage -> number of (scan, stage) tasks that ran
    skipped: Counter
    removed: list
    rejected: list
    seconds: float
    tasks: dict                # (scan_id, stage) -> task result
    model: object = None
    report: object = None
    hook_errors: list = field(default_factory=list)
    quality: Counter = field(default_factory=Counter)   # QC task status -> count
    partial: dict = field(default_factory=dict)   # scan_id -> {optional stage: reason}
    metadata: object = None    # pipeline.metadata.Metadata of the scans

    def summary(self):
        """``48 ok, 2 failed, 0 flagged in 31.2 s`` (and ``; colour failed on 3`` when
        optional stages failed on registered scans)."""
        n_ok = len([s for s in self.ok if s not in set(self.flagged)])
        line = (f"{n_ok} ok, {len(self.failed) + len(self.rejected)} failed, "
                f"{len(self.flagged)} flagged in {self.seconds:.1f} s")
        per = Counter(stage for d in self.partial.values() for stage in d)
        if per:
            line += "; " + ", ".join(f"{s} failed on {n}" for s, n in sorted(per.items()))
        return line


def prepare_database(catalog, echo=print):
    """Scans of the catalog; writes the synthetic database first when the
    catalog asks for it and no scan is there."""
    scans = find_scans(catalog)
    syn = catalog["database"].get("synthesize_if_missing")
    if not scans and syn:
        echo(f"mfm build: no scans at {catalog['database']['scans']}; writing {syn['n']} "
             f"synthetic {syn['profile']} scans to {syn['out']}")
        write_database(syn["out"], syn["n"], seed=syn["seed"], profile=syn["profile"],
                       progress=True,
                       workers=min(sch.default_workers(), max(1, syn["n"] // 8)))
        scans = find_scans(catalog)
    if not scans:
        raise InputError(f"no scan files match {catalog['database']['scans']!r}")
    return scans


def build(catalog, *, echo=print, progress=None, client=None, no_report=False,
          model=True, storage_options=None):
    """Build the catalog's database into its store; returns a :class:`BuildResult`.

    ``client``: an existing ``distributed.Client`` to use instead of the
    catalog's scheduler. ``progress``: None = bar on a TTY, plain lines otherwise;
    False = silent. ``model=False`` stops after registration (no QC flags, no
    model); ``no_report`` skips the report."""
    t0 = time.perf_counter()
    found = prepare_database(catalog, echo=echo)
    url = catalog["store"]
    kind = catalog["scheduler"]["kind"]
    if client is None and url.startswith("memory://") and kind not in ("synchronous", "threads"):
        raise InputError(f"a memory:// store lives in one process: use --scheduler "
                         f"synchronous or threads, not {kind}")
    root = st.open_store(url, mode="a", storage_options=storage_options)
    scans = [(sid, p) for sid, p, problem in found if problem is None]
    rejected = [dict(scan_id=sid, path=p, stage="read", reason=problem[0], message=problem[1])
                for sid, p, problem in found if problem is not None]
    ids = {sid for sid, _ in scans}
    present = st.list_scans(root)            # one listing, for the removals and the index
    removed = [s for s in present if s not in ids]
    for s in removed:
        st.remove_scan(root, s)
    meta = st._jsonable(dict(
        code_version=code_version, catalog_path=catalog.path,
        catalog={k: v for k, v in catalog.items()}, rejected=rejected,
        scans=sorted(ids), reference=catalog["reference"],
        reference_hash=reference_hash(catalog["reference"])))
    now = root.attrs.asdict()
    if any(now.get(k) != v for k, v in meta.items()):     # a rebuild: often the same
        root.attrs.update(meta)

    ctx = BuildContext(store=url, units=catalog["database"]["units"],
                       params=catalog.stage_params, storage_options=storage_options,
                       reference=catalog["reference"], quality=catalog.thresholds)
    ref = ctx.ref()              # the one reference of QC, model and report, passed on
    token = fp.hash_bytes(f"{time.time_ns()}-{os.getpid()}".encode())[:10]
    index = st.load_index(root, present=[s for s in present if s in ids])   # a few requests
    results, todo = plan(ctx, root, scans, index=index)   # nothing to do -> no cluster
    tasks = build_graph(ctx, todo, token, quality=model)
    with sch.Runner(kind if tasks else "synchronous", catalog["scheduler"]["workers"],
                    client=client, echo=echo, progress=progress) as runner:
        ran = runner.run(tasks) if tasks else {}
        # the QC tasks' results aside: what they did not compute, the QC step does
        results.update({k: r for k, r in ran.items() if k[1] != QUALITY})
        qc_tasks = Counter(r.get("status") for k, r in ran.items() if k[1] == QUALITY)
        for (sid, stage), r in results.items():   # a task that raised: its worker died
            if "error" in r:
                r.update(scan=sid, stage=stage)
                exc = r.pop("error")
                if not st.scan_failure(root, sid):
                    st.record_failure(root, sid, stage, exc, reason=r["reason"])
        ok, failed, partial = [], {}, {}
        required = [s.name for s in ctx.table if s.required]
        optional = [s.name for s in ctx.table if not s.required]
        for sid, _ in scans:
            if all(results[(sid, s)]["status"] in ("done", "skipped") for s in required):
                ok.append(sid)
                bad = {s: results[(sid, s)]["reason"] or results[(sid, s)]["status"]
                       for s in optional if results[(sid, s)]["status"] in ("failed", "blocked")}
                if bad:
                    partial[sid] = bad
            else:
                bad = next((results[(sid, s)] for s in required
                            if results[(sid, s)]["status"] == "failed"), None)
                failed[sid] = bad["reason"] if bad else "unknown"
        executed = Counter(r["stage"] for r in results.values() if r["status"] in ("done", "failed")
                           and not r.get("cached"))
        skipped = Counter(r["stage"] for r in results.values() if r["status"] == "skipped")
        res = BuildResult(ok=ok, failed=failed, flagged=[], executed=executed, skipped=skipped,
                          removed=removed, rejected=rejected, seconds=0.0, tasks=results,
                          quality=qc_tasks, partial=partial)
        st.update_index(root, index)      # what the tasks wrote (their dirty markers)
        res.metadata = _store_metadata(root, catalog, sorted(ids), index, echo)
        st.update_index(root, index)
        if model:
            # QC signals and flags first (the model leaves flagged scans out), then the model;
            # a scan that failed after cleanup gets the signals of its cleaned scan. The
            # scans that ran have theirs from their QC tasks: this computes the rest (a
            # change of thresholds, a QC task that failed, a store built without QC)
            _step(res, echo, "pipeline.report.apply_quality_flags", apply_quality_flags,
                  root, catalog, sorted(ids), False, None, index, ref)
            st.update_index(root, index)
            # the identity model from the neutral scans (all, without declared expressions)
            res.model = _step(res, echo, "pipeline.modelbuild.build_model", build_model,
                              root, catalog, res.metadata.identity_scans(sorted(ok)),
                              runner.client, ref, None, index)
            # the expression model beside it (issue 28): offsets of expression scans from
            # their subject's neutral, in model/expression
            res.expression_model = _step(
                res, echo, "pipeline.modelbuild.build_expression_model",
                build_expression_model, root, catalog, res.metadata, sorted(ok), runner.client,
                ref, lambda m: echo(f"mfm build: {m}"), index)
            st.update_index(root, index)
            # each scan's colour signals (after the colour model), read by the report
            _step(res, echo, "pipeline.report.apply_colour_quality", apply_colour_quality,
                  root, sorted(ok), index)
            st.update_index(root, index)
        if not no_report:
            # catalog quality.report, else beside the store (as mfm report); the
            # thumbnails drawn on the cluster while it is up
            res.report = _step(res, echo, "pipeline.report.write_report", _write_report,
                               root, catalog, report_path(catalog), index, found,
                               runner.client, storage_options, ref)
    res.flagged = sorted(s for s in ok if index.attrs(s).get("flags"))
    res.seconds = time.perf_counter() - t0
    return res


def _store_metadata(root, catalog, ids, index, echo):
    """The scans' metadata (catalog ``database.metadata``) into their attrs
    (``metadata``: {column: value}; written only where it changed), its problems
    echoed one line each (the build goes on); returns the :class:`Metadata`."""
    md = read_metadata(catalog["database"].get("metadata"), ids)
    for line in md.problems:
        echo(f"mfm build: {line}")
    for sid in ids:
        row = md.rows.get(sid)
        if index.attrs(sid).get("metadata") != row:
            st.update_scan_attrs(root, sid, metadata=row)
    return md


def _write_report(root, catalog, out, index=None, found=None, client=None,
                  storage_options=None, reference=None):
    kw = {} if found is None else {"scans": found}       # the catalog's scans, when known
    try:
        return write_report(root, catalog, out, index=index, client=client,
                            storage_options=storage_options, reference=reference, **kw)
    except OSError as exc:      # a path the user gave (or the store's folder) not writable
        raise InputError(f"cannot write the report to {str(out)!r}: {exc.strerror or exc}")


def _step(res, echo, name, fn, *args):
    """Run one step after the registration (QC flags, model, report): ``fn(*args)``.

    An :class:`MfmError` is a condition of the data or of the user's input (too few
    usable scans for a model, a report path that cannot be written): the scans'
    registrations stay valid, so it is recorded in ``res.hook_errors`` and echoed as
    one line, and the build goes on (``--strict`` makes it exit 1). Any other
    exception is a bug in the step and propagates: the build fails with its traceback."""
    try:
        return fn(*args)
    except MfmError as exc:
        res.hook_errors.append(f"{name}: {exc}")
        echo(f"mfm build: {res.hook_errors[-1]}")
        return None
