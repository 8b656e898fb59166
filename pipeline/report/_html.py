"""The report's HTML page (self-contained: PNGs as base64, a sortable table) and its
CSV / Parquet tables; where it goes by default."""
import base64
import html
import json
import math
import os
from concurrent.futures import ThreadPoolExecutor
from importlib.metadata import version
from pathlib import Path

import numpy as np

from stages.errors import MfmError
from stages.qc.quality import REASONS

from .. import store as S
from ..catalog import find_scans
from ..fingerprint import hash_params
from ..io import read_mesh
from ..modelbuild import load_model, model_info
from ..reference import store_reference
from stages.qc.colour import COLOUR_REASONS

from ..modelbuild._colour import colour_model_info
from ._colour import load_colour, thumbnail_colour
from ._figures import (fig_colour_model, fig_colour_scans, fig_colour_scatter, fig_failures,
                       fig_histograms, fig_landmarks, fig_missing, fig_model, fig_thumbnail)
from ._qc import _committed, outlier_threshold, thresholds
from ._schema import STATUSES, validate_table
from ._table import scan_rows

MAX_THUMBNAILS = 30     # at most this many thumbnails (failed and flagged scans)
MAX_FIGURE_SCANS = 2000  # the missing-data and landmark pictures read at most this many scans
MAX_COLOUR_SAMPLE = 8    # the colour section draws at most this many scans in their colours
REPORT_VERSION = "5"    # bump when what the report draws or writes changes
_FP_META = '<meta name="mfm-report-fingerprint" content="{}">'


# The per-scan table: the rows are JSON in the page (one array per row), the table shows
# one page of them, sorted and filtered in the browser (plain JS, no network). The state
# (sort, filter, page) can be given in the URL's fragment: report.html#sort=-coverage&
# status=failed&q=face1&page=2&size=50 (what the Chromium test uses).
_JS = r"""
const S={sort:null,asc:true,q:'',status:'',page:1,size:100};let D,V;
function num(x){return typeof x==='number'}
function cmp(a,b){const x=a[S.sort],y=b[S.sort];if(x===null&&y===null)return 0;
if(x===null)return 1;if(y===null)return -1;const r=(num(x)&&num(y))?x-y:String(x).localeCompare(String(y));
return S.asc?r:-r}
function view(){const q=S.q.toLowerCase(),c=D.columns,text=[c.indexOf('scan_id'),
c.indexOf('status'),c.indexOf('reasons'),c.indexOf('message'),c.indexOf('failed_stage'),
c.indexOf('colour_flags')].filter(i=>i>=0);
let v=D.rows.filter(r=>(!S.status||r[1]===S.status)&&(!q||text.some(i=>r[i]!==null&&
String(r[i]).toLowerCase().includes(q))));if(S.sort!==null)v=v.slice().sort(cmp);return v}
function fmt(x,col){if(x===null)return '';if(!num(x))return x;if(col==='outlier_p')return x.toExponential(2);
if(col==='worst_landmark')return String(Math.round(x));if(col==='colour_p')return x.toExponential(2);return String(Number(x.toPrecision(3)))}
function cell(x,col){const td=document.createElement('td'),t=fmt(x,col);td.dataset.v=x===null?'':x;
if(col==='message'&&t.length>60){td.className='msg';td.title=t;td.textContent=t.slice(0,57)+'\u2026'}
else if(col==='colour_srgb'&&x!==null){const w=document.createElement('span');w.className='sw';
w.style.background=x;td.append(w,t)}else td.textContent=t;return td}
function render(){V=view();const n=V.length,pages=Math.max(1,Math.ceil(n/S.size));
S.page=Math.min(Math.max(1,S.page),pages);const lo=(S.page-1)*S.size,hi=Math.min(n,lo+S.size);
const tb=document.querySelector('#scans tbody'),f=document.createDocumentFragment();
const cf=D.columns.indexOf('colour_flags');
for(let k=lo;k<hi;k++){const r=V[k],tr=document.createElement('tr');tr.className=r[1];
if(cf>=0&&r[cf]!==null)tr.dataset.colour='flag';
r.forEach((x,i)=>tr.appendChild(cell(x,D.columns[i])));f.appendChild(tr)}
tb.replaceChildren(f);document.getElementById('pageinfo').textContent=
(n?`rows ${lo+1}\u2013${hi} of ${n}`:'no rows')+(n<D.rows.length?` (filtered from ${D.rows.length})`:'')+
`, page ${S.page} of ${pages}`;document.querySelectorAll('#scans th').forEach((th,i)=>
th.dataset.asc=i===S.sort?(S.asc?'1':'0'):'');document.getElementById('q').value=S.q;
document.getElementById('status').value=S.status;document.getElementById('size').value=String(S.size)}
function sortBy(i){if(S.sort===i)S.asc=!S.asc;else{S.sort=i;S.asc=true}S.page=1;render()}
function go(d){S.page+=d;render()}
function fromHash(){const h=new URLSearchParams(location.hash.slice(1));if(h.has('sort')){
const s=h.get('sort'),i=D.columns.indexOf(s.replace(/^-/,''));if(i>=0){S.sort=i;S.asc=!s.startsWith('-')}}
if(h.has('q'))S.q=h.get('q');if(h.has('status'))S.status=h.get('status');
if(h.has('size'))S.size=Math.max(1,parseInt(h.get('size'))||100);
if(h.has('page'))S.page=parseInt(h.get('page'))||1}
document.addEventListener('DOMContentLoaded',()=>{D=JSON.parse(document.getElementById('scan-data').textContent);
const hr=document.querySelector('#scans thead tr');D.columns.forEach((c,i)=>{const th=document.createElement('th');
th.textContent=c;th.onclick=()=>sortBy(i);hr.appendChild(th)});
document.getElementById('q').oninput=e=>{S.q=e.target.value;S.page=1;render()};
document.getElementById('status').onchange=e=>{S.status=e.target.value;S.page=1;render()};
document.getElementById('size').onchange=e=>{S.size=parseInt(e.target.value);S.page=1;render()};
fromHash();render()});
"""

_CSS = """
body{font-family:system-ui,Arial,sans-serif;margin:24px;color:#222}
table{border-collapse:collapse;font-size:12px}td,th{border:1px solid #ccc;padding:3px 6px}
th{background:#eee;cursor:pointer;position:sticky;top:0}th[data-asc="1"]::after{content:" \\25B2"}
th[data-asc="0"]::after{content:" \\25BC"}
tr.failed td{background:#fde2e1}td.msg{min-width:24em}tr.flagged td{background:#fff3d6}
.figs img{max-width:100%;margin:6px}.thumbs img{margin:4px;border:1px solid #ddd}
.controls{margin:8px 0}.controls *{margin-right:8px}
span.sw{display:inline-block;width:14px;height:11px;border:1px solid #888;margin-right:4px;
vertical-align:middle}tr[data-colour] td:first-child{border-left:4px solid #b279a2}
pre{background:#f6f6f6;padding:8px;font-size:11px;max-height:300px;overflow:auto}
"""


def _img(png, alt):
    return (f'<img alt="{html.escape(alt)}" src="data:image/png;base64,'
            f'{base64.b64encode(png).decode()}">')


def _value(v):
    """A table value as JSON: None for a blank, floats to 6 significant digits (the CSV
    and Parquet beside the page keep every digit)."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    if isinstance(v, (float, np.floating)):
        return float(f"{float(v):.6g}")
    if isinstance(v, (np.integer,)):
        return int(v)
    return str(v)


def _table_data(df):
    """The table as JSON text safe inside a <script> element: {columns, rows}; the
    status is each row's second value."""
    cols = list(df.columns)
    assert cols[:2] == ["scan_id", "status"]
    rows = [[_value(v) for v in r] for r in df.itertuples(index=False, name=None)]
    text = json.dumps({"columns": cols, "rows": rows}, separators=(",", ":"),
                      ensure_ascii=False, allow_nan=False)
    return text.replace("</", "<\\/")


def _table_html(df):
    """The per-scan table: its controls, an empty table the script fills one page at a
    time, and the rows as JSON."""
    opts = "".join(f'<option value="{s}">{s}</option>' for s in STATUSES)
    sizes = "".join(f'<option value="{n}">{n} rows</option>' for n in (25, 100, 500, 1000))
    return (f'<div class="controls"><input id="q" type="search" placeholder="filter: id, '
            f'reason, message" size="30"><select id="status"><option value="">every status'
            f'</option>{opts}</select><select id="size">{sizes}</select>'
            '<button id="prev" onclick="go(-1)">&larr; previous</button>'
            '<button id="next" onclick="go(1)">next &rarr;</button>'
            '<span id="pageinfo"></span></div>'
            '<table id="scans"><thead><tr></tr></thead><tbody></tbody></table>'
            f'<script type="application/json" id="scan-data">{_table_data(df)}</script>')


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


def thumbnail(root, scan_id, title, note, reference):
    """PNG bytes of one failed or flagged scan's thumbnail (:func:`fig_thumbnail`, with its
    landmarks): a scan with a colour result is its registered face in its colours
    (uncoloured vertices grey), any other its cleaned scan, else its file. ``root``: the
    store's root group, or its URL (a cluster task opens it: :func:`_thumbnail_task`)."""
    col = None
    try:
        col = thumbnail_colour(root, scan_id)
    except Exception:
        pass
    if col is not None:
        lm = None
        if _committed(root, scan_id, "landmarks"):
            lm = S.read_stage(root, scan_id, "landmarks", names=["landmarks"])[0]["landmarks"]
        return fig_thumbnail(col[0], reference.faces, lm, reference, title, note,
                             vertex_colours=col[1])
    v, f, lm = _scan_mesh(root, scan_id)
    return fig_thumbnail(v, f, lm, reference, title, note)


def _thumbnail_task(url, storage_options, scan_id, title, note, reference):
    """:func:`thumbnail` on a Dask worker: the store opened there (once per process)."""
    return thumbnail(S.open_store_cached(url, "r", storage_options), scan_id, title, note,
                     reference)


def _thumbnails(root, rows, ref, client=None, url=None, storage_options=None):
    """The thumbnails (PNG bytes) of ``rows`` ((scan_id, title, note) tuples): drawn on
    the Dask cluster of ``client`` (one task per scan, the store opened at ``url`` on
    the workers) when given, else here."""
    if client is not None and url is not None and len(rows) > 1:
        ref_ = client.scatter(ref, broadcast=True)
        futures = [client.submit(_thumbnail_task, url, storage_options, sid, title, note, ref_,
                                 pure=False) for sid, title, note in rows]
        return client.gather(futures)
    return [thumbnail(root, sid, title, note, ref) for sid, title, note in rows]


def report_fingerprint(root, catalog, index=None, scans=None):
    """Hash of everything the report is drawn from, computed without tabulating or
    drawing it: every scan's index entry (:meth:`pipeline.store.ScanIndex.content_key`:
    status, failure, flags, QC signals, outlier scores, seconds, and the content hashes
    of the stage outputs the pictures read), the store's ``rejected``, ``scans`` and
    reference hash, the catalog's scans not in the store (``scans``: its
    :func:`pipeline.catalog.find_scans`, read when not given), the model's fingerprint,
    the catalog, the code version and :data:`REPORT_VERSION`. The index defaults to
    :func:`pipeline.store.load_index`."""
    index = index if index is not None else S.load_index(root)
    attrs = root.attrs.asdict()
    pending = None
    if catalog and "database" in catalog and not getattr(catalog, "from_store", False):
        if scans is None:
            scans = find_scans(catalog)
        pending = [[sid, path] for sid, path, problem in scans
                   if problem is None and sid not in index]
    return hash_params({
        "version": REPORT_VERSION, "scans": index.content_key(),
        "rejected": attrs.get("rejected"), "store_scans": attrs.get("scans"),
        "reference": attrs.get("reference_hash"), "pending": pending,
        "model": (model_info(root) or {}).get("fingerprint"),
        "colour_model": (colour_model_info(root) or {}).get("fingerprint"),
        "catalog": json.dumps(dict(catalog), sort_keys=True, default=str),
        "code": _code_version(root)})


def _up_to_date(out, fingerprint):
    """True when ``out`` and its tables exist and ``out`` was written for ``fingerprint``."""
    if not all(p.is_file() for p in report_outputs(out)):
        return False
    with open(out, "rb") as fh:
        head = fh.read(512).decode("utf-8", "replace")
    return _FP_META.format(fingerprint) in head


def _per_scan(root, registered, ref, threads=16):
    """(sum of the registered scans' ``valid`` masks, their landmark residuals): read
    concurrently (an object store answers many requests at once)."""
    def one(sid):
        v = S.read_stage(root, sid, "resample", names=["valid"])[0]["valid"]
        r = None
        if _committed(root, sid, "landmarks"):
            r = S.read_stage(root, sid, "landmarks", names=["residual"])[0]["residual"]
        return v, r

    valid_sum, lm_res = np.zeros(ref.n_vertices), []
    with ThreadPoolExecutor(max(1, min(threads, len(registered)))) as ex:
        for v, r in ex.map(one, registered):
            valid_sum += v
            if r is not None and r.shape == (len(ref.landmarks),):
                lm_res.append(r)
    return valid_sum, lm_res


def write_report(root, catalog, out_path, force=False, index=None, scans=None, client=None,
                 storage_options=None, reference=None):
    """Write ``out_path`` (HTML) and the table beside it, as ``out_path`` with the
    suffixes ``.csv`` and ``.parquet`` (:func:`report_outputs`).

    ``root``: the store's root group (or a path/URL, opened read-only); ``catalog``: the
    Catalog (dict) of the build; ``index``: the store's :class:`pipeline.store.ScanIndex`
    (default: :func:`pipeline.store.load_index`); ``scans``: the catalog's
    :func:`pipeline.catalog.find_scans` when the caller has it. A report whose
    :func:`report_fingerprint` (kept in the HTML's head) matches is not redrawn unless
    ``force``: that check reads only the index and a few attrs (no table, no pandas).
    The missing-data and landmark pictures: at most :data:`MAX_FIGURE_SCANS` registered
    scans (a fixed random subset, said in their titles).
    With colour stages: the colour columns and flags (:func:`pipeline.report.colour_table`),
    a colour section (mean colours, :data:`MAX_COLOUR_SAMPLE` scans in their colours, the
    first :data:`MAX_THUMBNAILS` colour-flagged scans) and, with a colour model, its modes.
    Thumbnails: the first :data:`MAX_THUMBNAILS` failed and flagged scans, drawn on the
    Dask cluster of ``client`` when given (the store opened there at the catalog's
    ``store`` URL, with ``storage_options``), else here.
    ``reference``: the template the store was built with (default:
    :func:`pipeline.reference.store_reference`).
    Returns the HTML's Path. Raises SchemaError if the per-scan table breaks
    :data:`SCHEMA`."""
    if not hasattr(root, "attrs"):
        root = S.open_store(root, mode="r")
    catalog = catalog or {}
    index = index if index is not None else S.load_index(root)
    out = Path(out_path)
    key = report_fingerprint(root, catalog, index, scans)
    if not force and _up_to_date(out, key):
        return out
    th, p_thr = thresholds(catalog), outlier_threshold(catalog)
    df = validate_table(scan_rows(root, catalog, index, scans))
    ref = reference if reference is not None else store_reference(root)
    out.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(out.with_suffix(".csv"), index=False)
    df.to_parquet(out.with_suffix(".parquet"), index=False)

    registered = df.scan_id[df.status.isin(["ok", "flagged"])].tolist()
    # the two pictures of per-scan arrays from a fixed random subset of a large database:
    # a rate over 2,000 scans is within ~1% of the whole one's, and reading 10,000 scans'
    # arrays would be most of the report's time
    drawn, of = registered, ""
    if len(registered) > MAX_FIGURE_SCANS:
        ids = sorted(registered)
        pick = np.random.default_rng(0).choice(len(ids), MAX_FIGURE_SCANS, replace=False)
        drawn = [ids[i] for i in sorted(pick)]
        of = f" ({len(drawn):,} of {len(registered):,} scans, at random)"
    valid_sum, lm_res = _per_scan(root, drawn, ref) if drawn else (None, [])
    figs = [("histograms", fig_histograms(df, th, p_thr))]
    if drawn:
        figs.append(("missing", fig_missing(ref, valid_sum / len(drawn), of)))
    if lm_res:
        figs.append(("landmarks", fig_landmarks(ref, np.stack(lm_res), of)))
    figs.append(("failures", fig_failures(df)))
    model = _load_model(root)
    model_html = ("<p>No model in this store (it is built by <code>mfm build</code> once "
                  "enough scans are registered).</p>")
    if model is not None:
        model_html = (f"<p>Built from {model.n_train} faces, {model.n_regions} regions × "
                      f"{model.n_components} components.</p>" + _img(fig_model(model), "model"))

    colour = load_colour(root)
    if model is not None and colour is not None:
        model_html += (f"<h3>Colour model</h3><p>{colour[2].get('n_used')} coloured faces, "
                       f"{colour[0].n_regions} regions × {colour[0].n_components} components "
                       f"in {html.escape(str(colour[1]))}; each region's first component at "
                       "−3σ, mean, +3σ on the mean shape.</p>" +
                       _img(fig_colour_model(model, colour[0], colour[1]), "colour modes"))

    bad = df[df.status.isin(["failed", "flagged"])]
    rows = [(r.scan_id, f"{r.scan_id}\n{r.status}: {r.reasons}",
             r.message if isinstance(r.message, str) else None)
            for r in bad.head(MAX_THUMBNAILS).itertuples()]
    cbad = df[df.colour_flags.notna() & ~df.scan_id.isin(bad.scan_id.head(MAX_THUMBNAILS))]
    crows = [(r.scan_id, f"{r.scan_id}\ncolour: {r.colour_flags}", None)
             for r in cbad.head(MAX_THUMBNAILS).itertuples()]
    url = catalog.get("store") if client is not None else None
    if isinstance(url, str) and url.startswith("memory://"):
        url = None          # a memory store lives in this process only
    thumbs = _thumbnails(root, rows + crows, ref, client, url, storage_options)
    colour_html = _colour_html(root, df, ref, thumbs[len(rows):], cbad)
    doc = report_html(df, catalog, th, key, figures=figs, model_html=model_html,
                      thumbnails=list(zip(bad.scan_id.head(MAX_THUMBNAILS), thumbs)),
                      code=_code_version(root), colour_html=colour_html)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")   # the HTML last, whole or not
    tmp.write_text(doc, encoding="utf-8")
    os.replace(tmp, out)
    return out


def _colour_sample(df):
    """Up to :data:`MAX_COLOUR_SAMPLE` coloured registered scans to draw in their colours:
    the darkest, the median and the lightest mean L*, then evenly between (by id)."""
    d = df[df.colour_L.notna() & df.colour_flags.isna()].sort_values(["colour_L", "scan_id"])
    if len(d) <= MAX_COLOUR_SAMPLE:
        return d
    return d.iloc[np.unique(np.linspace(0, len(d) - 1, MAX_COLOUR_SAMPLE).round().astype(int))]


def _colour_html(root, df, ref, flagged_thumbs, flagged):
    """The report's colour section: how many scans have colour, their coverage, the mean
    colours, a sample of scans drawn in their colours, the colour-flagged scans (their
    thumbnails: ``flagged_thumbs``, PNG bytes of the rows of ``flagged``); '' when no
    scan has a colour stage."""
    if not df.colour_source.notna().any():
        return ""
    src = df.colour_source.dropna().value_counts()
    cov = df.colour_coverage[df.colour_L.notna()]
    rules = "".join(f"<li><b>{k}</b>: {html.escape(v)}</li>" for k, v in COLOUR_REASONS.items())
    n_flag = int(df.colour_flags.notna().sum())
    parts = [f"<p id=\"colour-counts\">Colour stage: " +
             ", ".join(f"<b>{int(v)}</b> {html.escape(str(k))}" for k, v in src.items()) +
             (f"; coverage of the coloured scans: median {cov.median():.3f}, lowest "
              f"{cov.min():.3f}" if len(cov) else "") +
             f"; <b>{n_flag}</b> colour flag(s) (not failures: the shape stays registered "
             "and in the shape model).</p>",
             f"<h3>Colour flag rules</h3><ul>{rules}</ul>"]
    if len(cov):
        parts.append(_img(fig_colour_scatter(df), "mean colours"))
        items = []
        for r in _colour_sample(df).itertuples():
            col = thumbnail_colour(root, r.scan_id)
            if col is not None:
                items.append((f"{r.scan_id}\nL* {r.colour_L:.0f}", col[0], col[1]))
        if items:
            parts.append("<p>Scans in their colours (darkest to lightest mean L*; "
                         "uncoloured vertices grey):</p>" +
                         _img(fig_colour_scans(items, ref), "colour sample"))
    thumbs = "".join(_img(p, f"colour thumbnail {sid}")
                     for sid, p in zip(flagged.scan_id, flagged_thumbs))
    more = (f"<p>… and {n_flag - len(flagged_thumbs)} more (see the table's colour_flags).</p>"
            if n_flag > len(flagged_thumbs) + int((df.colour_flags.notna() &
                                                    df.status.isin(["failed", "flagged"])).sum())
            else "")
    parts.append(f"<h3>Colour-flagged scans</h3><div class=\"thumbs\" id=\"colour-thumbs\">"
                 f"{thumbs or '<p>none (beyond the failed and flagged scans above)</p>'}</div>"
                 f"{more}")
    return "<h2>Colour</h2>" + "".join(parts)


def report_html(df, catalog, th, fingerprint, figures=(), model_html="", thumbnails=(),
                code="mfm", colour_html=""):
    """The report page (str) of the per-scan table ``df`` (columns of :data:`SCHEMA`):
    ``figures`` (name, PNG bytes), ``thumbnails`` (scan_id, PNG bytes; the failed and
    flagged scans beyond them are counted, not drawn), the QC thresholds ``th``;
    ``colour_html``: the colour section (:func:`_colour_html`)."""
    n_bad = int(df.status.isin(["failed", "flagged"]).sum())
    thumbs = [_img(png, f"thumbnail {sid}") for sid, png in thumbnails]
    more = (f"<p>… and {n_bad - len(thumbs)} more (see the table, status filter).</p>"
            if n_bad > len(thumbs) else "")
    counts = {s: int((df.status == s).sum()) for s in STATUSES}
    per_expr = df.expression.dropna().value_counts().sort_index()
    subjects = df.subject.dropna().nunique()
    expr_html = ("" if per_expr.empty else
                 f"<p id=\"expressions\">{subjects} subject(s); scans per expression: " +
                 ", ".join(f"<b>{html.escape(str(k))}</b> {int(v)}" for k, v in per_expr.items()) +
                 " (the identity model is built from the neutral scans).</p>")
    stages = [c[len("seconds_"):] for c in df.columns
              if c.startswith("seconds_") and c != "seconds_total"]
    times = {s: float(np.nansum(df[f"seconds_{s}"])) for s in stages}
    stage_rows = "".join(f"<tr><td>{s}</td><td>{times[s]:.1f}</td><td>"
                         f"{np.nanmedian(df[f'seconds_{s}']) if df[f'seconds_{s}'].notna().any() else float('nan'):.2f}"
                         f"</td></tr>" for s in stages)
    params = {k: v for k, v in dict(catalog).items()}
    params["quality (effective)"] = {k: getattr(th, k) for k in th.__dataclass_fields__}
    reasons_doc = "".join(f"<li><b>{k}</b>: {html.escape(v)}</li>" for k, v in REASONS.items())
    return f"""<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">
{_FP_META.format(fingerprint)}
<title>mfm data-quality report</title><style>{_CSS}</style><script>{_JS}</script></head><body>
<h1>mfm data-quality report</h1>
<h2>Summary</h2>
<p id="counts"><b>{len(df)}</b> scans: <b>{counts['ok']}</b> ok, <b>{counts['flagged']}</b> flagged,
<b>{counts['failed']}</b> failed, <b>{counts['pending']}</b> pending.
Total stage time {sum(times.values()):.1f} s. Code: {html.escape(code)}.</p>
{expr_html}
<table><thead><tr><th>stage</th><th>total s</th><th>median s per scan</th></tr></thead>
<tbody>{stage_rows}</tbody></table>
<h3>Flag rules</h3><ul>{reasons_doc}</ul>
<details><summary>Catalog parameters</summary><pre>{html.escape(json.dumps(params, indent=1, default=str))}</pre></details>
<h2>Pictures</h2><div class="figs">{''.join(_img(p, n) for n, p in figures)}</div>
<h2>Model</h2>{model_html}
<h2>Failed and flagged scans</h2><div class="thumbs">{''.join(thumbs) or '<p>none</p>'}</div>{more}
{colour_html}
<h2>Scans</h2><p>Click a column header to sort (again: reverse); filter by text or status;
{len(df)} rows, one page at a time (also in the CSV and Parquet files beside this page).</p>
<div style="overflow-x:auto">{_table_html(df)}</div>
</body></html>"""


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
