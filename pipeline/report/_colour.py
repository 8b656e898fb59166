"""The report's colour (issue 27 item 5): each registered scan's colour signals and
colour flags (``stages.qc.colour``), read from its ``colour`` stage; the colour model's
outlier scores; what the coloured thumbnails draw.

The colour flags are the report's: they are not written to ``attrs['flags']`` (a flag
there would leave the scan out of the shape model), they are a column and a section of
the report. The per-scan signals are stored in ``attrs['colour_quality']`` by the build's
step after the colour model (:func:`apply_colour_quality`), so the report reads the
index, not every scan's arrays; a scan without up-to-date stored signals is read here
(concurrently, one scan's arrays at a time: nothing of size N × V is held).
"""
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from stages.model import colour as MC
from stages.model.model_quality import outlier_scores
from stages.qc.colour import colour_flags, colour_signals, colour_whitened

from .. import store as S
from ..fingerprint import hash_params
from ..modelbuild._colour import colour_model_info, load_colour_model, stored_srgb

STAGE = "colour"
COLOUR_QC_VERSION = "1"   # bump when the stored colour signals change
COLUMNS = ("colour_source", "colour_coverage", "colour_L", "colour_a", "colour_b",
           "colour_chroma", "colour_srgb", "colour_z", "colour_chi2", "colour_p",
           "colour_flags")


def load_colour(root):
    """(colour model, space, its attrs) of the store, or None without a committed one."""
    try:
        got = load_colour_model(root)
    except Exception:           # a half-written or foreign colour_model/ group
        return None
    if got is None:
        return None
    return got[0], got[1], colour_model_info(root) or {}


def scan_colour(root, scan_id):
    """(source, sRGB (V, 3) in [0, 1], coloured (V,) bool, valid (V,) bool) of one scan's
    committed colour stage and its resample, or None without them."""
    try:
        a, at = S.read_stage(root, scan_id, STAGE, names=["colour", "valid"])
        valid = S.read_stage(root, scan_id, "resample", names=["valid"])[0]["valid"]
    except Exception:
        return None
    return (at.get("source"), stored_srgb(a["colour"]), np.asarray(a["valid"], bool),
            np.asarray(valid, bool))


def _hex(srgb):
    if srgb is None or not np.isfinite(srgb).all():
        return None
    return "#" + "".join(f"{int(round(float(c) * 255)):02x}" for c in np.clip(srgb, 0, 1))


def colour_key(index, scan_id, model_fp):
    """The fingerprint of a scan's stored colour signals: its colour stage's, the colour
    model's (``model_fp``, None without one) and :data:`COLOUR_QC_VERSION`; None without a
    committed colour stage."""
    fp = index.fingerprint(scan_id, STAGE)
    if fp is None:
        return None
    return hash_params({"colour": fp, "model": model_fp, "version": COLOUR_QC_VERSION})


def scan_colour_entry(root, scan_id, cm=None):
    """One scan's colour signals (:func:`stages.qc.colour.colour_signals`, plus
    ``source`` and ``z``: its whitened colour parameters under the colour model ``cm``
    (:func:`load_colour`), a list, or None) from its colour stage; None without one."""
    got = scan_colour(root, scan_id)
    if got is None:
        return None
    src, srgb, coloured, valid = got
    sig = colour_signals(srgb, coloured, valid)
    z = None
    if cm is not None and sig["n_coloured"] > 0 and len(srgb) == cm[0].n_vertices:
        beta = float((cm[2].get("params") or {}).get("beta", 1.0))
        z = [float(f"{x:.6g}") for x in
             colour_whitened(cm[0], MC.to_space(srgb, cm[1]), coloured & valid, beta)]
    return dict(sig, source=src if isinstance(src, str) else None, z=z)


def _model_fp(cm):
    return cm[2].get("fingerprint") if cm is not None else None


def apply_colour_quality(root, scan_ids, index=None, threads=4):
    """Store the colour signals of ``scan_ids`` (those with a committed colour stage whose
    stored ``attrs['colour_quality']`` does not match :func:`colour_key`): the build's
    step after the colour model, so that the report reads them from the index instead of
    every scan's arrays. Writes only ``colour_quality`` (never ``flags``: the colour flags
    are decided over the database by the report). Returns the number stored."""
    index = index if index is not None else S.load_index(root)
    cm = load_colour(root)
    keys = {s: colour_key(index, s, _model_fp(cm)) for s in scan_ids}
    todo = [s for s, k in keys.items() if k is not None and
            (index.attrs(s).get("colour_quality") or {}).get("fingerprint") != k]

    def one(sid):
        e = scan_colour_entry(root, sid, cm)
        if e is not None:
            S.update_scan_attrs(root, sid, colour_quality=dict(e, fingerprint=keys[sid]))
        return e is not None

    with ThreadPoolExecutor(max(1, min(threads, len(todo) or 1))) as ex:
        return sum(ex.map(one, todo))


def colour_table(root, index, scan_ids, th, threads=16):
    """{scan_id: {column of :data:`COLUMNS`: value}} of the registered ``scan_ids`` with a
    committed colour stage (a scan without one is absent: its columns stay blank).

    Each scan's signals come from its stored ``attrs['colour_quality']`` when it matches
    :func:`colour_key` (:func:`apply_colour_quality`), else from its arrays
    (:func:`scan_colour_entry`, not stored). With a colour model, the χ²-type outlier
    score of the whitened colour parameters (``stages.model.model_quality.outlier_scores``,
    the model's ``scans_used`` its training set); flags:
    :func:`stages.qc.colour.colour_flags` over these scans."""
    ids = [s for s in scan_ids if index.fingerprint(s, STAGE) is not None]
    if not ids:
        return {}
    cm = load_colour(root)
    mfp = _model_fp(cm)
    entries, todo = {}, []
    for sid in ids:
        q = index.attrs(sid).get("colour_quality") or {}
        if q.get("fingerprint") is not None and q.get("fingerprint") == colour_key(index, sid, mfp):
            entries[sid] = q
        else:
            todo.append(sid)
    if todo:
        with ThreadPoolExecutor(max(1, min(threads, len(todo)))) as ex:
            entries.update(zip(todo, ex.map(lambda s: scan_colour_entry(root, s, cm), todo)))
    ids = [s for s in ids if entries.get(s) is not None]
    sigs = [entries[s] for s in ids]
    p, chi = np.full(len(ids), np.nan), np.full(len(ids), np.nan)
    scored = [i for i, e in enumerate(sigs) if e.get("z") is not None]
    if scored:
        used = set(cm[2].get("scans_used") or [])
        Z = np.array([sigs[i]["z"] for i in scored], np.float64)
        d2, pv, _ = outlier_scores(Z, np.array([ids[i] in used for i in scored]))
        chi[scored], p[scored] = d2, pv
    reasons, zmax = colour_flags(sigs, th, p)
    out = {}
    for i, (sid, e) in enumerate(zip(ids, sigs)):
        num = lambda k: float(e[k]) if isinstance(e.get(k), (int, float)) else np.nan  # noqa: E731
        out[sid] = dict(
            colour_source=e.get("source"), colour_coverage=num("colour_coverage"),
            colour_L=num("colour_L"), colour_a=num("colour_a"), colour_b=num("colour_b"),
            colour_chroma=num("colour_chroma"),
            colour_srgb=_hex(np.asarray(e.get("colour_srgb") or [np.nan] * 3, float))
            if (e.get("n_coloured") or 0) > 0 else None,
            colour_z=float(zmax[i]), colour_chi2=float(chi[i]), colour_p=float(p[i]),
            colour_flags="; ".join(reasons[i]) or None)
    return out


def thumbnail_colour(root, scan_id):
    """(registered (V, 3) mm in the scan's frame, sRGB (V, 3) with NaN rows where
    uncoloured) of a scan with a coloured colour stage, or None (drawn as before)."""
    got = scan_colour(root, scan_id)
    if got is None or not got[2].any():
        return None
    try:
        reg = S.read_stage(root, scan_id, "resample", names=["registered"])[0]["registered"]
    except Exception:
        return None
    _, srgb, coloured, valid = got
    return np.asarray(reg, np.float64), np.where((coloured & valid)[:, None], srgb, np.nan)
