"""The stage table: every per-scan stage of a build, declared once.

One :class:`Stage` row per stage says its name, its parameter class, what it reads
from the store, the adapter that calls its pure function in ``stages/``, its
version, and whether a scan needs it to count as registered. Everything else is
derived from the table:

- the catalog's ``stages:`` keys and their validation (:func:`stage_params`);
- the store's group names ``scans/<id>/<stage>/`` and the build's task graph;
- the fingerprint of each (scan, stage): its declared inputs' content hashes,
  its parameters and its version (``pipeline.build``);
- the status and report columns (``seconds_<stage>``; ``<stage>_status`` for an
  optional stage);
- the options ``--<stage>-<parameter>`` of ``mfm register`` and ``mfm build``, and
  ``docs/parameters.md`` (``python tools/parameters_doc.py``).

This module is light: it imports no stage code until a parameter class or an
adapter is needed (``mfm status`` reads the table without loading the method).

Adding a stage: a pure module in ``stages/``, a parameter class (a frozen
:class:`stages.params.StageParams` dataclass), an adapter here and one row in
:data:`STAGES` (or :func:`register_stage` at run time). See ``CONTRIBUTING.md``.
"""
import dataclasses
import importlib
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np

from stages.errors import InputError, ScanError

from . import fingerprint as fp
from . import store as st


@dataclass(frozen=True, eq=False)
class Stage:
    """One row of the stage table.

    Attributes
    ----------
    name : str
        Store group ``scans/<id>/<name>``, catalog key ``stages.<name>``, CLI
        options ``--<name>-<parameter>``, report column ``seconds_<name>``.
    params : str
        ``"module:Class"`` of its parameter dataclass (defaults = the method's).
    module : str
        The ``stages`` module whose ``VERSION`` enters the fingerprint.
    run : callable
        The adapter ``run(ctx, scan_id, path, inputs) -> (arrays, attrs)``:
        ``ctx.params[name]`` is the validated parameter object, ``ctx.ref()`` the
        reference; ``inputs`` is ``{stage: {array: ndarray}}``, exactly what
        ``reads`` declares.
    reads : dict
        ``{upstream stage: (array, ...)}``; a name ending in ``?`` is read when the
        upstream stage wrote it (e.g. the working copy's ``scan_to_work?``).
    scan_file : bool
        The stage reads the scan file (its content hash and the database's units
        are inputs of the fingerprint).
    files : callable or None
        ``files(ctx, path) -> {name: file path}``: further input files (e.g. a
        scan's texture image) whose content hashes are inputs of the fingerprint.
    required : bool
        A scan counts as registered only when every required stage is done; an
        optional stage may fail (its own reason in status and the report) without
        failing the scan.
    uses_reference : bool
        The reference's content hash is an input of the fingerprint.
    adapter : str
        The adapter's own version (bump when its output changes).
    summary : str
        One line for ``--help`` and the docs.
    """

    name: str
    params: str
    module: str
    run: Callable
    reads: dict = field(default_factory=dict)
    scan_file: bool = False
    files: Optional[Callable] = None
    required: bool = True
    uses_reference: bool = True
    adapter: str = "1"
    summary: str = ""

    def param_class(self):
        """The parameter dataclass (imported on first use)."""
        mod, cls = self.params.split(":")
        return getattr(importlib.import_module(mod), cls)

    def code_version(self):
        """Version in the fingerprint: the stage module's VERSION + the adapter's."""
        return f"{importlib.import_module(self.module).VERSION}+a{self.adapter}"

    def array_names(self, upstream):
        """``(always, if_present)`` array names this stage reads from ``upstream``."""
        names = self.reads.get(upstream, ())
        return ([n for n in names if not n.endswith("?")],
                [n[:-1] for n in names if n.endswith("?")])


# ----------------------------------------------------------------------------- adapters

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


def read_scan(ctx, path):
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
    budget = ctx.params["cleanup"].max_vertices          # 0: no working copy
    if stat is not None and budget and len(faces) and len(vertices) > budget:
        vertices.flags.writeable = faces.flags.writeable = False
        _DENSE.pop(key, None)
        while len(_DENSE) >= _DENSE_KEEP:
            _DENSE.pop(next(iter(_DENSE)))
        _DENSE[key] = (stat, vertices, faces)
    return vertices, faces


def _run_cleanup(ctx, scan_id, path, inputs):
    from stages.registration.cleanup import cleanup

    t0 = time.perf_counter()
    vertices, faces = read_scan(ctx, path)
    t_read = time.perf_counter() - t0
    arrays, attrs = _split(cleanup(vertices, faces, ctx.params["cleanup"]))
    attrs.update(read_seconds=t_read, n_vertices_read=len(vertices), n_faces_read=len(faces))
    return arrays, attrs


def _run_landmarks(ctx, scan_id, path, inputs):
    from stages.registration.landmarks import find_landmarks

    c = inputs["cleanup"]
    return _split(find_landmarks(c["vertices"], c["faces"], ctx.ref(), ctx.params["landmarks"]))


def _run_warp(ctx, scan_id, path, inputs):
    from stages.registration.warp import warp

    ref = ctx.ref()
    lm = inputs["landmarks"]
    res = warp(inputs["cleanup"]["vertices"], lm["landmarks"], ref.landmark_points,
               ctx.params["warp"], confidence=lm.get("confidence"))
    arrays, attrs = _split(res)
    arrays["fill"] = res.to_scan(np.asarray(ref.vertices, np.float64))
    return arrays, attrs


def _run_resample(ctx, scan_id, path, inputs):
    """The step of ``stages.registration.register.register`` after the warp
    (:func:`~stages.registration.register.resample_onto_scan`), from the store's arrays:
    missing vertices are their ray origins carried back into the scan frame by the
    inverse warp (rebuilt from the warp's arrays). A scan cleaned as its working copy is
    put back onto the full-resolution scan (as its cleanup task read it, when that ran in
    this process: :func:`read_scan`; else read again): triangle + barycentric into the
    scan file's faces, the working copy's hit kept as ``work_triangle``/``work_barycentric``."""
    from stages.registration.register import resample_onto_scan
    from stages.registration.warp import TPS, apply_tps

    c, w = inputs["cleanup"], inputs["warp"]
    inverse = TPS(w["inverse_centers"], w["inverse_weights"], w["inverse_affine"])
    dense = "scan_to_work" in c                # cleaned as its working copy
    res, on, _ = resample_onto_scan(
        w["vertices"], c["vertices"], c["faces"], ctx.ref(), ctx.params["resample"],
        lambda pts: apply_tps(inverse, pts), scan=read_scan(ctx, path) if dense else None,
        scan_to_work=c["scan_to_work"] if dense else None,
        tolerance_mm=ctx.params["cleanup"].scan_tolerance_mm,
        local=inputs["landmarks"].get("local"))
    arrays, attrs = _split(res)
    if on is not None:
        arrays.update(registered=on.points, triangle=on.triangle, barycentric=on.barycentric,
                      on_scan=on.on_scan, work_triangle=res.triangle,
                      work_barycentric=res.barycentric)
        attrs["n_on_scan"] = int(arrays["on_scan"].sum())
    attrs["coverage"] = float(np.mean(res.valid))
    return arrays, attrs


def _colour_files(ctx, path):
    from .io import texture_files

    return texture_files(path)


def _run_colour(ctx, scan_id, path, inputs):
    """The scan's own colour at the registered vertices (stages.registration.colour) through
    resample's map-back; a working copy's vertices on the scan (``on_scan``) are in the
    scan file's faces already, the others in the cleaned working copy's."""
    from stages.registration import colour as C

    from .io import read_colour

    c, r = inputs["cleanup"], inputs["resample"]
    valid = np.asarray(r["valid"], bool)
    try:
        src = read_colour(path)                 # the file's colour + its own mesh, one read
    except ScanError as exc:
        if exc.reason != "no_colour":           # a colour that cannot be read: its reason
            raise
        # a file without colour (a shape-only scanner) is not a failure: no colour
        return (dict(colour=np.zeros((len(valid), 3), np.uint16),
                     valid=np.zeros(len(valid), bool), gain=np.ones(3)),
                dict(source="none", bits=0, channels=0, n_coloured=0, coverage=0.0,
                     mean_srgb=None, n_unmatched=0, n_seam=0, note=exc.message))
    if src.faces is None:                       # colours read without the mesh (PLY)
        src.vertices, src.faces = read_scan(ctx, path) if "on_scan" in r else (None, None)
    if "on_scan" in r:
        on = valid & np.asarray(r["on_scan"], bool)
        corners, bary, matched = C.map_back(valid & ~on, r["work_triangle"],
                                            r["work_barycentric"], c["faces"],
                                            c["kept_vertex_ids"], src.vertices, src.faces,
                                            match=src.kind == "texture")
        corners[on] = src.faces[np.asarray(r["triangle"])[on]]
        bary[on] = np.asarray(r["barycentric"], np.float64)[on]
        matched[on] = True
    else:
        corners, bary, matched = C.map_back(valid, r["triangle"], r["barycentric"], c["faces"],
                                            c["kept_vertex_ids"], src.vertices, src.faces,
                                            match=src.kind == "texture")
    kw = (dict(vertex_colours=src.colours) if src.kind == "vertex"
          else dict(uv=src.uv, image=src.image))
    res = C.colour(valid, corners, bary, matched, r.get("kind"), params=ctx.params["colour"],
                   **kw)
    codes = np.round(np.clip(res.colour, 0, 1) * 65535).astype(np.uint16)
    n_valid = int(valid.sum())
    mean = res.colour[res.valid].mean(0) if res.valid.any() else np.full(3, np.nan)
    return (dict(colour=codes, valid=res.valid, gain=res.gain),
            dict(source=src.kind, bits=src.bits, channels=src.channels,
                 n_coloured=int(res.valid.sum()),
                 coverage=float(res.valid.sum() / max(n_valid, 1)),
                 mean_srgb=[float(x) for x in mean], n_unmatched=res.n_unmatched,
                 n_seam=res.n_seam))


# ----------------------------------------------------------------------------- the table

STAGES = (
    Stage("cleanup", "stages.registration.cleanup:CleanupParams", "stages.registration.cleanup",
          _run_cleanup, scan_file=True, uses_reference=False,
          summary="duplicate/unreferenced vertices, bad faces, non-manifold parts, fragments, "
                  "spikes (PyMeshLab); holes stay open"),
    Stage("landmarks", "stages.registration.landmarks:LandmarkParams",
          "stages.registration.landmarks", _run_landmarks,
          reads={"cleanup": ("vertices", "faces")},
          summary="the reference's landmarks on the scan by three-stage ICP: start pose, "
                  "rigid, affine, a local affine per landmark patch"),
    Stage("warp", "stages.registration.warp:WarpParams", "stages.registration.warp", _run_warp,
          reads={"cleanup": ("vertices",), "landmarks": ("landmarks", "confidence")},
          summary="thin-plate spline of the scan onto the reference, f(q_i) = p_i"),
    Stage("resample", "stages.registration.resample:ResampleParams",
          "stages.registration.resample", _run_resample,
          reads={"cleanup": ("vertices", "faces", "scan_to_work?"),
                 "landmarks": ("local?",),
                 "warp": ("vertices", "inverse_centers", "inverse_weights", "inverse_affine")},
          summary="each reference vertex's normal cast into the warped scan; triangle + "
                  "barycentric kept, mapped back into the scan"),
    Stage("colour", "stages.registration.colour:ColourParams", "stages.registration.colour",
          _run_colour, scan_file=True, files=_colour_files, required=False,
          uses_reference=False,
          reads={"cleanup": ("faces", "kept_vertex_ids"),
                 "resample": ("valid", "triangle", "barycentric", "kind", "on_scan?",
                              "work_triangle?", "work_barycentric?")},
          summary="the scan's own per-vertex colours or texture at each registered vertex "
                  "(optional: a scan without colour registers; its colour gets a reason)"),
)


def names(table=None):
    """Stage names in run order."""
    return tuple(s.name for s in (STAGES if table is None else table))


def required_names(table=None):
    """Names of the stages a scan needs to count as registered, in run order."""
    return tuple(s.name for s in (STAGES if table is None else table) if s.required)


def get(name, table=None):
    """The row named ``name``; KeyError if there is none."""
    for s in (STAGES if table is None else table):
        if s.name == name:
            return s
    raise KeyError(name)


def check_table(table):
    """ValueError unless ``table`` is a valid stage table: unique names, every read
    stage earlier in the table, the required stages first (an optional stage is never
    read by a required one)."""
    seen = {}
    for s in table:
        if s.name in seen or not s.name.isidentifier():
            raise ValueError(f"stage name {s.name!r} is taken or not an identifier")
        for u in s.reads:
            if u not in seen:
                raise ValueError(f"stage {s.name!r} reads {u!r}, which does not run before it")
            if s.required and not seen[u].required:
                raise ValueError(f"required stage {s.name!r} reads optional stage {u!r}")
        seen[s.name] = s
    return tuple(table)


def register_stage(stage, after=None):
    """Add ``stage`` to the table (after the stage named ``after``, default last).

    Every process that runs its tasks must have it registered too: a stage that
    ships with mfm is a row of :data:`STAGES`; a plug-in registers it when its module
    is imported (a local scheduler shares the driver's table)."""
    global STAGES
    rows = [s for s in STAGES if s.name != stage.name]
    at = len(rows) if after is None else names(rows).index(after) + 1
    STAGES = check_table(rows[:at] + [stage] + rows[at:])
    return stage


def unregister_stage(name):
    """Remove the row named ``name`` (e.g. a test's toy stage)."""
    global STAGES
    STAGES = check_table([s for s in STAGES if s.name != name])


def stage_params(overrides=None, table=None):
    """``{stage: validated parameter object}`` from the catalog's ``stages:`` mapping
    of overrides (stage -> {parameter: value}; absent = the defaults). InputError
    names an unknown stage or parameter, or a bad value."""
    table = STAGES if table is None else table
    overrides = dict(overrides or {})
    unknown = sorted(set(map(str, overrides)) - set(names(table)))
    if unknown:
        raise InputError(f"unknown stage(s) {', '.join(unknown)} (stages: "
                         f"{', '.join(names(table))})")
    out = {}
    for s in table:
        given = overrides.get(s.name) or {}
        if not isinstance(given, dict):
            raise InputError(f"stages.{s.name} must be a mapping of parameters")
        try:
            out[s.name] = s.param_class().from_dict(given)
        except (ValueError, TypeError) as exc:
            raise InputError(f"bad stage parameters: {exc}")
    return out


def read_inputs(root, scan_id, stage):
    """``{upstream: {array: ndarray}}``: what ``stage`` (a :class:`Stage`) declares it
    reads, from the store's committed stages (one read per upstream stage)."""
    out = {}
    for u in stage.reads:
        always, maybe = stage.array_names(u)
        out[u] = st.read_stage(root, scan_id, u, always, optional=maybe)[0]
    return out
