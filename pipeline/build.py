"""The build: a Dask graph of per-(scan, stage) tasks over the database, every
output in the Zarr store, resumable by fingerprints, fault-isolated per scan.

The stage table :data:`STAGES` says, per stage, what it reads from the store, the
pure function it calls (in ``stages/``) and what it writes. A task gets only the
scan id, the file path, the build context (store URL, parameters) and its
upstream tasks' small result dicts (status and content hashes): arrays travel
through the store, never through the scheduler.
"""
import dataclasses
import importlib
import json
import os
import socket
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from stages.errors import InputError, MfmError, ScanError

from . import __version__ as code_version
from . import fingerprint as fp
from . import scheduler as sch
from . import store as st
from .catalog import STAGES as STAGE_NAMES, find_scans, registration_params
from .modelbuild import build_model
from .reference import data_path, read_reference, using_reference
from .report import apply_quality_flags, quality_task, report_path, write_report


# ----------------------------------------------------------------------------- context

@dataclass(frozen=True)
class BuildContext:
    """What every task needs, small and picklable (no arrays)."""

    store: str
    units: str = "mm"
    stages: dict = field(default_factory=dict)   # stage -> plain parameter dict
    storage_options: dict = None
    reference: str = "builtin"   # the catalog's reference: builtin or a REF.npz path
    quality: dict = None         # the catalog's quality: section (QC thresholds)

    def params(self, stage):
        """The stage's parameter object (from ``stages.registration.register`` when available)."""
        return _params_cached(self._key())[stage]

    def _key(self):
        k = self.__dict__.get("_key_json")
        if k is None:      # computed once per context (frozen: set behind its back)
            k = fp.canonical_json(self.stages)
            object.__setattr__(self, "_key_json", k)
        return k


@lru_cache(maxsize=8)
def _params_cached(key):
    return registration_params(json.loads(key))


@lru_cache(maxsize=64)
def _stage_static(key, stage):
    """(params dict, its canonical JSON, code version) of a stage: what its fingerprint
    hashes besides the inputs, computed once per parameter set (planning 10,000 scans
    fingerprints 40,000 (scan, stage) pairs)."""
    params = _params_dict(_params_cached(key)[stage])
    version = STAGE_INDEX[stage].code_version()
    tail = (f',"params":{fp.canonical_json(params)},"stage":{fp.canonical_json(stage)},'
            f'"version":{fp.canonical_json(str(version))}}}')
    return params, tail, version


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


@lru_cache(maxsize=8)
def reference_hash(reference="builtin"):
    """Content hash of the reference file (the shipped one for ``builtin``): what
    the stages see of it; a change of reference reruns what depends on it."""
    f = data_path("reference.npz") if reference == "builtin" else None
    with (f.open("rb") if f is not None else open(reference, "rb")) as fh:
        return fp.hash_bytes(fh.read())


@lru_cache(maxsize=8)
def task_reference(reference="builtin"):
    """The reference a task uses (read once per process)."""
    return read_reference(reference)


# ----------------------------------------------------------------------------- adapters

def _params_dict(p):
    if hasattr(p, "to_dict"):
        return p.to_dict()
    if dataclasses.is_dataclass(p):
        return dataclasses.asdict(p)
    return dict(p)


def _split(result, prefix=""):
    """Arrays and JSON attrs of a stage's result dataclass (nested TPS etc. flattened)."""
    arrays, attrs = {}, {}
    for f in dataclasses.fields(result):
        v = getattr(result, f.name)
        name = prefix + f.name
        if isinstance(v, np.ndarray):
            arrays[name] = v
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            a, b = _split(v, prefix=name + "_")
            arrays.update(a)
            attrs.update(b)
        elif isinstance(v, (np.generic, int, float, str, bool, dict, list, tuple)) or v is None:
            attrs[name] = v
    return arrays, attrs


_DENSE = {}          # (path, units) -> (stat key, vertices, faces): this process's dense scans
_DENSE_KEEP = 2      # at most this many kept (a worker's current scan and the one before)


def _read_scan(ctx, path):
    """``read_mesh(path, units)``; a scan above the working-copy budget (cleanup
    ``max_vertices``) is kept in this process (read-only arrays, at most
    :data:`_DENSE_KEEP`) for its resample task, which puts the registration back onto
    the full-resolution scan (:func:`_onto_scan`): a 1.5M-vertex PLY costs 0.2-0.4 s
    to read. Kept under the file's stat key: a changed file is read again."""
    from .io import read_mesh

    try:
        stat = fp.file_stat_key(path)
    except Exception:          # gone or unreadable: read_mesh says why
        stat = None
    key = (str(path), ctx.units)
    hit = _DENSE.get(key)
    if stat is not None and hit is not None and hit[0] == stat:
        return hit[1], hit[2]
    vertices, faces = read_mesh(path, units=ctx.units)
    budget = ctx.params("cleanup").max_vertices          # 0: no working copy
    if stat is not None and budget and len(faces) and len(vertices) > budget:
        vertices.flags.writeable = faces.flags.writeable = False
        _DENSE.pop(key, None)
        while len(_DENSE) >= _DENSE_KEEP:
            _DENSE.pop(next(iter(_DENSE)))
        _DENSE[key] = (stat, vertices, faces)
    return vertices, faces


def _run_cleanup(ctx, scan_id, path, inputs):
    from stages.registration import cleanup as C

    t0 = time.perf_counter()
    vertices, faces = _read_scan(ctx, path)
    t_read = time.perf_counter() - t0
    res = C.cleanup(vertices, faces, ctx.params("cleanup"))
    arrays, attrs = _split(res)
    attrs.update(read_seconds=t_read, n_vertices_read=len(vertices), n_faces_read=len(faces))
    return arrays, attrs


def _run_landmarks(ctx, scan_id, path, inputs):
    from stages.registration import landmarks as L

    c = inputs["cleanup"]
    res = L.find_landmarks(c["vertices"], c["faces"], task_reference(ctx.reference),
                           ctx.params("landmarks"))
    return _split(res)


def _run_warp(ctx, scan_id, path, inputs):
    from stages.registration import warp as W

    ref = task_reference(ctx.reference)
    lm = inputs["landmarks"]
    res = W.warp(inputs["cleanup"]["vertices"], lm["landmarks"], ref.landmark_points,
                 ctx.params("warp"), confidence=lm.get("confidence"))
    arrays, attrs = _split(res)
    arrays["fill"] = res.to_scan(np.asarray(ref.vertices, np.float64))
    return arrays, attrs


def _run_resample(ctx, scan_id, path, inputs):
    from stages.registration import resample as R
    from stages.registration.warp import TPS, apply_tps
    c, w = inputs["cleanup"], inputs["warp"]
    # as stages.registration.register.register: missing vertices are their ray origins carried
    # back into the scan frame by the inverse warp (rebuilt from the warp's arrays)
    inverse = TPS(w["inverse_centers"], w["inverse_weights"], w["inverse_affine"])
    res = R.resample(w["vertices"], c["faces"], c["vertices"], task_reference(ctx.reference),
                     ctx.params("resample"), fill=lambda pts: apply_tps(inverse, pts))
    arrays, attrs = _split(res)
    cattrs = st.stage_attrs(task_store(ctx), scan_id, "cleanup") or {}
    if "scan_to_work" in (cattrs.get("arrays") or ()):
        arrays.update(_onto_scan(ctx, scan_id, path, res, c["faces"]))
        attrs["n_on_scan"] = int(arrays["on_scan"].sum())
    if not np.isfinite(arrays["registered"]).all():
        raise ScanError("resample", "degenerate", "the registration has non-finite vertices")
    attrs["coverage"] = float(np.mean(res.valid))
    return arrays, attrs


def _onto_scan(ctx, scan_id, path, res, work_faces):
    """A scan cleaned as its working copy (``cleanup/scan_to_work``): the
    registered points moved onto the full-resolution scan (as its cleanup task read
    it, when that ran in this process: :func:`_read_scan`; else read again), triangle
    + barycentric into the scan file's faces; the working copy's hit kept as
    ``work_triangle``/``work_barycentric``."""
    from stages.registration.workcopy import onto_scan

    s2w = st.read_stage(task_store(ctx), scan_id, "cleanup", ["scan_to_work"])[0]["scan_to_work"]
    vertices, faces = _read_scan(ctx, path)     # kept by the cleanup task in this process
    on = onto_scan(res.registered, res.valid, work_faces, res.triangle, vertices, faces, s2w,
                   tolerance_mm=ctx.params("cleanup").scan_tolerance_mm)
    return dict(registered=on.points, triangle=on.triangle, barycentric=on.barycentric,
                on_scan=on.on_scan, work_triangle=res.triangle, work_barycentric=res.barycentric)


def _version(module):
    def get():
        return str(importlib.import_module(module).VERSION)
    return get


@dataclass(frozen=True)
class Stage:
    """One row of the stage table: name, inputs (upstream stage -> array names),
    the adapter ``run(ctx, scan_id, path, inputs) -> (arrays, attrs)``, the stage
    module's version, whether the reference is an input, the adapter's version."""

    name: str
    reads: dict
    run: object
    version: object
    uses_reference: bool = True
    adapter: str = "1"       # bump when the adapter's output changes

    def code_version(self):
        """Version in the fingerprint: the stage module's VERSION + the adapter's."""
        return f"{self.version()}+a{self.adapter}"


STAGES = (
    Stage("cleanup", {}, _run_cleanup, _version("stages.registration.cleanup"), uses_reference=False),
    Stage("landmarks", {"cleanup": ("vertices", "faces")}, _run_landmarks,
          _version("stages.registration.landmarks")),
    Stage("warp", {"cleanup": ("vertices",), "landmarks": ("landmarks", "confidence")},
          _run_warp, _version("stages.registration.warp")),
    Stage("resample", {"cleanup": ("vertices", "faces"),
                       "warp": ("vertices", "inverse_centers", "inverse_weights",
                                "inverse_affine")},
          _run_resample, _version("stages.registration.resample")),
)
STAGE_INDEX = {s.name: s for s in STAGES}
assert tuple(s.name for s in STAGES) == STAGE_NAMES == st.STAGE_NAMES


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


def _file_hash(root, scan_id, path, view=None):
    """Content hash of the scan file, cached in the scan group's attrs
    (``file_cache``: stat key + hash, see ``fingerprint.cached_file_hash``): read
    and hashed only when its size, mtime or inode (an object's ETag) changed.
    The entry is a fact about the file, right whatever happens to the build.
    ``view``: where the cached entry is read (default: the scan group)."""
    view = view if view is not None else _Truth(root)
    entry = view.attrs(scan_id).get("file_cache")
    digest, new = fp.cached_file_hash(path, entry)
    if new is not None:
        try:
            st.update_scan_attrs(root, scan_id, file_cache=new)
        except Exception:     # a read-only store: the hash is right, only not cached
            pass
    return digest


def _check(ctx, root, scan_id, path, stage, upstream, view=None):
    """Fingerprint one (scan, stage) and compare with the store (``view``: the
    :class:`pipeline.store.ScanIndex` the driver plans from; default: the scan's
    groups, one look-up each).

    Returns ``(out, params, inputs, key)``; ``out["status"]`` is ``skipped`` (up to
    date), ``failed`` (a cached deterministic failure, or the inputs cannot be
    hashed), ``blocked`` (an upstream stage did not finish) or None (must run)."""
    spec = STAGE_INDEX[stage]
    view = view if view is not None else _Truth(root)
    out = dict(scan=scan_id, stage=stage, status="blocked", output_hash=None,
               seconds=0.0, fingerprint=None, reason=None)
    if any(u is None or u.get("status") not in ("done", "skipped") for u in upstream.values()):
        return out, None, None, None
    try:
        params, tail, version = _stage_static(ctx._key(), stage)
        if spec.name == "cleanup":
            inputs = {"file": _file_hash(root, scan_id, path, view), "units": ctx.units}
        else:
            inputs = {u: upstream[u]["output_hash"] for u in spec.reads}
        if spec.uses_reference:
            inputs["reference"] = reference_hash(ctx.reference)
        if not all(isinstance(v, str) for v in inputs.values()):
            raise TypeError("inputs must map names to content-hash strings")
        key = _fingerprint(tail, inputs)
    except Exception as exc:     # unreadable file, bad parameter, missing stage code
        fail = st.record_failure(root, scan_id, stage, exc)
        out.update(status="failed", reason=fail["reason"])
        return out, None, None, None
    out.update(fingerprint=key, status=None)
    attrs = view.stage(scan_id, stage)
    if attrs is not None and attrs.get("fingerprint") == key:
        out.update(status="skipped", output_hash=attrs["output_hash"],
                   seconds=attrs.get("seconds", 0.0))
        return out, params, inputs, key
    failure = view.attrs(scan_id).get("failure")
    if failure is not None and failure.get("task") == stage and \
            failure.get("fingerprint") == key and failure.get("reason") != "exception":
        out.update(status="failed", reason=failure["reason"], cached=True)
    return out, params, inputs, key


def run_task(ctx, scan_id, path, stage, upstream):
    """Run (or skip) one (scan, stage); never raises for a bad scan.

    ``upstream``: stage -> result dict of the tasks this one reads from. Returns
    a small dict: scan, stage, status (``done``/``skipped``/``failed``/
    ``blocked``), output_hash, seconds, fingerprint, reason."""
    spec = STAGE_INDEX[stage]
    root = task_store(ctx)
    out, params, inputs, key = _check(ctx, root, scan_id, path, stage, upstream)
    if out["status"] is not None:
        return out
    failure = st.scan_failure(root, scan_id)
    if failure is not None and failure.get("task") == stage:
        st.clear_failure(root, scan_id)          # retried: inputs, params or code changed
    t0 = time.perf_counter()
    try:
        data = {u: st.read_stage(root, scan_id, u, names)[0] for u, names in spec.reads.items()}
        arrays, extra = spec.run(ctx, scan_id, path, data)
        seconds = time.perf_counter() - t0
        meta = dict(extra, version=spec.code_version(), params=params, inputs=inputs,
                    seconds=seconds, output_hash=fp.hash_arrays(arrays),
                    host=socket.gethostname(), pid=os.getpid())
        if stage == "cleanup":
            st.update_scan_attrs(root, scan_id, source=path, file_hash=inputs["file"])
        st.write_stage(root, scan_id, stage, arrays, meta, key)
    except Exception as exc:
        for later in STAGES[[s.name for s in STAGES].index(stage):]:
            st.remove_stage(root, scan_id, later.name)
        fail = st.record_failure(root, scan_id, stage, exc, fingerprint=key)
        out.update(status="failed", reason=fail["reason"], seconds=time.perf_counter() - t0)
        return out
    out.update(status="done", output_hash=meta["output_hash"], seconds=seconds)
    return out


def plan_scan(ctx, root, scan_id, path, index=None):
    """The results of a scan's stages if nothing needs to run (every stage up to
    date, or a cached failure), else None. Cheap: a stat of the file (hashed only
    when it changed) and the entry of ``index`` (a :class:`pipeline.store.ScanIndex`;
    default: the scan's groups, ~6 look-ups)."""
    results = {}
    for spec in STAGES:
        up = {u: results[u] for u in spec.reads}
        out, *_ = _check(ctx, root, scan_id, path, spec.name, up, index)
        if out["status"] is None:
            return None
        results[spec.name] = out
    return results


class _UpToDate:
    """The common case of planning, fast: a scan whose file's stat key is the one cached
    in its index entry and whose four stages are committed with the fingerprints
    :func:`_check` would compute (the same strings as :func:`_fingerprint`, from a
    format made once per stage). Anything else (a changed or new file, a failure, a
    stage to run) is left to :func:`plan_scan`; nothing is hashed or written here."""

    def __init__(self, ctx, index):
        self.index, self.units = index, ctx.units
        self.ref = reference_hash(ctx.reference)
        # _check's way with a non-string unit is a failure: plan_scan's business
        self.off = not (isinstance(ctx.units, str) and _PLAIN.match(ctx.units) and
                        _PLAIN.match(self.ref))
        self.specs = []
        for spec in STAGES:
            tail = _stage_static(ctx._key(), spec.name)[1]
            names = sorted(set(spec.reads) | ({"file", "units"} if spec.name == "cleanup"
                                              else set()) |
                           ({"reference"} if spec.uses_reference else set()))
            head = ",".join(f'"{k}":"%s"' for k in names)
            self.specs.append((spec.name, names, '{"inputs":{' + head + "}" +
                               tail.replace("%", "%%")))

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
        for name, names, form in self.specs:
            key = fp.hash_bytes((form % tuple(known[k] for k in names)).encode())
            done = stages.get(name)
            if done is None or done.get("fingerprint") != key:
                return None
            out = done.get("output_hash")
            if not isinstance(out, str) or not _PLAIN.match(out):
                return None
            known[name] = out
            results[name] = dict(scan=scan_id, stage=name, status="skipped", output_hash=out,
                                 seconds=done.get("seconds", 0.0), fingerprint=key,
                                 reason=None)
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
        from .catalog import quality_thresholds

        th = quality_thresholds({"quality": ctx.quality})
        out["status"] = quality_task(task_store(ctx), scan_id, th, task_reference(ctx.reference))
    except Exception as exc:   # the driver's pass recomputes it: a bug shows there
        out.update(status="failed", reason=f"{type(exc).__name__}: {exc}")
    return out


QUALITY = "quality"     # the name of the per-scan QC task after the four stages


def build_graph(ctx, scans, token, quality=False):
    """Dask delayed objects of every (scan, stage) task.

    ``scans``: list of (scan_id, path). Returns ``{(scan_id, stage): Delayed}``;
    keys are ``<stage>-<scan_id>-<token>`` so two builds never share a key.
    ``quality``: also a ``(scan_id, "quality")`` task per scan (:func:`run_quality`),
    after its four stages: the QC signals computed on the cluster, beside the
    registrations of other scans, instead of in the driver after them."""
    if not scans:
        return {}
    from dask import delayed  # lazy: `mfm status` imports this module, dask is slow to load

    tasks = {}
    for sid, path in scans:
        for spec in STAGES:
            up = {u: tasks[(sid, u)] for u in spec.reads}
            tasks[(sid, spec.name)] = delayed(run_task, pure=False)(
                ctx, sid, path, spec.name, up, dask_key_name=f"{spec.name}-{sid}-{token}")
        if quality:
            up = {s.name: tasks[(sid, s.name)] for s in STAGES}
            tasks[(sid, QUALITY)] = delayed(run_quality, pure=False)(
                ctx, sid, up, dask_key_name=f"{QUALITY}-{sid}-{token}")
    return tasks


@dataclass
class BuildResult:
    """Summary of one build (returned by :func:`build`)."""

    ok: list
    failed: dict               # scan_id -> reason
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

    def summary(self):
        """``48 ok, 2 failed, 0 flagged in 31.2 s``."""
        n_ok = len([s for s in self.ok if s not in set(self.flagged)])
        return (f"{n_ok} ok, {len(self.failed) + len(self.rejected)} failed, "
                f"{len(self.flagged)} flagged in {self.seconds:.1f} s")


def prepare_database(catalog, echo=print):
    """Scans of the catalog; writes the synthetic database first when the
    catalog asks for it and no scan is there."""
    scans = find_scans(catalog)
    syn = catalog["database"].get("synthesize_if_missing")
    if not scans and syn:
        try:  # lazy: only when the catalog asks for a synthetic database
            from data_synth import write_database
        except ImportError as exc:
            raise InputError(f"no scans match {catalog['database']['scans']!r} and the "
                             f"synthetic data generator is not available ({exc})")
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
    """Build the catalog's database into its store; returns a :class:`BuildResult`
    (:func:`_build`, with the catalog's reference as the one QC, model and report use)."""
    with using_reference(task_reference(catalog["reference"])):
        return _build(catalog, echo=echo, progress=progress, client=client,
                      no_report=no_report, model=model, storage_options=storage_options)


def _build(catalog, *, echo=print, progress=None, client=None, no_report=False,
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
                       stages=catalog["stages"], storage_options=storage_options,
                       reference=catalog["reference"], quality=catalog.get("quality"))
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
        ok, failed = [], {}
        for sid, _ in scans:
            last = results[(sid, STAGES[-1].name)]
            if last["status"] in ("done", "skipped"):
                ok.append(sid)
            else:
                bad = next((results[(sid, s.name)] for s in STAGES
                            if results[(sid, s.name)]["status"] == "failed"), None)
                failed[sid] = bad["reason"] if bad else "unknown"
        executed = Counter(r["stage"] for r in results.values() if r["status"] in ("done", "failed")
                           and not r.get("cached"))
        skipped = Counter(r["stage"] for r in results.values() if r["status"] == "skipped")
        res = BuildResult(ok=ok, failed=failed, flagged=[], executed=executed, skipped=skipped,
                          removed=removed, rejected=rejected, seconds=0.0, tasks=results,
                          quality=qc_tasks)
        st.update_index(root, index)      # what the tasks wrote (their dirty markers)
        if model:
            # QC signals and flags first (the model leaves flagged scans out), then the model;
            # a scan that failed after cleanup gets the signals of its cleaned scan. The
            # scans that ran have theirs from their QC tasks: this computes the rest (a
            # change of thresholds, a QC task that failed, a store built without QC)
            _step(res, echo, "pipeline.report.apply_quality_flags", apply_quality_flags,
                  root, catalog, sorted(ids), False, None, index)
            st.update_index(root, index)
            res.model = _step(res, echo, "pipeline.modelbuild.build_model", build_model,
                              root, catalog, sorted(ok), runner.client, None, None, index)
            st.update_index(root, index)
        if not no_report:
            # catalog quality.report, else beside the store (as mfm report); the
            # thumbnails drawn on the cluster while it is up
            res.report = _step(res, echo, "pipeline.report.write_report", _write_report,
                               root, catalog, report_path(catalog), index, found,
                               runner.client, storage_options)
    res.flagged = sorted(s for s in ok if index.attrs(s).get("flags"))
    res.seconds = time.perf_counter() - t0
    return res


def _write_report(root, catalog, out, index=None, found=None, client=None,
                  storage_options=None):
    kw = {} if found is None else {"scans": found}       # the catalog's scans, when known
    try:
        return write_report(root, catalog, out, index=index, client=client,
                            storage_options=storage_options, **kw)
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
