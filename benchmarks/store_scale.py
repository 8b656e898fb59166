"""Cost of the store's metadata against the number of scans (issue 15, not a test).

    OMP_NUM_THREADS=1 python benchmarks/store_scale.py [--n 1000 10000] [--source 4]
        [--light] [--s3] [--latency-ms 10] [--work DIR] [--out results.json]

A store of N scans is fabricated from a real build of ``--source`` realistic
data_synth scans (registered with the real stages): every new scan id gets the
stage outputs of one of them (metadata copied, chunks hard-linked) and a hard link
of its scan file as its file (same bytes, size, mtime and inode, so the file cache
holds); every 100th copy is made a cached failure at ``landmarks`` (its later
stages removed), every 40th gets a QC flag; the model group is the source's, its
fingerprint set to the one of the N scans (so no 10,000-face model is reduced:
these are the metadata figures). No index is written: the first build rebuilds it
from the per-scan groups. Then, for each backend (local disk; with ``--s3`` the
S3-compatible moto server in a subprocess, every request delayed ``--latency-ms``,
the store imported into it server-side without the chunks above 64 kB, which only
the thumbnails read; above ``--s3-full-max`` scans the light measure, see
:func:`measure`, with the index saved from the local groups and, of every scan but
the touched one, only its group metadata: a no-op build reads no scan's arrays):

- ``first``: ``mfm build -q`` (CLI, wall seconds): the index rebuilt from the groups;
- ``noop``: ``mfm build -q`` again, nothing changed (the bar: <= 10 s at 10,000
  locally, <= 30 s on S3 at 10 ms per request); locally with the report (its no-op
  check), on S3 in the light measure with ``--no-report``;
- ``status``: ``mfm status --store S`` (CLI; bar <= 3 s at 10,000); ``status_catalog``:
  ``mfm status CATALOG`` (reads the catalog, so imports the catalog code);
- ``index_load`` / ``index_rebuild``: in-process seconds of ``load_index`` and
  ``rebuild_index`` (the blob vs ~6 look-ups per scan);
- ``report``: ``write_report(force=True)`` in-process seconds and the HTML's size
  (bar <= 20 MB at 10,000);
- ``touched``: one scan file given its own inode and its mtime changed (same bytes,
  :func:`touch_file`): ``mfm build`` (re-hashed, nothing rerun, the report not redrawn);
  ``changed``: one scan file replaced by other bytes: ``build(model=False)`` in-process,
  with the number of tasks that ran (must be 4).
- ``*_requests`` (S3): the requests the server answered during that command; moto is
  CPU-bound here (~30 requests/s), so ``requests x latency`` + the local time is the
  figure for a server that is not the bottleneck.
- ``blob_read``: seconds to read the index blob (gzip JSON object) against the same
  content as the attrs of a Zarr group (``zarr.json``) and as a uint8 Zarr array.

Prints one JSON line per (backend, N) and a table; ``--out`` writes them all.
"""
import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import time

_here = os.path.dirname(os.path.abspath(__file__))
sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]

import numpy as np  # noqa: E402

MFM = [sys.executable, "-m", "pipeline.cli"]
FAIL_EVERY, FLAG_EVERY = 100, 40
BIG_CHUNK = 64 * 1024


# ----------------------------------------------------------------------------- fabricate

def source_build(work, k):
    """A real build of ``k`` realistic scans (registered once, reused)."""
    from data_synth import make_scan
    from pipeline.io import write_ply

    src = os.path.join(work, "source")
    cat = os.path.join(src, "catalog.yaml")
    if os.path.exists(os.path.join(src, "done")):
        return src, cat
    shutil.rmtree(src, ignore_errors=True)
    os.makedirs(os.path.join(src, "scans"))
    for i in range(k):
        s = make_scan(100 + i, "realistic")
        write_ply(os.path.join(src, "scans", f"src{i}.ply"), s.vertices, s.faces)
    write_catalog(cat, os.path.join(src, "scans"), os.path.join(src, "s.zarr"),
                  os.path.join(src, "r.html"))
    subprocess.run(MFM + ["build", cat, "-q"], check=True)
    open(os.path.join(src, "done"), "w").close()
    return src, cat


def write_catalog(path, scans, store, report):
    with open(path, "w") as fh:
        fh.write(f"database: {{scans: '{scans}'}}\nstore: '{store}'\n"
                 "scheduler: {kind: threads, workers: 2}\n"
                 f"quality: {{report: '{report}'}}\n"
                 "model: {components: 2, rank: 8, qc: false}\n")


def _tree(src):
    """The folders and files of a store folder: (dirs, [(rel, zarr.json bytes or None)])."""
    dirs, files = [], []
    for d, _, names in os.walk(src):
        rel = os.path.relpath(d, src)
        dirs.append(rel)
        for f in names:
            r = os.path.normpath(os.path.join(rel, f))
            files.append((r, open(os.path.join(src, r), "rb").read() if f == "zarr.json"
                          else None))
    return dirs, files


def _copy_tree(src, dst, fix=None, tree=None):
    """Copy a store folder: ``zarr.json`` files copied (``fix(rel, doc)`` may edit the
    top one), every chunk hard-linked."""
    dirs, files = tree or _tree(src)
    for rel in dirs:
        os.makedirs(os.path.join(dst, rel), exist_ok=True)
    for rel, data in files:
        t = os.path.join(dst, rel)
        if data is None:
            os.link(os.path.join(src, rel), t)
            continue
        if fix is not None and rel == "zarr.json":
            data = json.dumps(fix(rel, json.loads(data))).encode()
        with open(t, "wb") as fh:
            fh.write(data)


def file_cache(path):
    """The file cache entry of a scan file (its mtime is older than the racy window now)."""
    from pipeline import fingerprint as fp

    digest, entry = fp.cached_file_hash(path)
    assert entry is not None, path
    return entry


def add_file_cache(store, scans):
    """Give every scan of a fabricated store the file cache entry of its file."""
    cache = {}
    for sid in sorted(os.listdir(os.path.join(store, "scans"))):
        p = os.path.join(store, "scans", sid, "zarr.json")
        if not os.path.isfile(p):
            continue
        doc = json.load(open(p))
        a = doc.setdefault("attributes", {})
        src = os.path.realpath(os.path.join(scans, f"{sid}.ply"))
        ino = os.stat(src).st_ino
        if ino not in cache:
            cache[ino] = file_cache(src)
        a["file_cache"] = cache[ino]
        json.dump(doc, open(p, "w"))


def fabricate(src, work, n):
    """(catalog, store, scans folder) of a fabricated store of ``n`` scans."""
    from pipeline import store as st
    from pipeline.catalog import load_catalog
    from pipeline.modelbuild import model_fingerprint, model_params, usable_scans
    from pipeline.reference import store_reference
    from pipeline.report import quality_fingerprint, thresholds
    from stages.qc.quality import REASONS
    from stages.template.regions import regions_from_reference

    base = os.path.join(work, f"n{n}")
    cat = os.path.join(base, "catalog.yaml")
    store, scans = os.path.join(base, "s.zarr"), os.path.join(base, "scans")
    if os.path.exists(os.path.join(base, "done")):
        return cat, store, scans
    shutil.rmtree(base, ignore_errors=True)
    os.makedirs(scans)
    sstore = os.path.join(src, "s.zarr")
    sroot = st.open_store(sstore, mode="r")
    sources = st.list_scans(sroot)
    write_catalog(cat, scans, store, os.path.join(base, "r.html"))
    _copy_tree(sstore, store)
    shutil.rmtree(os.path.join(store, "scans"))
    shutil.rmtree(os.path.join(store, "index"), ignore_errors=True)
    flag = next(iter(REASONS))
    src_path = {k: st.scan_attrs(sroot, k)["source"] for k in sources}
    src_lm = {k: st.stage_attrs(sroot, k, "landmarks")["fingerprint"] for k in sources}
    src_cache = {k: file_cache(p) for k, p in src_path.items()}
    trees = {k: _tree(os.path.join(sstore, "scans", k)) for k in sources}
    t0 = time.perf_counter()
    failed = []
    for i in range(n):
        sid, k = f"x{i:05d}", sources[i % len(sources)]
        path = os.path.join(scans, f"{sid}.ply")
        os.link(src_path[k], path)
        fail = i % FAIL_EVERY == FAIL_EVERY - 1

        def fix(rel, doc, path=path, fail=fail, i=i, k=k):
            if rel == "zarr.json":
                a = doc.setdefault("attributes", {})
                a["source"] = path
                a["file_cache"] = src_cache[k]   # a hard link: the same stat key and hash
                if fail:
                    lm = src_lm[k]
                    a["failure"] = dict(stage="landmarks", task="landmarks",
                                        reason="too_few_landmarks", exception="ScanError",
                                        message="fabricated failure", fingerprint=lm)
                    a["flags"] = []
                elif i % FLAG_EVERY == FLAG_EVERY - 1:
                    a["flags"] = [flag]
            return doc
        dst = os.path.join(store, "scans", sid)
        _copy_tree(os.path.join(sstore, "scans", k), dst, fix, trees[k])
        if fail:
            failed.append(sid)
            for s in ("landmarks", "warp", "resample"):
                shutil.rmtree(os.path.join(dst, s))
    print(f"fabricated {n} scans in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    root = st.open_store(store, mode="a")
    catalog = load_catalog(cat)
    idx = st.rebuild_index(root)
    th = thresholds(catalog)
    for sid in failed:          # a failed copy's stored QC signals: right for its stages
        q = dict(idx.attrs(sid).get("quality") or {})
        q["fingerprint"] = quality_fingerprint(root, sid, th, idx)
        st.update_scan_attrs(root, sid, quality=q)
    idx.refresh(root, failed)
    ids = sorted(idx.entries)
    usable = usable_scans(root, ids, idx)
    fp = model_fingerprint(usable, model_params(catalog).to_dict(),
                           regions_from_reference(store_reference(root)))
    mj = os.path.join(store, "model", "zarr.json")
    doc = json.load(open(mj))
    doc["attributes"]["fingerprint"] = fp
    json.dump(doc, open(mj, "w"))
    shutil.rmtree(os.path.join(store, "index"), ignore_errors=True)   # no index: pristine
    open(os.path.join(base, "done"), "w").close()
    return cat, store, scans


# ----------------------------------------------------------------------------- S3 server

SERVER = r"""
import json, os, sys, time
from urllib.parse import parse_qs
from moto.server import DomainDispatcherApplication, create_backend_app
from moto.s3.models import s3_backends
from moto.core import DEFAULT_ACCOUNT_ID
from werkzeug.serving import make_server
app = DomainDispatcherApplication(create_backend_app)
state = {"delay": 0.0, "requests": 0}
def wrapped(environ, start_response):
    path = environ.get("PATH_INFO", "")
    if path.startswith("/__mfm__/"):
        q = {k: v[0] for k, v in parse_qs(environ.get("QUERY_STRING", "")).items()}
        out = {}
        if path == "/__mfm__/latency":
            state["delay"] = float(q["ms"]) / 1000.0
        elif path == "/__mfm__/count":
            out["requests"] = state["requests"]
            state["requests"] = 0
        elif path == "/__mfm__/import":
            d = s3_backends[DEFAULT_ACCOUNT_ID]
            b = d["aws"] if "aws" in d else d["global"]
            n = skipped = 0
            full = set(filter(None, q.get("full", "").split(",")))
            for d, _, files in os.walk(q["src"]):
                for f in files:
                    p = os.path.join(d, f)
                    rel = os.path.relpath(p, q["src"]).split(os.sep)
                    if q.get("groups") and rel[0] == "scans" and len(rel) > 2 and \
                            rel[1] not in full and not (f == "zarr.json" and len(rel) <= 4):
                        skipped += 1    # a scan's arrays: only its group metadata
                        continue
                    if f != "zarr.json" and os.path.getsize(p) > int(q["max"]):
                        skipped += 1
                        continue
                    key = q["prefix"] + "/" + os.path.relpath(p, q["src"])
                    b.put_object(q["bucket"], key, open(p, "rb").read())
                    n += 1
            out.update(objects=n, skipped=skipped)
        start_response("200 OK", [("Content-Type", "application/json")])
        return [json.dumps(out).encode()]
    state["requests"] += 1
    if state["delay"]:
        time.sleep(state["delay"])
    return app(environ, start_response)
srv = make_server("127.0.0.1", 0, wrapped, threaded=True)
print(srv.server_port, flush=True)
srv.serve_forever()
"""


class S3:
    def __init__(self, log=None):
        self.log = open(log, "w") if log else subprocess.DEVNULL   # the server's stderr
        self.p = subprocess.Popen([sys.executable, "-c", SERVER], stdout=subprocess.PIPE,
                                  stderr=self.log, text=True)
        self.endpoint = f"http://127.0.0.1:{int(self.p.stdout.readline())}"
        self.env = dict(AWS_ACCESS_KEY_ID="test", AWS_SECRET_ACCESS_KEY="test",
                        AWS_DEFAULT_REGION="us-east-1", AWS_ENDPOINT_URL=self.endpoint)
        os.environ.update(self.env)

    def call(self, what, **q):
        import urllib.parse
        import urllib.request
        url = f"{self.endpoint}/__mfm__/{what}?{urllib.parse.urlencode(q)}"
        return json.loads(urllib.request.urlopen(url, timeout=3600).read() or b"{}")

    def close(self):
        self.p.terminate()
        self.p.wait(10)
        if self.log is not subprocess.DEVNULL:
            self.log.close()


# ----------------------------------------------------------------------------- measure

def timed(cmd, env=None):
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {p.stderr[-2000:]}")
    return time.perf_counter() - t0, p.stdout


def blob_reads(root, index, repeat=3):
    """Seconds to read the index's content: the gzip JSON object, a group's attrs, a
    uint8 array (the same JSON, Zarr's default compression)."""
    import gzip

    from pipeline import store as st

    data = json.dumps({"scans": index.entries}, separators=(",", ":")).encode()
    g = root.require_group("bench_attrs")
    g.attrs.put({"scans": index.entries})
    a = root.create_array("bench_array", shape=(len(data),), dtype="uint8",
                          chunks=(len(data),), overwrite=True)
    a[...] = np.frombuffer(data, np.uint8)
    st._set_bytes(root, "bench_blob.json.gz", gzip.compress(data, 3))

    def best(fn):
        ts = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts)
    import zarr
    out = {
        "gzip_object": best(lambda: json.loads(gzip.decompress(
            st._get_bytes(root, "bench_blob.json.gz")))),
        "group_attrs": best(lambda: zarr.open_group(store=root.store, path="bench_attrs",
                                                    mode="r").attrs.asdict()),
        "uint8_array": best(lambda: json.loads(zarr.open_array(
            store=root.store, path="bench_array", mode="r")[...].tobytes())),
        "json_mb": len(data) / 1e6,
        "gzip_mb": len(gzip.compress(data, 3)) / 1e6}
    st._delete_keys(root, ["bench_blob.json.gz"])
    del root["bench_attrs"], root["bench_array"]
    return out


def touch_file(scans, sid):
    """Touch one scan file (same bytes, mtime + 1 s) after giving it its own inode (a
    copy, same bytes and mtime): the fabricated files are hard links of ``--source``
    files, so touching the link would touch a quarter of the database (the 64 s of
    the first 10,000-scan run)."""
    f = os.path.join(scans, f"{sid}.ply")
    shutil.copy2(f, f + ".copy")
    os.replace(f + ".copy", f)
    s = os.stat(f)
    os.utime(f, ns=(s.st_atime_ns, s.st_mtime_ns + 10 ** 9))


def measure(cat, store_url, scans, n, backend, env=None, full=True, count=None,
            touch="x00003", report=True):
    """The figures of one (backend, N); ``full=False`` (the light measure: S3 at 10,000,
    where moto answers some 30 requests/s on this machine, so the ~11 requests per scan
    of an index rebuild and the ~6 per registered scan of drawing the report would take
    an hour; ``--light`` locally): neither the report's drawing time nor the changed scan
    is measured, and with ``report=False`` (S3) the builds run with ``--no-report``.
    Locally the builds write the report (the no-op build checks it is up to date)."""
    from pipeline import store as st
    from pipeline.build import build
    from pipeline.catalog import load_catalog
    from pipeline.report import write_report

    r = dict(backend=backend, n=n, full=full, report=report)
    opts = [] if report else ["--no-report"]
    r["first"], out = timed(MFM + ["build", cat, "-q"] + opts, env)
    r["first_summary"] = out.strip().splitlines()[-1]
    count = count or (lambda: None)
    count()
    r["noop"], out = timed(MFM + ["build", cat, "-q"] + opts, env)
    r["noop_requests"] = count()
    r["noop_summary"] = out.strip().splitlines()[-1]
    r["status"], out = timed(MFM + ["status", "--store", store_url], env)
    r["status_requests"] = count()
    r["status_counts"] = out.strip().splitlines()[-1]
    r["status_catalog"], _ = timed(MFM + ["status", cat], env)     # with the catalog
    root = st.open_store(store_url, mode="a")
    t0 = time.perf_counter()
    idx = st.load_index(root)
    r["index_load"] = time.perf_counter() - t0
    r["blob_read"] = blob_reads(root, idx)
    if not full:
        touch_file(scans, touch)
        count()
        r["touched"], _ = timed(MFM + ["build", cat, "-q"] + opts, env)
        r["touched_requests"] = count()
        return r
    t0 = time.perf_counter()
    st.rebuild_index(root)
    r["index_rebuild"] = time.perf_counter() - t0
    catalog = load_catalog(cat)
    out_html = os.path.join(os.path.dirname(cat), f"report-{backend}.html")
    t0 = time.perf_counter()
    write_report(root, catalog, out_html, force=True)
    r["report"] = time.perf_counter() - t0
    r["report_mb"] = os.path.getsize(out_html) / 1e6
    f = os.path.join(scans, f"{touch}.ply")
    touch_file(scans, touch)
    r["touched"], _ = timed(MFM + ["build", cat, "-q"], env)
    srcs = sorted({os.path.realpath(p) for p in glob.glob(os.path.join(scans, "*.ply"))})
    other = st.scan_attrs(root, "x00004")["source"]
    os.unlink(f)                  # new bytes (the next source scan's), a new inode
    shutil.copy(other, f)
    t0 = time.perf_counter()
    res = build(load_catalog(cat), echo=lambda m: None, progress=False, model=False)
    r["changed"] = time.perf_counter() - t0
    r["changed_executed"] = dict(res.executed)
    r["n_sources"] = len(srcs)
    return r


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--source", type=int, default=4)
    ap.add_argument("--s3", action="store_true")
    ap.add_argument("--no-local", action="store_true")
    ap.add_argument("--light", action="store_true",
                    help="locally too, the light measure (no report, no changed scan)")
    ap.add_argument("--latency-ms", type=float, default=10.0)
    ap.add_argument("--s3-full-max", type=int, default=1000,
                    help="above this N, the light S3 measure (see measure())")
    ap.add_argument("--work", default="/tmp/mfm-store-scale")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    os.makedirs(args.work, exist_ok=True)
    src, _ = source_build(args.work, args.source)
    rows = []
    for n in args.n:
        cat, store, scans = fabricate(src, args.work, n)
        if args.s3:
            full = n <= args.s3_full_max
            if not full:          # the index as the local groups give it (before the server)
                from pipeline import store as st
                idx = st.rebuild_index(st.open_store(store, mode="r"))
            s3 = S3(os.path.join(args.work, f"moto-{n}.log"))
            try:
                import boto3
                boto3.client("s3", endpoint_url=s3.endpoint).create_bucket(Bucket="mfm")
                t0 = time.perf_counter()
                # the light measure: of every scan but the touched one, only the scan's and
                # its stages' group metadata (what listing and the index read back need);
                # a no-op that read a scan's arrays would fail, and its summary would differ
                imp = s3.call("import", src=store, bucket="mfm", prefix=f"n{n}.zarr",
                              max=BIG_CHUNK, **({} if full else dict(groups=1,
                                                                       full="x00005")))
                r_import = time.perf_counter() - t0
                print(f"imported {imp} in {r_import:.1f} s", file=sys.stderr)
                url = f"s3://mfm/n{n}.zarr"
                if not full:      # one object
                    st.save_index(st.open_store(url, mode="a"), idx)
                s3cat = cat.replace(".yaml", "-s3.yaml")
                write_catalog(s3cat, scans, url, os.path.join(os.path.dirname(cat), "r-s3.html"))
                s3.call("latency", ms=args.latency_ms)
                s3.call("count")
                r = measure(s3cat, url, scans, n, f"s3+{args.latency_ms:g}ms",
                            dict(os.environ, **s3.env), full,
                            count=lambda: s3.call("count")["requests"], touch="x00005",
                            report=full)
                r["requests"] = s3.call("count")["requests"]
                r["imported"], r["import_seconds"] = imp, r_import
                rows.append(r)
                print(json.dumps(r), flush=True)
            finally:
                s3.close()
            if full:    # the S3 run changed a scan file of the database: fabricate again
                shutil.rmtree(os.path.dirname(cat))
                cat, store, scans = fabricate(src, args.work, n)
        if not args.no_local:
            r = measure(cat, store, scans, n, "local", full=not args.light)
            rows.append(r)
            print(json.dumps(r), flush=True)
    cols = ("backend", "n", "first", "noop", "status", "status_catalog", "index_load", "index_rebuild", "report",
            "report_mb", "touched", "changed")
    print(" ".join(f"{c:>13}" for c in cols))
    for r in rows:
        print(" ".join(f"{r[c]:>13.2f}" if isinstance(r.get(c), float) else
                       f"{r.get(c, '-'):>13}" for c in cols))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
