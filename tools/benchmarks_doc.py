"""Write docs/benchmarks.md (and the README's summary table) from benchmarks/results/*.json.

    python tools/benchmarks_doc.py           # rewrite docs/benchmarks.md and the README's table
    python tools/benchmarks_doc.py --check   # exit 1 if either differs from what the JSON gives

Every number in docs/benchmarks.md and in the README between the markers
``<!-- benchmarks:summary -->`` / ``<!-- /benchmarks:summary -->`` is rendered here from one
JSON file in ``benchmarks/results/``, named beside its table together with the command that
writes it. To change a figure, re-run its benchmark (the JSON changes), then this script.
Standard library only (it runs in the test suite in well under a second).
"""
import argparse
import json
import os
import statistics
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmarks", "results")
DOC = os.path.join(ROOT, "docs", "benchmarks.md")
README = os.path.join(ROOT, "README.md")
BEGIN, END = "<!-- benchmarks:summary -->", "<!-- /benchmarks:summary -->"
STAGES = ("cleanup", "landmarks", "warp", "resample")


LOADED = set()        # the results files the page renders (filled while rendering)


def load(name):
    LOADED.add(name)
    with open(os.path.join(RESULTS, name)) as fh:
        return json.load(fh)


def num(x, digits=2):
    """A number with ``digits`` decimals; '—' for None."""
    if x is None:
        return "—"
    if isinstance(x, int) and not isinstance(x, bool):
        return f"{x:,}"
    return f"{x:,.{digits}f}"


def sci(x):
    return "—" if x is None else f"{x:.1e}"


def trio(d, digits=2, keys=("median", "mean", "p95")):
    return " / ".join(num(d.get(k), digits) for k in keys)


def table(header, rows):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def source(files, command):
    """The line under a table: which JSON it renders and the command that writes it."""
    names = ", ".join(f"[`benchmarks/results/{f}`](../benchmarks/results/{f})" for f in files)
    return ["", f"JSON: {names}. Command: `{command}`", ""]


# --- sections -----------------------------------------------------------------------------


def registration():
    lines = ["## Registration", "",
             "Accuracy against the synthetic truth (mm; DESIGN.md §4), per resampling method. "
             "`default` is the shipped method (`resample.method: paper` with the rim rules, see "
             "[method.md](method.md)); `diag: true landmarks` feeds the true landmarks to warp + "
             "resample (no landmark stage): what the landmark stage costs.", ""]
    runs = (("registration_v10_realistic.json", "landmarks v10",
             "OMP_NUM_THREADS=1 python benchmarks/registration.py --realistic 50 --hard 0 --peer 0 "
             "--json benchmarks/results/registration_v10_realistic.json"),
            ("registration.json", "landmarks v9",
             "OMP_NUM_THREADS=1 python benchmarks/registration.py --peer 0 "
             "--json benchmarks/results/registration.json"))
    for name, label, command in runs:
        d = load(name)["results"]
        rows, cpu = [], []
        for prof, r in d.items():
            for meth, m in r["methods"].items():
                vu = m["valid_uncovered"]
                rows.append([prof, meth, f"{r['registered']} / {r['n']}",
                             trio(m["landmarks_inner51"]),
                             trio(m["landmarks_jaw"], keys=("median", "p95")),
                             trio(m["correspondence"]),
                             f"{num(m['coverage']['median'], 3)} ({num(m['coverage']['min'], 3)})",
                             f"{num(100 * vu['share'], 0)}%, {num(vu['error']['median'])}"])
            s = r["seconds"]
            cpu.append([prof, *(num(s[k]["cpu_median"], 3) for k in STAGES),
                        num(s["four_stages"]["cpu_median"], 3), num(s["four_stages"]["cpu_p90"], 3),
                        f"{len(r['silent_bad_lm51_over_3mm'])}", num(r["good_fraction"])])
        lines += [f"### {label}", ""]
        lines += table(["profile", "method", "registered / scans", "inner-51 landmarks median / mean / p95",
                        "jawline-17 median / p95", "correspondence median / mean / p95",
                        "coverage median (min)", "uncovered marked valid: share, median error"], rows)
        lines += ["", "CPU seconds per scan (median over scans, one process, one BLAS thread):", ""]
        lines += table(["profile", *STAGES, "four stages", "four stages p90",
                        "registered with inner-51 median > 3 mm", "share ≤ 3 mm"], cpu)
        lines += source([name], command)
    return lines


def landmarks():
    lines = ["## Landmark stage alone", "",
             "Landmark error against the truth (mm): inner 51 median / mean / p95 and the medians per "
             "group; CPU seconds per scan (median). Each file holds the code and its predecessor measured "
             "one after the other on the same scans.", ""]
    rows = []
    d = load("landmarks.json")
    for r in d["results"]:
        rows.append(["landmarks.json", r["config"], *_lm_row(r)])
    d11 = load("landmarks_v11.json")
    for cfg in ("v11", "v10"):
        for r in d11[cfg]["results"]:
            rows.append(["landmarks_v11.json", cfg, *_lm_row(r)])
    lines += table(["file", "code", "profile", "ok / scans", "inner-51 median / mean / p95", "jaw", "brows",
                    "nose", "eyes", "mouth", "global fit only (inner-51 median)", "scans ≤ 1.5 / ≤ 3",
                    "CPU s / scan"], rows)
    lines += source(["landmarks.json"],
                    "OMP_NUM_THREADS=1 python benchmarks/landmarks.py --db /tmp/mfm-bench-registration/realistic "
                    "--realistic 50 --baseline --json benchmarks/results/landmarks.json")[:-1]
    lines += source(["landmarks_v11.json"], d11["command"])
    return lines


def _lm_row(r):
    g = r["groups"]
    return [r["profile"], f"{r['n_ok']} / {r['n_scans']}", trio(r["inner51"]),
            *(num(g[k]["median"]) for k in ("jaw", "brows", "nose", "eyes", "mouth")),
            num(r["inner51_global_only"]["median"]),
            f"{r['scans_inner_median_le_1.5']} / {r['scans_inner_median_le_3']}",
            num(r["seconds_cpu"]["median"])]


def robustness():
    lines = ["## Robustness on good scans", "",
             "Realistic scans of `mfm synth` at seeds 3, 21, 41 (the first N of each): registration "
             "failures, registrations whose inner-51 median is above 5 mm (silent bad), and the "
             "distribution over scans of each scan's inner-51 median (mm).", ""]
    rows, files = [], ("robustness.json", "robustness_v11_150.json")
    for f in files:
        d = load(f)
        m, c = d["lm51_median_of_scans"], d["cpu_s"]
        rows.append([f, d["scans"], " ".join(map(str, d["seeds"])), d["failed"], d["silent_bad"],
                     trio(m, keys=("median", "p95", "max")), trio(c, keys=("median", "p95", "max")),
                     ", ".join(s["scan"] for s in d["silent"]) or "—"])
    lines += table(["file", "scans", "seeds", "failed", "silent bad (> 5 mm)",
                    "inner-51 median per scan: median / p95 / worst", "CPU s per scan median / p95 / max",
                    "scans above 5 mm"], rows)
    lines += source(["robustness.json"], "OMP_NUM_THREADS=1 python benchmarks/robustness.py --n 340 "
                    "--json benchmarks/results/robustness.json")[:-1]
    lines += source(["robustness_v11_150.json"], "OMP_NUM_THREADS=1 python benchmarks/robustness.py --n 50 "
                    "--json benchmarks/results/robustness_v11_150.json")
    return lines


def hard_poses():
    lines = ["## Hard poses and other populations (issue 29)", "",
             "Faces turned far from the scanner (`mfm synth --profile turned`: the realistic scan "
             "with yaw up to ±60°, pitch and roll up to ±25°) and realistic scans of seeds 3, 21, 41, "
             "registered by landmarks v11, v12 (the free-space term and the turned-face search) and "
             "v13 (the expression prior; `robustness_turned.json` is v12): "
             "failures (each with its reason), registrations above 5 mm inner-51 median (silent "
             "bad), the inner-51 median per scan (mm).", ""]
    rows = []
    for f in ("robustness_turned_v11.json", "robustness_turned.json", "robustness_turned_v13.json",
              "robustness_realistic150_v11.json", "robustness_realistic150_v12.json",
              "robustness_realistic150_v13.json"):
        d = load(f)
        m = d["lm51_median_of_scans"]
        right = d["scans"] - d["failed"] - d["silent_bad"]
        rows.append([f, d["scans"], d["failed"], d["silent_bad"],
                     f"{right} ({100.0 * right / d['scans']:.1f}%)",
                     trio(m, keys=("median", "p95", "max"))])
    lines += table(["file", "scans", "failed", "silent bad (> 5 mm)", "registered right",
                    "inner-51 median per scan: median / p95 / worst"], rows)
    d = load("robustness_turned_v13.json")
    lines += ["", "Turned scans by |yaw| (landmarks v13):", ""]
    lines += table(["|yaw| (deg)", "scans", "failed", "silent bad", "inner-51 median / worst"],
                   [[b["yaw"], b["scans"], b["failed"], b["silent_bad"],
                     f"{num(b['lm51_median'])} / {num(b['lm51_max'])}"] for b in d["by_yaw"]])
    lines += ["", "CPU of the landmark stage, its variants interleaved on the same scans "
              "(`benchmarks/landmarks_cost.py`):", ""]
    rows = []
    for f in ("landmarks_cost_realistic.json", "landmarks_cost_turned.json"):
        c = load(f)
        for k, v in c["variants"].items():
            rows.append([f"{c['profile']} ({c['n']})", k, num(v["cpu_median_s"]),
                         num(v["cpu_mean_s"]), num(v["ratio_to_v11"]), v["failed"],
                         num(v["inner51_median_mm"])])
    lines += table(["scans", "variant", "CPU s median", "CPU s mean", "total / v11", "failed",
                    "inner-51 median (mm)"], rows)
    b = load("calibrate_beyond.json")
    lines += ["", f"Other populations (`mfm synth --profile beyond`: faces outside the ICT model's "
              f"span, seed {b['seed']}): {len(b['failed_registrations'])} failed registrations; "
              f"calibrated on {b['n_calibrate']} scans, {b['n_test']} held out; inner-51 against the "
              "simulated annotation convention (mm):", ""]
    rows = [[k, num(v["inner51_median"]), num(v["inner51_p95"]), num(v["worst_scan_inner51_median"]),
             v["scans_over_3mm"]] + [num(v[g]) for g in ("brows", "eyes", "nose", "mouth", "jaw")]
            for k, v in b["figures"].items()]
    lines += table(["landmarks", "inner-51 median", "p95", "worst scan's median", "scans above 3 mm",
                    "brows", "eyes", "nose", "mouth", "jaw"], rows)
    rows = []
    for kind in ("extreme", "mixed", "scaled", "bumps"):
        k = load(f"calibrate_beyond_{kind}.json")
        v = k["figures"]["calibrated, landmark stage"]
        rows.append([f"beyond-{kind}", f"{k['n_test']} (+{len(k['failed_registrations'])} failed)",
                     num(k["figures"]["builtin vs shifted truth (raw)"]["inner51_median"]),
                     num(v["inner51_median"]), num(v["inner51_p95"]),
                     num(v["worst_scan_inner51_median"]), v["scans_over_3mm"]])
    lines += ["", "One deformation at a time (`--profile beyond-KIND --n 24`, calibrated on 10; "
              "inner-51 against the simulated convention, mm; the calibrated landmark stage):", ""]
    lines += table(["profile", "held-out scans", "built-in reference, inner-51 median", "calibrated median",
                    "p95", "worst scan", "scans above 3 mm"], rows)
    r = load("robustness_beyond_extreme.json")
    lines += ["", f"Registered silently wrong among {r['scans']} beyond-extreme scans "
              f"(`benchmarks/robustness.py --profile beyond-extreme --seeds 29 --n 24`): "
              f"{r['silent_bad']} (" + ", ".join(f"{x['scan']} {num(x['lm51_median'], 1)} mm"
                                                 for x in r["silent"]) + f"); {r['failed']} failed."]
    pc = load("place_check.json")
    lim = pc["limits"]
    lines += ["", f"The resample stage's place check (`wrong_place`: bent more than {num(lim['max_bend'], 1)} mm "
              f"beyond an affine map and a landmark patch squashed below {num(lim['min_patch_scale'], 2)}; "
              f"landmarks v{pc['versions']['landmarks']}, resample v{pc['versions']['resample']}) beside "
              f"`poor_fit` (median \\|t\\| above {num(lim['max_residual'], 1)} mm), on {pc['scans']} scans "
              f"({', '.join(pc['sets'])} and {pc['expr_scans']} open-mouth and smiling scans); wrong = "
              "inner-51 median above 30 mm (another part of the head), off = 5-30 mm, right = below 5 mm:", ""]
    lines += table(["class", "scans", "fail poor_fit", "fail wrong_place", "registered"],
                   [[c, v["scans"], v["poor_fit"], v["wrong_place"], v["passed"]]
                    for c, v in pc["by_class"].items()])
    rb, rs = pc["right_bend_mm"], pc["right_squash"]
    lines += ["", f"Wrong registrations that only the place check fails: "
              f"{', '.join(pc['wrong_caught_only_by_place']) or 'none'}. Right registrations: bend "
              f"median {num(rb['median'])} / p95 {num(rb['p95'])} / max {num(rb['max'])} mm, squash min "
              f"{num(rs['min'])} / p5 {num(rs['p5'])}; lost to the place check: "
              f"{len(pc['right_lost_to_place'])}."]
    lines += source(["robustness_turned.json", "robustness_turned_v13.json"],
                    "OMP_NUM_THREADS=1 python benchmarks/robustness.py "
                    "--profile turned --seeds 29 30 31 --n 100 --json benchmarks/results/robustness_turned[_v13].json "
                    "(v12 at commit aae4b27, v13 at 606419a)")[:-1]
    lines += source(["robustness_realistic150_v12.json"], "OMP_NUM_THREADS=1 python benchmarks/robustness.py "
                    "--seeds 3 21 41 --n 50 --json benchmarks/results/robustness_realistic150_v12.json "
                    "(the v11 files: the same at commit 43fcf78)")[:-1]
    lines += source(["landmarks_cost_realistic.json", "landmarks_cost_turned.json"],
                    "OMP_NUM_THREADS=1 python benchmarks/landmarks_cost.py [--profile turned --seed 29] "
                    "--n 24 --json ...")[:-1]
    lines += source(["place_check.json"], pc["command"])[:-1]
    lines += source(["calibrate_beyond.json"], "OMP_NUM_THREADS=1 python benchmarks/calibrate.py "
                    "--profile beyond --n 40 --calibrate 10 --seed 29 --db DB "
                    "--json benchmarks/results/calibrate_beyond.json")
    return lines


def _size(r):
    return r["target_points"] if r.get("target_points") is not None else r["level"]


def scale_rows(rows):
    """benchmarks/scale.py's summary: per code, kind of scan and size, medians over the scans.

    'CPU s' is the median over the scans of each scan's least CPU over its repeats; 'median CPU'
    the median over the scans of each scan's median over its repeats; '×' is the ratio to the
    smallest size of the same code and kind (the 35k scan for natively dense scans)."""
    out = []
    for code, kind in sorted({(r["code"], r["scan"].rstrip("0123456789")) for r in rows}):
        mine = [r for r in rows if r["code"] == code and r["scan"].rstrip("0123456789") == kind
                and "error" not in r]
        base = None
        for size in sorted({_size(r) for r in mine}):
            rs = [r for r in mine if _size(r) == size]
            med = lambda k: statistics.median(r[k] for r in rs)            # noqa: E731
            cpu = med("total_cpu_s")
            mcpu = statistics.median(statistics.median(r.get("cpu_runs_s") or [r["total_cpu_s"]]) for r in rs)
            base = (cpu, mcpu) if base is None else base
            errs = [r["lm_error_mm"] for r in rs if r["lm_error_mm"] is not None]
            out.append(dict(code=code, kind=kind, size=size, scans=len(rs), vertices=int(med("vertices")),
                            working=int(med("working_vertices")),
                            stages={s: statistics.median(r["cpu_seconds"][s] for r in rs) for s in STAGES},
                            cpu=cpu, x=cpu / base[0], mcpu=mcpu, mx=mcpu / base[1], rss=med("peak_rss_mb"),
                            lm=statistics.mean(errs) if errs else None))
    return out


def _kind(s):
    return {"native": "realistic, natively dense" if s["size"] > 100000 else "realistic",
            "synth": "synthetic, subdivided level", "lps": "real head (face half), subdivided level"
            }.get(s["kind"], s["kind"]) + (f" {s['size']}" if s["kind"] in ("synth", "lps") else "")


def scale():
    lines = ["## Scans of any size", "",
             "CPU seconds of cleanup → resample for one scan in a fresh process (reading the file not "
             "included), peak resident memory, mean landmark error against the truth. 'CPU s' is the "
             "median over the scans of each scan's least CPU over its repeats, '× 35k' its ratio to the "
             "smallest size of the same code (for natively dense scans: the same seeds' ~35k-point "
             "scans); 'median CPU' takes each scan's median over its repeats instead. `code` "
             "`baseline` is the older tree given by `--baseline DIR`. CPU seconds move with the "
             "machine's load: compare the codes within one file.", ""]
    hdr = ["code", "scans", "vertices (working)", *(f"{s} CPU s" for s in STAGES), "CPU s", "× smallest",
           "median CPU s", "× smallest", "peak RSS MB", "landmark error mm"]

    def rows_of(rows):
        return [[s["code"], f"{_kind(s)} ×{s['scans']}", f"{num(s['vertices'])} ({num(s['working'])})",
                 *(num(s["stages"][k]) for k in STAGES), num(s["cpu"]), num(s["x"]), num(s["mcpu"]),
                 num(s["mx"]), num(s["rss"], 0), num(s["lm"], 3)] for s in scale_rows(rows)]

    native = ("OMP_NUM_THREADS=1 python benchmarks/scale.py --seeds 0 1 2 --levels --points 36500 1560000 "
              "--repeat {r}{b} --out benchmarks/results/{f}")
    lines += ["### The final tree, natively dense scans (1.5 M vertices) against 35k ones", ""]
    lines += table(hdr, rows_of(load("scale_native_final.json")))
    lines += source(["scale_native_final.json"], native.format(r=5, b="", f="scale_native_final.json"))
    lines += ["### Subdivided scans (synthetic and the real head)", ""]
    lines += table(hdr, rows_of(load("scale.json")))
    lines += source(["scale.json"], "OMP_NUM_THREADS=1 python benchmarks/scale.py --seeds 0 --levels 0 2 3 "
                    "--real-levels 1 4 --repeat 3 --baseline OLD_CHECKOUT --out benchmarks/results/scale.json")
    lines += ["The same levels in a later run, `baseline` = the tree with `stages/workcopy.py` of f0a7b66:", ""]
    lines += table(hdr, rows_of(load("scale_native_levels.json")))
    lines += source(["scale_native_levels.json"], "OMP_NUM_THREADS=1 python benchmarks/scale.py --seeds 0 "
                    "--levels 0 2 3 --real-levels 1 4 --baseline DIR "
                    "--out benchmarks/results/scale_native_levels.json")
    lines += ["### Earlier runs of the dense scans (A/B against the tree before each change)", "",
              "The natively dense scans only (the 35k rows are in each file); one row per file and code.", ""]
    rows = []
    for f, r, b in (("scale_native_quiet.json", 3, ""), ("scale_native.json", 5, " --baseline OLD_CHECKOUT"),
                    ("scale_native_run1.json", 3, " --baseline OLD_CHECKOUT"),
                    ("scale_native_run3.json", 3, " --baseline OLD_CHECKOUT"),
                    ("scale_native_run4.json", 5, " --baseline OLD_CHECKOUT"),
                    ("scale_native_run5.json", 7, " --baseline OLD_CHECKOUT"),
                    ("scale_native_run5b.json", 7, " --baseline OLD_CHECKOUT")):
        for s in scale_rows(load(f)):
            if s["size"] > 100000:
                rows.append([f"`{f}`", s["code"], num(s["cpu"]), num(s["x"]), num(s["mcpu"]), num(s["mx"]),
                             num(s["rss"], 0), num(s["lm"], 3)])
    runs = load("scale_native_runs.json")
    for label, run in runs["runs"].items():
        for s in scale_rows(run["rows"]):
            if s["size"] > 100000:
                rows.append([f"`scale_native_runs.json` {label}", s["code"], num(s["cpu"]), num(s["x"]),
                             num(s["mcpu"]), num(s["mx"]), num(s["rss"], 0), num(s["lm"], 3)])
    lines += table(["file (run)", "code", "dense CPU s", "× 35k", "median CPU s", "× 35k", "peak RSS MB",
                    "landmark error mm"], rows)
    lines += ["", "JSON: every `benchmarks/results/scale_native*.json`. Command: `" +
              native.format(r="N", b=" [--baseline OLD_CHECKOUT]", f="FILE") + "` (`scale_native_runs.json`: `" +
              runs["command"] + "`)", ""]
    return lines


def store_scale():
    lines = ["## Databases of many scans", "",
             "A store of N scans fabricated from a real build of 4 realistic scans (chunks hard-linked, 1% "
             "cached failures, 2.5% flagged); CLI wall seconds. `s3+10ms`: moto on 127.0.0.1 with 10 ms "
             "added per request (requests counted in brackets).", ""]
    rows, blob = [], []
    files = (("store_scale_local.json", "python benchmarks/store_scale.py --n 1000 10000 "
              "--out benchmarks/results/store_scale_local.json"),
             ("store_scale_s3.json", "OMP_NUM_THREADS=1 python benchmarks/store_scale.py --n 10000 --s3 --no-local "
              "--s3-full-max 0 --light --out benchmarks/results/store_scale_s3.json"),
             ("store_scale.json", "OMP_NUM_THREADS=1 python benchmarks/store_scale.py --n 1000 10000 --light "
              "(local rows), --s3 --no-local --s3-full-max 0 (S3 rows) --out benchmarks/results/store_scale.json"))

    def req(r, k):
        n = r.get(k + "_requests")
        return num(r.get(k)) + (f" ({n})" if n is not None else "")

    for f, _ in files:
        for r in load(f):
            rep = r.get("report")
            rows.append([f"`{f}`", r["backend"], num(r["n"]), req(r, "noop"), req(r, "status"),
                         num(r["status_catalog"]), num(r["index_load"]), num(r["first"], 1), req(r, "touched"),
                         num(r.get("changed"), 1),
                         num(rep, 1) if not isinstance(rep, bool) else ("drawn" if rep else "—"),
                         num(r.get("report_mb")), num(r.get("index_rebuild"), 1)])
            b = r["blob_read"]
            blob.append([f"`{f}`", r["backend"], num(r["n"]), num(b["gzip_object"], 3), num(b["group_attrs"], 3),
                         num(b["uint8_array"], 3), num(b["json_mb"]), num(b["gzip_mb"], 3)])
    lines += table(["file", "backend", "N", "no-op `mfm build` s", "`mfm status --store` s",
                    "`mfm status CATALOG` s", "index load s", "first build s", "one file touched s",
                    "one scan changed s", "report s (from scratch)", "report MB", "index rebuilt s"], rows)
    lines += ["", "Reading the index blob (seconds) as one gzip JSON object, as a group's attrs, as a uint8 "
              "Zarr array; its size as JSON and gzipped (MB):", ""]
    lines += table(["file", "backend", "N", "gzip object", "group attrs", "uint8 array", "JSON MB", "gzip MB"],
                   blob)
    lines += [""]
    for f, c in files:
        lines += [f"JSON: [`benchmarks/results/{f}`](../benchmarks/results/{f}). Command: `{c}`", ""]
    return lines


def prior():
    lines = ["## Why the correspondence bars are out of reach (diagnostic)", "",
             "A linear face model fitted to each cleaned scan's surface (robust point-to-plane, the model's "
             "Gaussian prior, from mfm's pose), compared with the truth vertex by vertex (mm). The "
             "generator's own modes are an oracle the method may not use.", ""]
    rows = []
    for f in ("prior_diagnostic.json", "prior_diagnostic_100.json"):
        d = load(f)
        c, t = d["components"], d["train"]
        label = {"ours": "none: mfm's registration", "generator": "the generator's own modes (oracle)",
                 "exact": f"PCA-{c} of {t} faces in exact correspondence",
                 "registered": f"PCA-{c} of the same {t} faces as mfm registers them"}
        for k, v in d["rows"].items():
            if f.endswith("_100.json") and k in ("ours", "generator"):
                continue
            rows.append([label[k], d["scans"], trio(v), trio(d["inner51_landmarks"][k], keys=("median", "p95"))])
    lines += table(["prior of the surface fit", "scans", "correspondence median / mean / p95",
                    "inner-51 landmarks median / p95"], rows)
    lines += source(["prior_diagnostic.json"], "OMP_NUM_THREADS=1 python benchmarks/prior_diagnostic.py "
                    "--scans 50 --json benchmarks/results/prior_diagnostic.json")[:-1]
    lines += source(["prior_diagnostic_100.json"], "OMP_NUM_THREADS=1 python benchmarks/prior_diagnostic.py "
                    "--scans 50 --components 100 --json benchmarks/results/prior_diagnostic_100.json")
    return lines


def build_bench():
    d = load("pipeline.json")
    lines = ["## The build (`mfm build`, registration part)", "",
             f"{d['n']} {d['profile']} scans on {d['cores']} cores (load average at the end: "
             f"{', '.join(num(x) for x in d['loadavg'])}); worker CPU seconds summed over the workers.", ""]
    rows = []
    for key, label in (("build_w1", "1 worker"), ("build_w2", "2 workers"),
                       ("param_change", "`resample.t_max` changed (2 workers)")):
        r = d[key]
        rows.append([label, num(r["seconds"], 1), num(r["worker_cpu_seconds"], 1), num(r["cores_used"]),
                     f"{r['ok']} / {r['failed']}", ", ".join(f"{k} {v}" for k, v in r["executed"].items()),
                     num(r["peak_worker_mb"], 0)])
    n = d["noop"]
    rows.append(["no-op rebuild", num(n["seconds"], 2), f"{num(n['cpu_seconds'])} (driver)", "—", "—",
                 "none (" + ", ".join(f"{k} {v}" for k, v in n["skipped"].items()) + " skipped)", "—"])
    lines += table(["run", "wall s", "CPU s", "cores used", "ok / failed", "tasks run", "peak MB per worker"], rows)
    lines += ["", f"Speed-up 1 → 2 workers: {num(d['speedup'])}×.", ""]
    extra = [[f"`{k}`", num(v["seconds"], 1), v["summary"]] for k, v in d.items() if k.startswith("mfm build")]
    if extra:
        lines += ["Then QC and the model over the same store:", ""]
        lines += table(["command", "wall s", "its summary line"], extra)
    lines += source(["pipeline.json"], "python benchmarks/build_bench.py --n 200 --json benchmarks/results/pipeline.json")
    return lines


def model():
    d = load("model.json")
    lines = ["## The model", "", "### Incremental PCA against batch PCA", "",
             f"{d['exact']['n_faces']} faces (data rank {d['exact']['data_rank']}), chunks of "
             f"{d['exact']['chunk']}, c = {d['exact']['c']}: relative error of the kept variances and the "
             "largest principal angle between the incremental and the batch subspaces.", ""]
    lines += table(["rank r", "block", "d", "variance rel. error", "max principal angle (rad)",
                    "incremental s", "batch s"],
                   [[r["rank"], r["block"], num(r["d"]), sci(r["variance_rel_error"]),
                     sci(r["max_principal_angle_rad"]), num(r["seconds_incremental"]), num(r["seconds_batch"])]
                    for r in d["exact"]["rows"]])
    lines += ["", "### Reduction memory against the number of faces", ""]
    lines += table(["faces", "chunk", "s", "tracemalloc peak MB", "peak RSS MB", "all faces in memory would be MB"],
                   [[num(r["n_faces"]), r["chunk"], num(r["seconds"], 1), num(r["tracemalloc_peak_mb"], 1),
                     num(r["peak_rss_mb"], 1), num(r["all_faces_in_memory_mb"], 1)] for r in d["memory"]["rows"]])
    lines += ["", "### Regional 5×5 against global 25", "",
              "Generalisation G and specificity S as surface error (mm), compactness C, at 5 components per "
              "region (25 parameters) against a global model of 25 components.", ""]
    rows = []
    for key in ("summary", "figures_mixed_regions_ict", "figures_ict"):
        s = d[key]
        rows.append([s["source"].replace("/tmp/regmodel/store200.zarr", "of 200 realistic scans"),
                     num(s["G_regional_5x5_mm"]), num(s["G_global_25_mm"]), num(s["S_regional_5x5_mm"]),
                     num(s["S_global_25_mm"]), num(s["C_regional_5x5"]), num(s["C_global_25"])])
    lines += table(["faces", "G regional", "G global", "S regional", "S global", "C regional", "C global"], rows)
    lines += ["", f"Few training faces ({d['ntrain']['source']}, {d['ntrain']['n_test']} held out), G in mm:", ""]
    lines += table(["training faces", "G regional 5×5", "G global 25", "global components with variance"],
                   [[r["n_train"], num(r["G_regional_5x5_mm"]), num(r["G_global_25_mm"]),
                     r["global_components_with_variance"]] for r in d["ntrain"]["rows"]])
    q = d["qc"]
    lines += ["", "Model outliers (χ² flag) of the 200-scan store against their registration error:", ""]
    lines += table(["scans", "n", "median of the scans' median correspondence error (mm)", "scans above 3 mm"],
                   [[k, q[k]["n"], num(q[k]["median_of_median_error_mm"]), q[k]["n_median_error_over_3mm"]]
                    for k in ("used", "flagged")])
    lines += source(["model.json"], "; ".join(c for c in d["commands"] if c.startswith("python")))
    e = load("evaluate_realistic200.json")
    lines += [f"### C, G, S against the number of components (`mfm evaluate`, {e['n_train']} training / "
              f"{e['n_test']} held-out faces, models refitted on the training split)", ""]
    lines += table(["components per region (parameters)", "C regional", "G regional", "S regional",
                    "global components", "C global", "G global", "S global"],
                   [[f"{c} ({p})", num(e["regional"]["C"][i]), num(e["regional"]["G"][i]), num(e["regional"]["S"][i]),
                     e["global"]["components"][i], num(e["global"]["C"][i]), num(e["global"]["G"][i]),
                     num(e["global"]["S"][i])] for i, (c, p) in enumerate(zip(e["c"], e["params"]))])
    lines += source(["evaluate_realistic200.json"], "mfm evaluate CATALOG --json > "
                    "benchmarks/results/evaluate_realistic200.json (CATALOG: a build of 200 realistic scans, "
                    "mfm synth --seed 0)")
    return lines


def repair():
    lines = ["## Fit and repair on defective scans", "",
             "Held-out scans of each `data_synth` defect profile, the model of a build of 120 realistic scans "
             "(default 5×5). Surface RMS (mm, DESIGN.md §4) of the output, of its part the scan does not "
             "measure correctly, and the reverse figure; beside it the mean face similarity-aligned with the "
             "true pose and the TPS-warped reference. Ratio = output / aligned mean (median over scans); "
             "oracle = the model fitted to the true positions of the measured vertices (the floor of this "
             "model on that data); full = fitted to the whole true face.", ""]
    hdr = ["command", "profile", "placed right", "surface RMS", "missing part RMS", "reverse RMS",
           "aligned mean RMS", "TPS RMS", "ratio", "oracle ratio", "full-face ratio", "true-pose ratio",
           "pose penalty", "CPU s / scan"]
    runs = (("repair.json", "OMP_NUM_THREADS=1 python benchmarks/repair.py --store STORE --n 8 --workers 2 "
             "--oracle --json benchmarks/results/repair.json (STORE: mfm build of 120 realistic scans, "
             "mfm synth --seed 5)"),
            ("repair_seed77.json", "OMP_NUM_THREADS=1 python benchmarks/repair.py --store STORE --test-seed 77 "
             "--n 6 --fit-profiles '' --json benchmarks/results/repair_seed77.json"),
            ("repair_baseline.json", None), ("repair_pose.json", None), ("repair_prior.json", None),
            ("repair_control.json", None))
    for f, command in runs:
        d = load(f)
        title = {"repair.json": "Held-out set (test seed 1000)", "repair_seed77.json": "A harder held-out set "
                 "(test seed 77: half scans with up to 80% of the face missing)",
                 "repair_baseline.json": "The previous release on the same scans as `repair.json`",
                 "repair_pose.json": "The pose penalty (issue 30): the same fit from the true pose",
                 "repair_prior.json": "Priors that know the model's error (issue 30), 4 scans per profile: "
                                      "the default model's rows",
                 "repair_control.json": "The application model (issue 30, the default since): the commands "
                                        "fit the store's global 50-component model; the control"}[f]
        lines += [f"### {title}", ""]
        rows = [[p["command"], p["profile"], f"{p['placed']}/{p['n']}", num(p["out"]["rms_mm"]),
                 num(p["out"]["missing_rms_mm"]), num(p["out"]["reverse_rms_mm"]), num(p["mean"]["rms_mm"]),
                 num(p["tps"]["rms_mm"]), num(p["ratio_mean"]), num(p.get("ratio_floor_measured")),
                 num(p.get("ratio_floor_full")), num(p.get("ratio_true")), num(p.get("pose_penalty")),
                 num(p["cpu_s_per_scan"], 1)] for p in d["profiles"]]
        lines += table(hdr, rows)
        mis = [m for p in d["profiles"] for m in p["misplaced"]]
        if mis:
            lines += ["", "Not placed right: " + "; ".join(mis) + "."]
        if f == "repair_control.json":
            lines += ["", "The same scans: the commands with `--descriptor-only` (the 5×5 model alone, the "
                      "default before), and every model held at the true pose, built from mfm's registrations "
                      "and from the TRUE reference vertices of the same training scans (`--control`; mfm / "
                      "truth = the loss in the built model).", ""]
            lines += table(["profile", "ratio (application model)", "ratio (5×5 alone)", "CPU s (5×5 alone)",
                            "true pose: global 50 (mfm)", "global 50 (truth)", "mfm / truth",
                            "5×5 (mfm)", "5×5 (truth)", "mfm / truth", "oracle ratio"],
                           [[p["profile"], num(p["ratio_mean"]), num(p.get("ratio_cmd5")),
                             num(p.get("cmd5_cpu_s"), 1), num(p["control"].get("app")),
                             num(p["control"].get("truth app")),
                             num(p["control"]["app"] / p["control"]["truth app"])
                             if p["control"].get("truth app") else "—",
                             num(p["control"].get("5x5")), num(p["control"].get("truth 5x5")),
                             num(p["control"]["5x5"] / p["control"]["truth 5x5"])
                             if p["control"].get("truth 5x5") else "—",
                             num(p.get("ratio_floor_measured"))] for p in d["profiles"]])
        if f == "repair_baseline.json":
            lines += ["", f"Code: {d['baseline']['code']}; store: {d['baseline']['store']}."]
            command = d["baseline"]["command"]
        if command is None:                    # the run's own note names its command
            command = d["note"]
        lines += source([f], command)
    return lines


def template():
    lines = ["## Your own template", "",
             "The built-in reference remeshed (`decimate`: quadric edge collapse to ~4,000 vertices, vertices "
             "permuted, landmarks given as positions; `isotropic`: isotropic remeshing; `permute`: the same "
             "mesh in another vertex order, a control for the landmark stage's random samples) against the "
             "built-in template on the same realistic scans: landmark error against the truth (mm), coverage.", ""]
    rows = []
    groups = ("inner51_median", "inner51_p95", "jaw", "brows", "nose", "eyes", "mouth")
    for i, f in enumerate(("template.json", "template_isotropic.json", "template_permute.json")):
        d = load(f)
        meth = d.get("method", "decimate")
        if i == 0:
            b = d["figures"]["builtin"]
            rows.append([f"built-in ({num(6706)} vertices)", d["n"], *(num(b[k]) for k in groups),
                         num(b["coverage"], 3)])
        o, r = d["figures"]["own"], d["ratio"]
        rows.append([f"`{meth}` ({num(d['template']['n_vertices'])} vertices)", d["n"],
                     *(num(o[k]) for k in groups), num(o["coverage"], 3)])
        rows.append([f"`{meth}` / built-in", "", *(num(r[k]) for k in groups), ""])
    lines += table(["template", "scans", "inner-51 median", "inner-51 p95", "jaw", "brows", "nose", "eyes",
                    "mouth", "coverage"], rows)
    lines += ["", "JSON: [`benchmarks/results/template.json`](../benchmarks/results/template.json), "
              "[`template_isotropic.json`](../benchmarks/results/template_isotropic.json), "
              "[`template_permute.json`](../benchmarks/results/template_permute.json). Command: "
              "`OMP_NUM_THREADS=1 python benchmarks/template.py --n 20 [--method isotropic|permute] "
              "--json benchmarks/results/template[_METHOD].json`", ""]
    return lines


def calibrate_own():
    d = load("calibrate_own_scheme.json")
    lines = ["## Your own landmark scheme (calibration)", "",
             f"A simulated lab scheme of {d['n_points']} points unlike the 68 (its points lie "
             f"{num(d['own_points_nearest_multipie_mm']['median'])} mm, median, from the nearest Multi-PIE "
             f"point), calibrated on {d['n_calibrate']} realistic scans beside the 68-point convention and "
             f"tested leave-one-out and on {d['n_test']} held-out scans: landmark error against the "
             "annotation (mm; DESIGN.md §4, landmark error after calibration).", ""]
    rows = [[k, trio(d["loo"][k], keys=("median", "p95", "max")),
             trio(d["held_out"][k], keys=("median", "p95", "max")), d["held_out"][k]["n"]] for k in d["loo"]]
    lines += table(["points", "leave-one-out median / p95 / max", "held out median / p95 / max", "points × scans"],
                   rows)
    lines += ["", f"Own points calibrated from their true places: {trio(d['own_calibrated_from_true_places_mm'], keys=('median', 'p95', 'max'))} mm. "
              f"Leave-one-out median, own − 68: {num(d['gap_loo_median_mm'])} mm; own − inner 51: "
              f"{num(d['gap_loo_median_vs_inner51_mm'])} mm (bar: {d['bar']}; met: {d['bar_met']})."]
    lines += source(["calibrate_own_scheme.json"], "OMP_NUM_THREADS=1 python benchmarks/calibrate.py --own-scheme "
                    "--n 20 --json benchmarks/results/calibrate_own_scheme.json")
    return lines


def colour():
    d = load("colour.json")
    st, m, b, cs = d["stage"], d["model_from_registered_scans"], d["build"], d["colour_space"]
    lines = ["## Colour", "",
             "Colour error: CIEDE2000 ΔE between the colour read for a registered vertex and the true albedo "
             "at its true place (DESIGN.md §4; below ~1 invisible, ~2 barely noticeable). Synthetic scans "
             "with per-vertex colours or a texture (the same geometry); the floor is the colour read at "
             "the true place of each reference vertex on the scan: the reading error without the "
             "correspondence error.", ""]
    lines += ["### The colour stage", "",
              f"{st['n']} {st['profile']} scans (seed {st['seed']}) per kind, failures: {len(st['failures'])}.", ""]
    rows = []
    for kind in ("vertex", "texture"):
        rows.append([kind, "all valid", trio(st[kind]), trio(st[kind + "_floor"]), num(st[kind]["n"]),
                     num(st[kind]["coloured_share_of_valid"])])
        for k, v in st[kind + "_by_resample_kind"].items():
            rows.append([kind, k, trio(v), "", num(v["n"]), ""])
    lines += table(["colours from", "vertices", "ΔE median / mean / p95", "floor median / mean / p95",
                    "vertices", "coloured share of valid"], rows)
    lines += ["", "Normalisation: the same scans re-synthesised plain, with per-scan exposure and white balance, "
              "and with baked shading (lighting), each coloured with each normalisation on the same "
              "registration, ΔE:", ""]
    lines += table(["lighting / normalisation", "ΔE median / mean / p95"],
                   [[k, trio(v)] for k, v in st["normalisation_on_vertex_scans"].items()])
    c = st["cost_cpu_seconds_median"]
    lines += ["", f"CPU seconds per scan (median): registration {num(c['register_cpu'])}, reading the colour "
              f"{num(c['read_colour_cpu'])}, the colour stage {num(c['stage_cpu'], 3)}; reading + the stage against "
              f"the registration, median over scans: {num(100 * c['colour_share_of_registration'], 0)}%.", ""]
    lines += ["### The colour model", "",
              f"Generalisation (held-out ΔE) of the colour model, {cs['n_components']} components per region: "
              f"{cs['train']} training / {cs['test']} held-out identities' true albedo (exact correspondence), "
              f"and {m['train']} / {m['test']} registered coloured scans; beside it the mean colour's ΔE.", ""]
    rows = [[f"exact correspondence ({cs['train']} / {cs['test']})", sp, trio(v["generalisation"]),
             trio(v["mean_colour"])] for sp, v in cs["spaces"].items()]
    rows += [[f"registered scans ({m['train']} / {m['test']})", sp, trio(m[sp]["generalisation"]),
              trio(m[sp]["mean_colour"])] for sp in ("lab", "linear") if sp in m]
    lines += table(["faces", "colour space", "generalisation ΔE median / mean / p95",
                    "mean colour ΔE median / mean / p95"], rows)
    sh = b["colour_seconds_share_of_registration"]
    lines += ["", f"A build of {b['n_scans']} scans ({len(b['failed'])} failed, {len(b['partial'])} with a colour "
              f"failure, {b['colour_model_scans']} in the colour model): the colour stage's share of the "
              "registration's seconds median " + ", ".join(f"{k} {num(100 * v['median'], 1)}% (max {num(100 * v['max'], 1)}%)"
                                                for k, v in sh.items()) +
              f"; the store grew by {num(100 * b['store_growth'], 1)}% ({num(b['colour_bytes'] / 1e6, 2)} MB of "
              f"colour), the colour model {num(b['colour_model_bytes'] / 1e6, 2)} MB beside the shape model's "
              f"{num(b['shape_model_bytes'] / 1e6, 2)} MB."]
    bd = d.get("build_distributed")
    if bd:
        lines += ["", f"The same build on a local Dask cluster of 2 workers (`--build-scheduler distributed`): "
                  "the colour stage's share median " + ", ".join(
                      f"{k} {num(100 * v['median'], 1)}% (max {num(100 * v['max'], 1)}%; "
                      f"{v['in_another_process_than_cleanup']} of {v['n']} in another worker than cleanup's)"
                      for k, v in bd["colour_seconds_share_of_registration"].items()) +
                  ". A textured scan coloured in another worker than cleanup's parses its OBJ again "
                  "(the in-process cache of the parse misses): that is the max."]
    fr = d.get("fit_repair")
    if fr:
        lines += ["", "### `mfm fit` and `mfm repair` in colour", "",
                  f"A colour model ({fr['space']}, {fr['components']} components per region) from a build of "
                  f"{fr['train']} coloured realistic scans; held-out scans through the real commands: "
                  "`mfm fit` on full realistic scans (half per-vertex PLY, half textured OBJ), ΔE over all "
                  "reference vertices; `mfm repair` on partial scans (partial / half / lower / upper), ΔE "
                  "over the part the scan does not measure. Ratio = the output's median ΔE / the mean "
                  "colour's, per scan; median (max) over scans; bars "
                  f"fit ≤ {fr['bars']['fit']}, repair ≤ {fr['bars']['repair']}.", ""]
        rows = [[f"`mfm {k}`", f"{fr[k]['n'] - fr[k]['n_failed']} / {fr[k]['n']}",
                 num(fr[k]["median_de"]), num(fr[k]["median_mean_colour_de"]),
                 f"{num(fr[k]['median_ratio'], 3)} ({num(fr[k]['max_ratio'], 3)})",
                 "yes" if fr[k].get("met") else "no"] for k in ("fit", "repair")]
        lines += table(["command", "scans done", "ΔE median (median of scans)", "mean colour's ΔE",
                        "ratio median (max)", "bar met"], rows)
        if fr["fit"].get("median_unmeasured_ratio") is not None:
            lines += ["", "`mfm fit` on the part the full scans do not measure (the model's colour): ratio "
                      f"median {num(fr['fit']['median_unmeasured_ratio'], 3)}."]
    lines += source(["colour.json"], "python benchmarks/colour.py --n 10 --model-n 40 --build-n 6 "
                    "--fitrep 40 10 12 --out benchmarks/results/colour.json; the same with --skip-stage "
                    "--skip-space --build-n 6 --build-scheduler distributed")
    return lines


def colour_real():
    d = load("colour_fran.json")
    lines = ["## Colour on a real textured scan", "",
             "The Cyberware scan in `tests/data/fran-cyberware/` (OBJ + MTL + PNG) registered and coloured "
             "from its own texture through the map-back; the picture is checked by eye "
             "([colour_fran.png](../benchmarks/results/colour_fran.png)).", ""]
    lines += table(["scan points", "valid registered vertices", "coloured", "unmatched", "on a texture seam",
                    "landmark residual median (mm)"],
                   [[num(d["n_points"]), num(d["valid"]), num(d["coloured"]), d["n_unmatched"], d["n_seam"],
                     num(d["landmark_residual_median"])]])
    lines += source(["colour_fran.json"], "python benchmarks/colour_real.py --out benchmarks/results/colour_fran.png "
                    "(writes colour_fran.json beside the picture)")
    return lines

def store_identity():
    d = load("store_identity.json")
    lines = ["## Two checkouts, the same store", "",
             f"One database of {d['realistic']} realistic and {d['hard']} hard scans built by two checkouts of "
             "mfm, the two stores compared array for array (`tools/compare_stores.py`): the check of a change "
             "that must change nothing." + (f" The run's note: {d['note']}." if d.get("note") else ""), ""]
    lines += table(["build", "checkout", "its summary line"],
                   [[k, v["checkout"], v["summary"]] for k, v in d["builds"].items()])
    lines += ["", f"Identical: {d['identical']} ({d['compare']})" +
              (f"; differences: {', '.join(map(str, d['differences']))}" if d["differences"] else "") + "."]
    lines += source(["store_identity.json"], d["command"])
    return lines


SECTIONS = (registration, landmarks, robustness, hard_poses, scale, store_scale, build_bench, model, repair, template,
            calibrate_own, colour, colour_real, store_identity, prior)


def benchmarks_md():
    bodies = [s() for s in SECTIONS]
    lines = ["# Measured figures", "",
             "<!-- generated by `python tools/benchmarks_doc.py` from benchmarks/results/*.json: "
             "do not edit by hand -->", "",
             "Every number on this page is rendered from one JSON file in `benchmarks/results/`, named under "
             "its table with the command that writes it (run from the repository root). Figures are defined "
             "in [DESIGN.md §4](DESIGN.md#4-figures-the-same-definitions-everywhere); the synthetic databases "
             "have exact ground truth (`data_synth`). Reference machine: 2 cores, 24 GiB, shared with other "
             "jobs: CPU seconds are fairer than wall seconds, and two codes are compared only within one "
             "file (measured one after the other). To update a figure: re-run its benchmark, then "
             "`python tools/benchmarks_doc.py`.", "", "Contents: " + ", ".join(
                 f"[{b[0][3:]}](#{_anchor(b[0][3:])})" for b in bodies) + ".", ""]
    for b in bodies:
        lines += b
    lines += ["## Benchmarks without a results file", "",
              "`benchmarks/synth.py` (time of `mfm synth`), `benchmarks/calibrate.py` without `--own-scheme` "
              "(landmark calibration on a simulated convention), `benchmarks/qc_flags.py` (precision / recall of failed and flagged on "
              "injected bad scans), `benchmarks/nearest.py` (k-d tree libraries), `benchmarks/cleanup.py`, "
              "`benchmarks/peers.py`: run them to get their figures (each prints a table and JSON); none is "
              "kept in `benchmarks/results/` yet, so none is quoted here.", ""]
    return "\n".join(lines).rstrip() + "\n"


def _anchor(title):
    keep = "".join(c for c in title.lower() if c.isalnum() or c in " -_")
    return keep.replace(" ", "-")


def summary_table():
    """The README's table of the main figures, each linked to its section of docs/benchmarks.md."""
    reg_all = load("registration_v10_realistic.json")["results"]["realistic"]
    reg = reg_all["methods"]["default"]
    lm11 = load("landmarks_v11.json")["v11"]["results"]
    rob = load("robustness_v11_150.json")
    sc = {s["size"]: s for s in scale_rows(load("scale_native_final.json"))}
    dense, small = sc[max(sc)], sc[min(sc)]
    st = {(r["backend"], r["n"]): r for r in load("store_scale_local.json")}[("local", 10000)]
    s3 = load("store_scale_s3.json")[0]
    pb = load("pipeline.json")
    ev = load("evaluate_realistic200.json")
    i5 = ev["c"].index(5)
    ig = ev["global"]["components"].index(25)
    rp = {p["profile"]: p for p in load("repair_control.json")["profiles"]}
    si = load("store_identity.json")
    col = load("colour.json")
    tpl = load("template.json")
    tp = tpl["ratio"]
    link = lambda t: f"[{t}](docs/benchmarks.md#{_anchor(t)})"              # noqa: E731
    rows = [
        [f"registration, {reg_all['n']} realistic scans", "inner-51 landmark error median / p95",
         f"{num(reg['landmarks_inner51']['median'])} / {num(reg['landmarks_inner51']['p95'])} mm",
         link("Registration")],
        ["", "correspondence error median / p95; coverage",
         f"{num(reg['correspondence']['median'])} / {num(reg['correspondence']['p95'])} mm; "
         f"{num(reg['coverage']['median'], 3)}", link("Registration")],
        ["landmarks v11, " + " + ".join(f"{r['n_scans']} {r['profile']}" for r in lm11), "inner-51 median",
         " / ".join(f"{num(r['inner51']['median'])} mm" for r in lm11), link("Landmark stage alone")],
        [f"{rob['scans']} good realistic scans", "failed; inner-51 median per scan: median / worst",
         f"{rob['failed']}; {num(rob['lm51_median_of_scans']['median'])} / "
         f"{num(rob['lm51_median_of_scans']['max'])} mm", link("Robustness on good scans")],
        ["one scan, cleanup → resample", "CPU s of a 35k scan; a 1.5M one (× 35k); peak memory",
         f"{num(small['cpu'])} s; {num(dense['cpu'])} s ({num(dense['x'])}×); {num(dense['rss'], 0)} MB",
         link("Scans of any size")],
        [f"build of {pb['n']} scans", "1 → 2 workers; no-op rebuild",
         f"{num(pb['build_w1']['seconds'], 0)} → {num(pb['build_w2']['seconds'], 0)} s; "
         f"{num(pb['noop']['seconds'], 1)} s", link("The build (`mfm build`, registration part)")],
        ["store of 10,000 scans", "no-op `mfm build`; `mfm status`; on S3 (10 ms per request)",
         f"{num(st['noop'], 1)} s; {num(st['status'], 1)} s; {num(s3['noop'], 1)} s, {s3['noop_requests']} requests",
         link("Databases of many scans")],
        ["model of 200 realistic scans", "G / S regional 5×5 vs global 25; C",
         f"{num(ev['regional']['G'][i5])} / {num(ev['regional']['S'][i5])} vs {num(ev['global']['G'][ig])} / "
         f"{num(ev['global']['S'][ig])} mm; {num(ev['regional']['C'][i5])} vs {num(ev['global']['C'][ig])}",
         link("The model")],
        ["`mfm repair`, `mfm fit`", "surface RMS / aligned mean face: half, upper; fit of full scans",
         f"{num(rp['half']['ratio_mean'])}, {num(rp['upper']['ratio_mean'])}; {num(rp['realistic']['ratio_mean'])}",
         link("Fit and repair on defective scans")],
        [f"colour stage, {col['stage']['n']} realistic scans", "ΔE median / p95: per-vertex colours; texture",
         f"{num(col['stage']['vertex']['median'])} / {num(col['stage']['vertex']['p95'])}; "
         f"{num(col['stage']['texture']['median'])} / {num(col['stage']['texture']['p95'])}", link("Colour")],
        ["`mfm fit` / `mfm repair` colour, held-out scans", "ΔE / the mean colour's: fit; repair's missing part",
         f"{num(col['fit_repair']['fit']['median_ratio'])}; {num(col['fit_repair']['repair']['median_ratio'])}",
         link("`mfm fit` and `mfm repair` in colour")],
        [f"the same database built by two checkouts ({si['realistic']} + {si['hard']} scans)",
         "stores compared array for array", ("identical" if si["identical"] else "different") +
         f" ({si['compare'].split(';')[0]})", link("Two checkouts, the same store")],
        [f"own template ({num(tpl['template']['n_vertices'])} vertices)", "inner-51 median / p95, × the built-in",
         f"{num(tp['inner51_median'])} / {num(tp['inner51_p95'])}", link("Your own template")],
    ]
    return "\n".join(table(["what", "figure", "measured", "details"], rows))


def readme_with_summary(text):
    if BEGIN not in text or END not in text:
        raise SystemExit(f"README.md has no {BEGIN} ... {END} block")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return head + BEGIN + "\n" + summary_table() + "\n" + END + tail


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true",
                    help="exit 1 if docs/benchmarks.md or the README's table differ from the JSON")
    a = ap.parse_args(argv)
    with open(README) as fh:
        readme = fh.read()
    want = {DOC: benchmarks_md(), README: readme_with_summary(readme)}
    stale = []
    for path, text in want.items():
        have = open(path).read() if os.path.exists(path) else None
        if have != text:
            stale.append(os.path.relpath(path, ROOT))
            if not a.check:
                with open(path, "w") as fh:
                    fh.write(text)
    others = sorted(set(f for f in os.listdir(RESULTS) if f.endswith(".json")) - LOADED)
    if others:
        print("not rendered (no section in tools/benchmarks_doc.py yet): " + ", ".join(others))
    if a.check:
        if stale:
            print("out of date (run python tools/benchmarks_doc.py): " + ", ".join(stale))
            return 1
        print("docs/benchmarks.md and the README's table match benchmarks/results/*.json")
        return 0
    print("wrote " + (", ".join(stale) if stale else "nothing (up to date)"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
