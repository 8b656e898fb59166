"""The data-quality report of a build (DESIGN.md §2.6) and the QC hook of `mfm build`.

:func:`apply_quality_flags` computes :func:`stages.quality.quality_signals` for each
registered scan and writes ``attrs['quality']`` and ``attrs['flags']`` of
``scans/<id>``. :func:`write_report` gathers one row per scan (status, reasons,
QC signals, the model's χ² outlier p-value, seconds per stage), validates the table
against :data:`SCHEMA`, and writes ``report.html`` (self-contained: PNGs embedded
as base64, a sortable table, no network), ``report.csv`` and ``report.parquet``.
"""
import base64
import html
import io
import json
import math
import os
from pathlib import Path

import numpy as np

from stages.errors import InputError
from stages.quality import REASONS, QualityThresholds, flag_reasons, quality_signals

from . import store as S

STAGES = ("cleanup", "landmarks", "warp", "resample")
STATUSES = ("ok", "flagged", "failed", "pending")
MAX_THUMBNAILS = 30
DEFAULT_OUTLIER_P = 1e-4
QC_VERSION = "2"


class SchemaError(InputError):
    """The per-scan table breaks :data:`SCHEMA` (a column's type or range)."""


# The per-scan table: column -> kind (str/int/float), nullable, range or allowed values.
SCHEMA = {
    "scan_id": dict(kind="str", nullable=False),  # a rejected duplicate id repeats an id
    "status": dict(kind="str", nullable=False, allowed=STATUSES),
    "last_stage": dict(kind="str", nullable=True, allowed=STAGES),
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
    **{f"seconds_{s}": dict(kind="float", nullable=True, min=0) for s in STAGES},
    "seconds_total": dict(kind="float", nullable=False, min=0),
}


def validate_table(df, schema=SCHEMA):
    """Check ``df`` against ``schema`` (columns, kinds, nulls, ranges, allowed values,
    uniqueness, pattern); raises :class:`SchemaError` naming the column and a bad row."""
    import pandas as pd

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


def thresholds(catalog):
    """:class:`QualityThresholds` from the catalog's ``quality:`` section (InputError if bad)."""
    q = {k: v for k, v in ((catalog or {}).get("quality") or {}).items() if k != "report"}
    try:
        return QualityThresholds.from_mapping(q)
    except ValueError as exc:
        raise InputError(f"catalog quality: {exc}")


def outlier_threshold(catalog):
    """The model's χ² p-value threshold (catalog ``model.outlier_p``), for the histogram."""
    m = (catalog or {}).get("model") or {}
    for key in ("outlier_p", "outlier_threshold", "outlier_p_threshold"):
        if isinstance(m.get(key), (int, float)):
            return float(m[key])
    return DEFAULT_OUTLIER_P


def _committed(root, scan_id, stage):
    return S.stage_attrs(root, scan_id, stage) is not None


def scan_quality(root, scan_id, th, reference=None):
    """QC signals of one scan (dict) from its committed stages; None without a cleanup.

    A scan whose registration failed after cleanup gets the signals of its cleaned scan
    (double surface, cleanup removals), which may explain the failure."""
    from .reference import load_reference

    if not _committed(root, scan_id, "cleanup"):
        return None
    ref = reference if reference is not None else load_reference()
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
        from stages.quality import REMOVED_VERTEX_KINDS

        n = len(arrays["vertices"]) + sum(removed.get(k, 0) for k in REMOVED_VERTEX_KINDS
                                          if k != "spikes")
        return int(n - removed.get("nonmanifold_vertices", 0)) or None
    return None


def quality_fingerprint(root, scan_id, th):
    """Hash of what a scan's QC signals depend on: its stage fingerprints and the thresholds."""
    from dataclasses import asdict

    from .fingerprint import hash_params

    fps = {s: S.stage_fingerprint(root, scan_id, s) for s in STAGES}
    return hash_params({"stages": fps, "thresholds": asdict(th), "version": QC_VERSION})


def apply_quality_flags(root, catalog, scan_ids, force=False, workers=None):
    """Compute the QC signals of each scan in ``scan_ids`` and store them.

    Writes ``scans/<id>.attrs['quality']`` (dict of signals, with its fingerprint) and
    ``attrs['flags']``: the QC reason codes of :func:`stages.quality.flag_reasons` replace
    earlier QC codes; flags of others (e.g. the model's outlier flag) are kept. Registered
    scans get every signal; a scan that failed after cleanup gets those of its cleaned scan
    (its status stays ``failed``, the flags explain it); a scan without a committed cleanup
    is skipped. A scan whose stored signals match its stages and the thresholds is not
    recomputed unless ``force``. ``workers``: threads (default: the cores, at most 4).
    Returns {scan_id: list of QC reasons} of the scans computed."""
    from concurrent.futures import ThreadPoolExecutor

    from .reference import load_reference

    th, ref = thresholds(catalog), load_reference()

    def one(sid):
        a = S.scan_attrs(root, sid)
        if S.stage_fingerprint(root, sid, "cleanup") is None:
            return None
        key = quality_fingerprint(root, sid, th)
        if not force and (a.get("quality") or {}).get("fingerprint") == key:
            return None
        sig = scan_quality(root, sid, th, ref)
        reasons = flag_reasons(sig, th)
        old = [f for f in (a.get("flags") or []) if f not in REASONS]
        S.update_scan_attrs(root, sid, quality=dict(sig, fingerprint=key), flags=reasons + old)
        return reasons

    ids = list(scan_ids)
    n = workers or min(4, os.cpu_count() or 1)
    if n > 1 and len(ids) > 1:
        with ThreadPoolExecutor(n) as ex:
            done = list(ex.map(one, ids))
    else:
        done = [one(s) for s in ids]
    return {s: r for s, r in zip(ids, done) if r is not None}


# ----------------------------------------------------------------------------- table
def _num(v, lo=None):
    if v is None or isinstance(v, bool) or not isinstance(v, (int, float)):
        return np.nan
    v = float(v)
    if not math.isfinite(v) or (lo is not None and v < lo):
        return np.nan
    return v


def scan_rows(root, catalog=None):
    """The per-scan table (pandas.DataFrame, columns of :data:`SCHEMA`), one row per scan:
    the rows of :func:`pipeline.status.scan_table` joined with the QC signals and the
    model's outlier score stored in each scan's attrs. A scan that failed after cleanup
    and has no up-to-date stored signals gets them computed here (not stored)."""
    import pandas as pd

    from .status import scan_table

    th = thresholds(catalog)
    base = scan_table(root, catalog if catalog and "database" in catalog else None)
    rows = []
    for _, b in base.iterrows():
        a = S.scan_attrs(root, b["scan_id"]) if b["status"] != "failed" or b["last_stage"] else {}
        flags = b["flags"] if isinstance(b["flags"], str) else ""
        if (b["status"] == "failed" and b["last_stage"] and
                (a.get("quality") or {}).get("fingerprint") != quality_fingerprint(
                    root, b["scan_id"], th)):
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
        for st in STAGES:
            row[f"seconds_{st}"] = _num(b.get(f"seconds_{st}"), 0)
        row["seconds_total"] = float(np.nansum([row[f"seconds_{st}"] for st in STAGES]))
        rows.append(row)
    df = pd.DataFrame(rows, columns=list(SCHEMA))
    for col, rule in SCHEMA.items():
        df[col] = df[col].astype(object if rule["kind"] == "str" else float)
    df["reasons"] = df["reasons"].fillna("")
    return df


# ----------------------------------------------------------------------------- figures
def _png(fig, dpi=90):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def _figure(w, h):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h))


def _shade(vertices, faces, view=(0.0, 0.0, 1.0), light=(0.3, 0.4, 1.0)):
    """(F,) Lambert shading in [0.25, 1] of triangles seen along +``view``."""
    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if np.median(n @ np.asarray(view)) < 0:
        n = -n
    light = np.asarray(light, float) / np.linalg.norm(light)
    return 0.25 + 0.75 * np.clip(np.abs(n @ light), 0, 1)


def draw_mesh(ax, vertices, faces, values=None, cmap="viridis", vmin=None, vmax=None,
              base=(0.82, 0.82, 0.82)):
    """Draw a mesh seen along -z (x right, y up): painter-sorted shaded triangles,
    coloured by per-vertex ``values`` when given. Returns a ScalarMappable or None."""
    import matplotlib as mpl
    from matplotlib.collections import PolyCollection

    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    f = f[np.isfinite(v[f]).all(axis=(1, 2))]
    shade = _shade(v, f)
    sm = None
    if values is not None:
        val = np.asarray(values, float)[f].mean(1)
        norm = mpl.colors.Normalize(vmin=np.nanmin(val) if vmin is None else vmin,
                                    vmax=np.nanmax(val) if vmax is None else vmax)
        cm = mpl.colormaps[cmap]
        rgb = cm(norm(val))[:, :3]
        sm = mpl.cm.ScalarMappable(norm=norm, cmap=cm)
    else:
        rgb = np.tile(base, (len(f), 1))
    rgb = np.clip(rgb * shade[:, None], 0, 1)
    order = np.argsort(v[f][:, :, 2].mean(1))
    pc = PolyCollection(v[f][order][:, :, :2], facecolors=rgb[order], edgecolors="none",
                        antialiased=False)
    ax.add_collection(pc)
    ok = np.isfinite(v).all(1)
    ax.set_xlim(v[ok, 0].min(), v[ok, 0].max())
    ax.set_ylim(v[ok, 1].min(), v[ok, 1].max())
    ax.set_aspect("equal")
    ax.axis("off")
    return sm


def fig_histograms(df, th, p_threshold):
    """Histograms of coverage, landmark residual and outlier p-value, thresholds drawn."""
    fig = _figure(13, 3.2)
    axes = fig.subplots(1, 3)
    fig.subplots_adjust(wspace=0.3)
    spec = [("supported", f"coverage (hits ≤ {th.coverage_distance:g} mm; all valid: dashed)",
             [th.min_coverage], False),
            ("landmark_median", "landmark residual, mm (median; worst: dashed)",
             [th.max_landmark_median], False),
            ("outlier_p", "model outlier p-value (χ², log10)", [p_threshold], True)]
    for ax, (col, title, lines, logp) in zip(axes, spec):
        x = df[col].dropna().to_numpy(float)
        if logp:
            x = np.log10(np.maximum(x, 1e-300))
            lines = [math.log10(v) for v in lines]
        if len(x):
            ax.hist(x, bins=min(30, max(5, len(x) // 2)), color="#4c78a8")
        else:
            ax.text(0.5, 0.5, "no values", ha="center", transform=ax.transAxes)
        if col == "supported":
            w = df["coverage"].dropna().to_numpy(float)
            if len(w):
                ax.hist(w, bins=min(30, max(5, len(w) // 2)), histtype="step", color="#54a24b",
                        ls="--")
        if col == "landmark_median":
            w = df["landmark_worst"].dropna().to_numpy(float)
            if len(w):
                ax.hist(w, bins=min(30, max(5, len(w) // 2)), histtype="step", color="#f58518",
                        ls="--")
            top = max([th.max_landmark_median] + ([w.max()] if len(w) else []) +
                      ([x.max()] if len(x) else [])) * 1.15
            if th.max_landmark_worst <= top:
                ax.axvline(th.max_landmark_worst, color="#f58518", ls=":", lw=1.5)
            else:
                ax.text(0.02, 0.6, f"worst bound {th.max_landmark_worst:g} mm →", ha="left",
                        va="top", fontsize=7, color="#f58518", transform=ax.transAxes)
            ax.set_xlim(0, top)
        for v in lines:
            ax.axvline(v, color="#e45756", lw=2)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("scans")
    return _png(fig)


def fig_missing(reference, valid_rate):
    """The reference coloured by the fraction of registered scans missing each vertex."""
    fig = _figure(4.5, 5)
    ax = fig.subplots()
    sm = draw_mesh(ax, reference.vertices, reference.faces, 1.0 - valid_rate, cmap="magma_r",
                   vmin=0.0, vmax=1.0)
    fig.colorbar(sm, ax=ax, shrink=0.7, label="fraction of scans missing the vertex")
    ax.set_title("where the scans are missing data", fontsize=9)
    return _png(fig)


def fig_landmarks(reference, residuals):
    """Median residual of each landmark over scans, drawn on the reference."""
    fig = _figure(4.5, 5)
    ax = fig.subplots()
    draw_mesh(ax, reference.vertices, reference.faces)
    p = reference.landmark_points
    med = np.nanmedian(residuals, axis=0)
    sc = ax.scatter(p[:, 0], p[:, 1], c=med, cmap="plasma", s=28, edgecolors="k",
                    linewidths=0.4, zorder=3)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="median landmark residual, mm")
    ax.set_title("per-landmark residual (median over scans)", fontsize=9)
    return _png(fig)


def fig_failures(df):
    """Failure reasons by stage (and QC flag reasons), as horizontal bars."""
    from collections import Counter

    c = Counter()
    for _, r in df.iterrows():
        parts = [p for p in r.reasons.split("; ") if p]
        if r.status == "failed":          # "stage: reason" first, then QC flags that explain it
            c[f"failed · {parts[0]}"] += 1
            for p in parts[1:]:
                c[f"failed, QC says · {p.split(':')[0]}"] += 1
        elif r.status == "flagged":
            for p in parts:
                c[f"flagged · {p.split(':')[0]}"] += 1
    fig = _figure(7, 0.6 + 0.35 * max(len(c), 1))
    ax = fig.subplots()
    if c:
        labels, counts = zip(*sorted(c.items()))
        colors = ["#e45756" if k.startswith("failed ·") else "#b279a2" if k.startswith("failed,")
                  else "#f2a93b" for k in labels]
        ax.barh(range(len(labels)), counts, color=colors)
        ax.set_yticks(range(len(labels)), labels, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("scans")
    else:
        ax.text(0.5, 0.5, "no failed or flagged scans", ha="center", va="center",
                transform=ax.transAxes)
        ax.axis("off")
    ax.set_title("failure (stage: reason) and flag reasons", fontsize=9)
    return _png(fig)


def fig_model(model, n_show=1):
    """Mean face and ±3σ of the first component(s) of each region, coloured by the
    displacement from the mean (mm)."""
    from stages.pca import reconstruct

    K, c = model.n_regions, model.n_components
    W0 = np.zeros((c, K))
    mean = reconstruct(model, W0)
    rows = []
    for k in range(K):
        for j in range(min(n_show, c)):
            sd = float(np.sqrt(max(model.variances[k][j], 0.0)))
            faces = []
            for sgn in (-3, 3):
                W = W0.copy()
                W[j, k] = sgn * sd
                faces.append(reconstruct(model, W))
            rows.append((f"{model.region_names[k]} · PC{j + 1}", faces))
    vmax = max([np.linalg.norm(f - mean, axis=1).max() for _, fs in rows for f in fs] + [1e-9])
    fig = _figure(2.2 * 3, 2.5 * len(rows))
    axes = np.atleast_2d(fig.subplots(len(rows), 3))
    for i, (name, (lo, hi)) in enumerate(rows):
        for ax, face, lab in zip(axes[i], (lo, mean, hi), ("−3σ", "mean", "+3σ")):
            vals = None if face is mean else np.linalg.norm(face - mean, axis=1)
            sm = draw_mesh(ax, face, model.faces, vals, cmap="viridis", vmin=0, vmax=vmax)
            ax.set_title(f"{name} {lab}" if face is not mean else "mean", fontsize=8)
    if sm is not None:
        fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.4, label="displacement from mean, mm")
    return _png(fig, dpi=70)


def _frontal(vertices, faces, landmarks, reference):
    """Rotate a scan (and its landmarks) so that it is seen frontally: by the rotation
    of the reference landmarks onto the scan's when landmarks exist, else by PCA
    (height = largest spread, depth = smallest, facing the viewer)."""
    from scipy.spatial.transform import Rotation

    v = np.asarray(vertices, float)
    if landmarks is not None and np.isfinite(landmarks).all():
        p = reference.landmark_points
        q = np.asarray(landmarks, float)
        R, _ = Rotation.align_vectors(p - p.mean(0), q - q.mean(0))
        c = q.mean(0)
        return R.apply(v - c), R.apply(q - c)
    c = v.mean(0)
    _, _, vt = np.linalg.svd(v[:: max(1, len(v) // 5000)] - c, full_matrices=False)
    out = ((v - c) @ vt.T)[:, [1, 0, 2]]
    f = np.asarray(faces, np.int64)
    n = np.cross(out[f[:, 1]] - out[f[:, 0]], out[f[:, 2]] - out[f[:, 0]])
    if np.sum(n[:, 2]) < 0:  # look at the side the surface faces (winding assumed outward)
        out[:, 2] *= -1
        out[:, 0] *= -1
    return out, None


def fig_thumbnail(vertices, faces, landmarks, reference, title, note=None):
    """A small render of a scan with its landmarks (red); points only when it has no
    faces; the ``note`` (e.g. the failure message) when there is nothing to draw."""
    import textwrap

    fig = _figure(2.6, 2.9)
    ax = fig.subplots()
    if vertices is None or len(vertices) == 0:
        ax.text(0.5, 0.5, textwrap.fill(note or "no mesh", 28), ha="center", va="center",
                fontsize=7, transform=ax.transAxes)
        ax.axis("off")
    elif faces is None or len(faces) == 0:
        v = np.asarray(vertices, float)
        v = v[:: max(1, len(v) // 20000)]
        c = v.mean(0)
        _, _, vt = np.linalg.svd(v - c, full_matrices=False)
        p = (v - c) @ vt.T
        ax.scatter(p[:, 1], p[:, 0], s=0.3, c=p[:, 2], cmap="gray")
        ax.set_aspect("equal")
        ax.axis("off")
    else:
        f = np.asarray(faces)
        if len(f) > 60000:
            f = f[np.random.default_rng(0).choice(len(f), 60000, replace=False)]
        v, lm = _frontal(vertices, f, landmarks, reference)
        draw_mesh(ax, v, f)
        if lm is not None:
            ax.scatter(lm[:, 0], lm[:, 1], s=5, c="#d62728", zorder=3)
    ax.set_title("\n".join(textwrap.fill(t, 40) for t in title.split("\n")), fontsize=7)
    return _png(fig, dpi=72)


# ----------------------------------------------------------------------------- html
_JS = """
function sortTable(th){const t=th.closest('table'),i=[...th.parentNode.children].indexOf(th),
b=t.tBodies[0],asc=th.dataset.asc!=='1';[...t.tHead.rows[0].cells].forEach(c=>c.dataset.asc='');
th.dataset.asc=asc?'1':'0';const key=r=>{const s=r.cells[i].dataset.v??r.cells[i].textContent;
const x=parseFloat(s);return isNaN(x)?s.toLowerCase():x};[...b.rows].sort((a,c)=>{const x=key(a),
y=key(c);const n=(typeof x==='number')&&(typeof y==='number');return (n?x-y:String(x).
localeCompare(String(y)))*(asc?1:-1)}).forEach(r=>b.appendChild(r));}
"""

_CSS = """
body{font-family:system-ui,Arial,sans-serif;margin:24px;color:#222}
table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px}
th{background:#eee;cursor:pointer;position:sticky;top:0}
tr.failed td{background:#fde2e1}td.msg{min-width:24em}tr.flagged td{background:#fff3d6}
.figs img{max-width:100%;margin:6px}.thumbs img{margin:4px;border:1px solid #ddd}
pre{background:#f6f6f6;padding:8px;font-size:11px;max-height:300px;overflow:auto}
"""


def _img(png, alt):
    return (f'<img alt="{html.escape(alt)}" src="data:image/png;base64,'
            f'{base64.b64encode(png).decode()}">')


def _fmt(v, col):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "", ""
    if isinstance(v, float):
        if col == "outlier_p":
            return f"{v:.2e}", repr(v)
        if col == "worst_landmark":
            return str(int(v)), str(int(v))
        return f"{v:.3g}", repr(v)
    return html.escape(str(v)), html.escape(str(v))


def _cell(v, col):
    text, key = _fmt(v, col)
    if col == "message" and len(text) > 60:  # the full message on hover
        return f'<td class="msg" data-v="{key}" title="{text}">{text[:57]}…</td>'
    return f'<td data-v="{key}">{text}</td>'


def _table_html(df):
    head = "".join(f'<th onclick="sortTable(this)">{html.escape(c)}</th>' for c in df.columns)
    body = []
    for _, r in df.iterrows():
        cells = "".join(_cell(r[c], c) for c in df.columns)
        body.append(f'<tr class="{r.status}">{cells}</tr>')
    return (f'<table id="scans"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}'
            "</tbody></table>")


def _code_version(root):
    v = root.attrs.get("code_version")
    if v:
        return str(v)
    try:
        from importlib.metadata import version

        return f"mfm {version('mfm')}"
    except Exception:
        return "mfm (unknown version)"


def _load_model(root):
    try:
        from .modelbuild import load_model
    except ImportError:
        return None
    try:
        return load_model(root)
    except Exception:
        return None


def _scan_mesh(root, sid):
    """(vertices, faces, landmarks) of a scan for its thumbnail (None where absent)."""
    v = f = lm = None
    try:
        if _committed(root, sid, "cleanup"):
            a, _ = S.read_stage(root, sid, "cleanup", names=["vertices", "faces"])
            v, f = a["vertices"], a["faces"]
        else:
            src = S.scan_attrs(root, sid).get("source")
            path = src.get("path") if isinstance(src, dict) else src
            if isinstance(path, str) and os.path.isfile(path):
                from .io import read_mesh

                v, f = read_mesh(path)
        if _committed(root, sid, "landmarks"):
            lm = S.read_stage(root, sid, "landmarks", names=["landmarks"])[0]["landmarks"]
    except Exception:
        pass
    return v, f, lm


def write_report(root, catalog, out_path):
    """Write ``out_path`` (HTML) and ``report.csv`` / ``report.parquet`` beside it.

    ``root``: the store's root group (or a path/URL, opened read-only); ``catalog``: the
    Catalog (dict) of the build. Returns the HTML's Path. Raises SchemaError if the
    per-scan table breaks :data:`SCHEMA`."""
    from .reference import load_reference

    if not hasattr(root, "attrs"):
        root = S.open_store(root, mode="r")
    catalog = catalog or {}
    th, p_thr = thresholds(catalog), outlier_threshold(catalog)
    ref = load_reference()
    df = validate_table(scan_rows(root, catalog))
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(out.with_suffix(".csv"), index=False)
    df.to_parquet(out.with_suffix(".parquet"), index=False)

    registered = df.scan_id[df.status.isin(["ok", "flagged"])].tolist()
    valid_sum, lm_res = np.zeros(ref.n_vertices), []
    for sid in registered:
        valid_sum += S.read_stage(root, sid, "resample", names=["valid"])[0]["valid"]
        if _committed(root, sid, "landmarks"):
            r = S.read_stage(root, sid, "landmarks", names=["residual"])[0]["residual"]
            if r.shape == (len(ref.landmarks),):
                lm_res.append(r)
    figs = [("histograms", fig_histograms(df, th, p_thr))]
    if registered:
        figs.append(("missing", fig_missing(ref, valid_sum / len(registered))))
    if lm_res:
        figs.append(("landmarks", fig_landmarks(ref, np.stack(lm_res))))
    figs.append(("failures", fig_failures(df)))
    model = _load_model(root)
    model_html = ("<p>No model in this store (it is built by <code>mfm build</code> once "
                  "enough scans are registered).</p>")
    if model is not None:
        model_html = (f"<p>Built from {model.n_train} faces, {model.n_regions} regions × "
                      f"{model.n_components} components.</p>" + _img(fig_model(model), "model"))

    bad = df[df.status.isin(["failed", "flagged"])]
    thumbs = []
    for _, r in bad.head(MAX_THUMBNAILS).iterrows():
        v, f, lm = _scan_mesh(root, r.scan_id)
        note = r.message if isinstance(r.message, str) else None
        thumbs.append(_img(fig_thumbnail(v, f, lm, ref, f"{r.scan_id}\n{r.status}: {r.reasons}",
                                         note), f"thumbnail {r.scan_id}"))
    more = (f"<p>… and {len(bad) - MAX_THUMBNAILS} more (see the table).</p>"
            if len(bad) > MAX_THUMBNAILS else "")

    counts = {s: int((df.status == s).sum()) for s in STATUSES}
    times = {s: float(np.nansum(df[f"seconds_{s}"])) for s in STAGES}
    stage_rows = "".join(f"<tr><td>{s}</td><td>{times[s]:.1f}</td><td>"
                         f"{np.nanmedian(df[f'seconds_{s}']) if df[f'seconds_{s}'].notna().any() else float('nan'):.2f}"
                         f"</td></tr>" for s in STAGES)
    params = {k: v for k, v in dict(catalog).items()}
    params["quality (effective)"] = {k: getattr(th, k) for k in th.__dataclass_fields__}
    reasons_doc = "".join(f"<li><b>{k}</b>: {html.escape(v)}</li>" for k, v in REASONS.items())
    doc = f"""<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">
<title>mfm data-quality report</title><style>{_CSS}</style><script>{_JS}</script></head><body>
<h1>mfm data-quality report</h1>
<h2>Summary</h2>
<p id="counts"><b>{len(df)}</b> scans: <b>{counts['ok']}</b> ok, <b>{counts['flagged']}</b> flagged,
<b>{counts['failed']}</b> failed, <b>{counts['pending']}</b> pending.
Total stage time {sum(times.values()):.1f} s. Code: {html.escape(_code_version(root))}.</p>
<table><thead><tr><th>stage</th><th>total s</th><th>median s per scan</th></tr></thead>
<tbody>{stage_rows}</tbody></table>
<h3>Flag rules</h3><ul>{reasons_doc}</ul>
<details><summary>Catalog parameters</summary><pre>{html.escape(json.dumps(params, indent=1, default=str))}</pre></details>
<h2>Pictures</h2><div class="figs">{''.join(_img(p, n) for n, p in figs)}</div>
<h2>Model</h2>{model_html}
<h2>Failed and flagged scans</h2><div class="thumbs">{''.join(thumbs) or '<p>none</p>'}</div>{more}
<h2>Scans</h2><p>Click a column header to sort.</p>
<div style="overflow-x:auto">{_table_html(df)}</div>
</body></html>"""
    out.write_text(doc, encoding="utf-8")
    return out
