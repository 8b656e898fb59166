"""The QC step of the build: per-scan quality signals (``stages.qc.quality``) and flags
written to the store's scan attrs."""
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict

import numpy as np

from stages.qc.quality import REASONS, REMOVED_VERTEX_KINDS, flag_reasons, quality_signals

from .. import store as S
from ..catalog import quality_thresholds
from ..fingerprint import PLAIN, canonical_json, hash_bytes
from ..modelbuild import ModelParams, model_params
from ..reference import store_reference
from .. import stagetable

QC_VERSION = "2"
#: the model's default χ² p-value threshold (:class:`pipeline.modelbuild.ModelParams`)
DEFAULT_OUTLIER_P = ModelParams().outlier_p


def thresholds(catalog):
    """:class:`stages.qc.quality.QualityThresholds` from the catalog's ``quality:`` section
    (InputError if bad); :func:`pipeline.catalog.quality_thresholds`."""
    return quality_thresholds(catalog)


def outlier_threshold(catalog):
    """The model's χ² p-value threshold (catalog ``model.outlier_p``), for the histogram."""
    return model_params(catalog).outlier_p


def _committed(root, scan_id, stage):
    return S.stage_attrs(root, scan_id, stage) is not None


def scan_quality(root, scan_id, th, reference=None):
    """QC signals of one scan (dict) from its committed stages; None without a cleanup.

    A scan whose registration failed after cleanup gets the signals of its cleaned scan
    (double surface, cleanup removals), which may explain the failure."""
    if not _committed(root, scan_id, "cleanup"):
        return None
    ref = reference if reference is not None else store_reference(root)
    kw = {}
    cl, ca = S.read_stage(root, scan_id, "cleanup")
    kw.update(scan_vertices=cl.get("vertices"), scan_faces=cl.get("faces"))
    kw["removed"] = _removed_counts(cl, ca)
    kw["n_input_vertices"] = _input_vertices(ca, cl, kw["removed"])
    if _committed(root, scan_id, "landmarks"):
        lm, _ = S.read_stage(root, scan_id, "landmarks")
        kw["landmark_residual"] = lm.get("residual")
        if lm.get("affine") is not None and lm.get("rigid") is not None:
            kw["global_transform"] = np.asarray(lm["affine"]) @ np.asarray(lm["rigid"])
    if _committed(root, scan_id, "resample"):
        res, _ = S.read_stage(root, scan_id, "resample")
        kw.update(registered=res["registered"], valid=res["valid"],
                  distance=res.get("distance"))
    return quality_signals(reference_vertices=ref.vertices, reference_faces=ref.faces,
                           thresholds=th, **kw)


def _removed_counts(arrays, attrs):
    """Cleanup removal counts from the stage's attrs (``removed`` dict) or arrays."""
    r = attrs.get("removed")
    if isinstance(r, dict):
        return {k: int(v) for k, v in r.items() if isinstance(v, (int, float))}
    out = {k[len("removed_"):]: int(np.asarray(v).sum()) for k, v in arrays.items()
           if k.startswith("removed_")}
    return out or None


def _input_vertices(attrs, arrays, removed):
    for key in ("n_vertices_read", "n_input_vertices"):
        if isinstance(attrs.get(key), (int, float)) and attrs[key] > 0:
            return int(attrs[key])
    if "vertices" in arrays and removed is not None:  # kept + removed (splits add copies)
        n = len(arrays["vertices"]) + sum(removed.get(k, 0) for k in REMOVED_VERTEX_KINDS
                                          if k != "spikes")
        return int(n - removed.get("nonmanifold_vertices", 0)) or None
    return None


def quality_fingerprint(root, scan_id, th, index=None):
    """Hash of what a scan's QC signals depend on: its stage fingerprints and the thresholds
    (read from ``index``, a :class:`pipeline.store.ScanIndex`, when given):
    ``hash_params({"stages": ..., "thresholds": asdict(th), "version": QC_VERSION})``, the
    same string formatted directly (the QC step fingerprints every scan on each build). The
    colour thresholds (``colour_*``) are not in it: the colour flags are the report's."""
    get = index.fingerprint if index is not None else (lambda sid, s: S.stage_fingerprint(
        root, sid, s))
    fps = [get(scan_id, s) for s in _SORTED]
    form, tail = _forms(th)
    if all(v is None or (isinstance(v, str) and PLAIN.match(v)) for v in fps):
        text = form % tuple("null" if v is None else f'"{v}"' for v in fps)
    else:
        text = f'{{"stages":{canonical_json(dict(zip(_SORTED, fps)))}{tail}'
    return hash_bytes(text.encode())


_SORTED = tuple(sorted(stagetable.required_names()))   # the QC reads the registration


def _forms(th, _cache={}):
    """(format of the whole JSON text with one ``%s`` per stage, the text after the
    stages) of ``quality_fingerprint``, once per thresholds object."""
    key = repr(th)
    if key not in _cache:
        _cache.clear()
        shape = {k: v for k, v in asdict(th).items() if not k.startswith("colour_")}
        tail = (f',"thresholds":{canonical_json(shape)},'
                f'"version":{canonical_json(QC_VERSION)}}}')
        head = ",".join(f'"{s}":%s' for s in _SORTED)
        _cache[key] = ('{"stages":{' + head + "}" + tail.replace("%", "%%"), tail)
    return _cache[key]


def store_quality(root, scan_id, th, key, reference=None):
    """Compute one scan's QC signals (:func:`scan_quality`) and write them, with their
    fingerprint ``key`` (:func:`quality_fingerprint`), to ``scans/<id>.attrs['quality']``;
    its QC flags replace earlier QC codes in ``attrs['flags']`` (others' flags are kept).
    Returns the QC reasons (list of str), None for a scan without a committed cleanup."""
    sig = scan_quality(root, scan_id, th, reference)
    if sig is None:
        return None
    reasons = flag_reasons(sig, th)
    a = S.scan_attrs(root, scan_id)      # the truth: the flags of others are kept
    old = [f for f in (a.get("flags") or []) if f not in REASONS]
    S.update_scan_attrs(root, scan_id, quality=dict(sig, fingerprint=key), flags=reasons + old)
    return reasons


def quality_task(root, scan_id, th, reference=None):
    """The QC of one scan where its registration ran (a build's per-scan ``quality``
    task, on the cluster): recomputed and stored when its fingerprint (read from the
    scan's groups) differs from the stored one. Returns ``done`` (computed),
    ``skipped`` (up to date) or ``blocked`` (no committed cleanup)."""
    if S.stage_fingerprint(root, scan_id, "cleanup") is None:
        return "blocked"
    key = quality_fingerprint(root, scan_id, th)
    if (S.scan_attrs(root, scan_id).get("quality") or {}).get("fingerprint") == key:
        return "skipped"
    return "blocked" if store_quality(root, scan_id, th, key, reference) is None else "done"


def apply_quality_flags(root, catalog, scan_ids, force=False, workers=None, index=None,
                        reference=None):
    """Compute the QC signals of each scan in ``scan_ids`` and store them.

    Writes ``scans/<id>.attrs['quality']`` (dict of signals, with its fingerprint) and
    ``attrs['flags']``: the QC reason codes of :func:`stages.qc.quality.flag_reasons` replace
    earlier QC codes; flags of others (e.g. the model's outlier flag) are kept. Registered
    scans get every signal; a scan that failed after cleanup gets those of its cleaned scan
    (its status stays ``failed``, the flags explain it); a scan without a committed cleanup
    is skipped. A scan whose stored signals match its stages and the thresholds is not
    recomputed unless ``force``. ``workers``: threads (default: the cores, at most 4).
    ``index``: the :class:`pipeline.store.ScanIndex` the stored signals and stage
    fingerprints are read from (default: :func:`pipeline.store.load_index`); only the
    scans to recompute are read from their groups. ``reference``: the template the
    store was built with (default: :func:`pipeline.reference.store_reference`).
    Returns {scan_id: list of QC reasons} of the scans computed."""
    th = thresholds(catalog)
    index = index if index is not None else S.load_index(root)
    keys = {s: quality_fingerprint(root, s, th, index) for s in scan_ids
            if index.fingerprint(s, "cleanup") is not None}
    ids = [s for s, k in keys.items()
           if force or (index.attrs(s).get("quality") or {}).get("fingerprint") != k]
    ref = (reference if reference is not None else store_reference(root)) if ids else None

    def one(sid):
        return store_quality(root, sid, th, keys[sid], ref)

    n = workers or min(4, os.cpu_count() or 1)
    if n > 1 and len(ids) > 1:
        with ThreadPoolExecutor(n) as ex:
            done = list(ex.map(one, ids))
    else:
        done = [one(s) for s in ids]
    return {s: r for s, r in zip(ids, done) if r is not None}
