"""The report's HTML page (self-contained: PNGs as base64, a sortable table) and its
CSV / Parquet tables; where it goes by default."""
import base64
import html
import json
import math
import os
from importlib.metadata import version
from pathlib import Path

import numpy as np

from stages.errors import MfmError
from stages.quality import REASONS

from .. import store as S
from ..fingerprint import hash_bytes, hash_params
from ..io import read_mesh
from ..modelbuild import load_model, model_info
from ..reference import load_reference
from ._figures import (fig_failures, fig_histograms, fig_landmarks, fig_missing, fig_model,
                       fig_thumbnail)
from ._qc import _committed, outlier_threshold, thresholds
from ._schema import STAGES, STATUSES, validate_table
from ._table import scan_rows

MAX_THUMBNAILS = 30
REPORT_VERSION = "1"    # bump when what the report draws or writes changes
_FP_META = '<meta name="mfm-report-fingerprint" content="{}">'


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
        return f"mfm {version('mfm')}"
    except Exception:
        return "mfm (unknown version)"


def _load_model(root):
    """The store's model, or None when it holds no complete one."""
    try:
        return load_model(root)
    except MfmError:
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
                v, f = read_mesh(path)
        if _committed(root, sid, "landmarks"):
            lm = S.read_stage(root, sid, "landmarks", names=["landmarks"])[0]["landmarks"]
    except Exception:
        pass
    return v, f, lm


def report_fingerprint(root, catalog, df):
    """Hash of everything the report shows: the per-scan table ``df``, the content
    hashes of every scan's stage outputs (the pictures read them), the model's
    fingerprint, the catalog, the code version and :data:`REPORT_VERSION`."""
    stages = {sid: [(S.stage_attrs(root, sid, st) or {}).get("output_hash") for st in STAGES]
              for sid in df.scan_id}
    return hash_params({
        "version": REPORT_VERSION, "table": hash_bytes(df.to_csv(index=False).encode()),
        "stages": stages, "model": (model_info(root) or {}).get("fingerprint"),
        "catalog": json.dumps(dict(catalog), sort_keys=True, default=str),
        "code": _code_version(root)})


def _up_to_date(out, fingerprint):
    """True when ``out`` and its tables exist and ``out`` was written for ``fingerprint``."""
    if not all(p.is_file() for p in report_outputs(out)):
        return False
    with open(out, "rb") as fh:
        head = fh.read(512).decode("utf-8", "replace")
    return _FP_META.format(fingerprint) in head


def write_report(root, catalog, out_path, force=False):
    """Write ``out_path`` (HTML) and the table beside it, as ``out_path`` with the
    suffixes ``.csv`` and ``.parquet`` (:func:`report_outputs`).

    ``root``: the store's root group (or a path/URL, opened read-only); ``catalog``: the
    Catalog (dict) of the build. A report whose :func:`report_fingerprint` (kept in the
    HTML's head) matches is not redrawn unless ``force``. Returns the HTML's Path.
    Raises SchemaError if the per-scan table breaks :data:`SCHEMA`."""
    if not hasattr(root, "attrs"):
        root = S.open_store(root, mode="r")
    catalog = catalog or {}
    th, p_thr = thresholds(catalog), outlier_threshold(catalog)
    ref = load_reference()
    df = validate_table(scan_rows(root, catalog))
    out = Path(out_path)
    key = report_fingerprint(root, catalog, df)
    if not force and _up_to_date(out, key):
        return out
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
{_FP_META.format(key)}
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
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")   # the HTML last, whole or not
    tmp.write_text(doc, encoding="utf-8")
    os.replace(tmp, out)
    return out


def default_report_path(store, folder=None):
    """Where the report of ``store`` goes when the catalog's ``quality.report`` does not
    say: beside a local store, named after it (``data/faces.zarr`` ->
    ``data/faces.report.html``; ``.csv`` / ``.parquet`` beside it); for a URL store
    (``s3://bucket/faces.zarr``, ``memory://x``) a local file named after it in
    ``folder`` (the catalog's folder; default: the current one). Returns a Path."""
    s = str(store).rstrip("/")
    if S.is_url(s):
        name, parent = s.split("://", 1)[1].rsplit("/", 1)[-1], folder or "."
    else:
        s = os.path.abspath(os.path.expanduser(s.removeprefix("file://")))
        name, parent = os.path.basename(s), os.path.dirname(s)
    stem = name[:-len(".zarr")] if name.endswith(".zarr") else name
    return Path(parent) / f"{stem or 'mfm'}.report.html"


def report_path(catalog, store=None):
    """The report's HTML path for a build: the catalog's ``quality.report`` when set,
    else :func:`default_report_path` of ``store`` (default: the catalog's store)."""
    catalog = catalog or {}
    rep = (catalog.get("quality") or {}).get("report")
    if rep:
        return Path(rep)
    store = store if store is not None else catalog.get("store")
    return default_report_path(store, getattr(catalog, "folder", None))


def report_outputs(html_path):
    """The files :func:`write_report` writes for ``html_path``: (HTML, CSV, Parquet)."""
    out = Path(html_path)
    return out, out.with_suffix(".csv"), out.with_suffix(".parquet")
