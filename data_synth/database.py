"""Synthetic scans with exact ground truth, and databases of them on disk.

A scan is made as in DESIGN.md §3: identity w ~ N(0, I_100), optional mild
expression, a random pose, a virtual range scan of the posed ICT face/head/neck
surface (:mod:`data_synth.scanner`), then defects (:mod:`data_synth.defects`).
Everything is drawn from ``numpy.random.default_rng(seed)``: the same seed and
profile give the same scan, bit for bit.
"""
import io
import json
import os
import zipfile
from dataclasses import dataclass, field, replace

import numpy as np

from . import albedo as A
from . import defects as D
from .ply import write_ply
from .face import N_REF, apply_pose, load_ict, neutral_face, pose_matrix
from .population import KINDS, beyond_face, population_rng
from .scanner import range_scan

COVER_DISTANCE = 1.5   # mm: a reference vertex is covered when scan surface is this close
SHARED_TRUTH = ("surface_faces",)   # truth arrays equal for every scan: not written per scan


@dataclass(frozen=True)
class Profile:
    """Parameters of a scan profile (angles in degrees, lengths in mm)."""

    name: str
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    scale: float = 0.0                 # scale drawn from 1 +- scale
    translation: float = 0.0           # each axis uniform in +- translation
    noise: float = 0.2                 # range noise sigma along the ray
    target_points: int = 35000         # ray hits wanted before defects
    holes: tuple = (0, 0)              # number of hole blobs, inclusive range
    hole_radius: tuple = (4.0, 12.0)
    dropout: dict = field(default_factory=dict)   # dark area -> probability
    spikes: float = 0.0                # fraction of vertices
    spike_length: tuple = (3.0, 10.0)
    fragments: tuple = (0, 0)
    fragment_size: tuple = (4, 10)     # grid vertices per side
    expression_prob: float = 0.0
    expression_count: tuple = (1, 3)
    expression_weight: tuple = (0.1, 0.5)
    missing: tuple = (0.0, 0.0)        # fraction of face hits missing in total (occlusion tops up)
    cut: str = ""                      # '', 'partial', 'half', 'lower', 'upper' (defects.region_cut)
    cut_keep: tuple = (0.20, 0.30)     # 'partial': fraction of the reference vertices kept
    corrupt: float = 0.0               # fraction of the face measured wrongly
    corrupt_height: float = 8.0        # largest smooth bump along the ray, mm
    corrupt_noise: float = 1.5         # extra range noise sigma on the corrupted part, mm
    corrupt_bumps: tuple = (20, 30)    # number of bumps, inclusive range
    population: str = "ict"            # 'ict', 'beyond' or 'beyond:KIND+KIND' (data_synth.population)


PROFILES = {
    "clean": Profile("clean", noise=0.1, target_points=35700),
    "realistic": Profile(
        "realistic", yaw=30, pitch=15, roll=10, translation=500, noise=0.2,
        target_points=36500, holes=(2, 5), dropout=dict(eye=0.6, brow=0.4, nostril=0.5),
        spikes=0.005, fragments=(1, 3), expression_prob=0.4),
    "hard": Profile(
        "hard", yaw=45, pitch=20, roll=20, scale=0.15, translation=500, noise=0.3,
        target_points=40000, holes=(3, 6), hole_radius=(6.0, 16.0),
        dropout=dict(eye=0.9, brow=0.7, nostril=0.8), spikes=0.02, spike_length=(3.0, 25.0),
        fragments=(2, 5), fragment_size=(5, 14), expression_prob=0.5,
        expression_weight=(0.1, 0.6), missing=(0.1, 0.28)),
}
# defect profiles for fit/repair tests and benchmarks: the realistic scan (pose, noise,
# holes, drop-outs, spikes, fragments) with part of the face cut away or measured wrongly
for _name in D.CUT_REGIONS:
    PROFILES[_name] = replace(PROFILES["realistic"], name=_name, cut=_name)
PROFILES["corrupt"] = replace(PROFILES["realistic"], name="corrupt", corrupt=0.8)
# hard poses (issue 29): the realistic scan with the face turned up to +-60 degrees yaw and
# +-25 degrees pitch and roll from the scanner (the far cheek and side of the nose unseen)
PROFILES["turned"] = replace(PROFILES["realistic"], name="turned", yaw=60, pitch=25, roll=25)
# other populations (issue 29): realistic scans of faces beyond the ICT model's span
PROFILES["beyond"] = replace(PROFILES["realistic"], name="beyond", population="beyond")
for _kind in KINDS:       # one deformation each (benchmarks/calibrate.py --profile beyond-scaled)
    PROFILES[f"beyond-{_kind}"] = replace(PROFILES["beyond"], name=f"beyond-{_kind}",
                                          population=f"beyond:{_kind}")
del _kind
del _name

COLOUR_KINDS = ("vertex", "texture")


@dataclass(frozen=True)
class ColourSpec:
    """How a synthetic scan records colour (:mod:`data_synth.albedo`).

    Attributes
    ----------
    kind : str
        ``vertex`` (PLY with per-vertex sRGB colours) or ``texture`` (OBJ + MTL +
        PNG with a UV atlas, :mod:`data_synth.texture`).
    exposure : float
        Per-scan exposure spread: gain 2**U(-exposure, exposure) (0 = none).
    white_balance : float
        Per-channel gain spread U(-w, w) (0 = none).
    shading : bool
        Bake a Lambert shading (a light near the viewpoint) into the colours.
    bits : int
        8 or 16 bits per channel (PLY uchar / ushort; PNG 8 or 16-bit).
    texels_per_step : float
        Texture texels per range-grid step (``texture``).
    charts : int
        Atlas charts (``texture``): vertical strips of the range grid.
    """

    kind: str = "vertex"
    exposure: float = 0.0
    white_balance: float = 0.0
    shading: bool = False
    bits: int = 8
    texels_per_step: float = 2.0
    charts: int = 3

    def __post_init__(self):
        if self.kind not in COLOUR_KINDS:
            raise ValueError(f"colour kind must be one of {', '.join(COLOUR_KINDS)}, "
                             f"got {self.kind!r}")
        if self.bits not in (8, 16):
            raise ValueError(f"colour bits must be 8 or 16, got {self.bits!r}")
        if self.kind == "texture" and self.bits != 8:
            raise ValueError("textures are written with 8 bits per channel (16-bit: per-vertex "
                             "colours only)")
        if not (self.exposure >= 0 and self.white_balance >= 0 and self.texels_per_step > 0
                and self.charts >= 1):
            raise ValueError("colour exposure/white_balance must be >= 0, texels_per_step > 0, "
                             "charts >= 1")


def _colour_spec(colour):
    if colour is None or isinstance(colour, ColourSpec):
        return colour
    if isinstance(colour, str):
        return ColourSpec(kind=colour)
    return ColourSpec(**dict(colour))


@dataclass
class Scan:
    """One synthetic scan.

    Attributes
    ----------
    vertices : (n, 3) float64
        Scan vertices in the scanner frame, mm (float32-representable, so a
        PLY round trip is exact).
    faces : (m, 3) int64
    truth : dict
        ``reference_vertices`` (6706, 3) true places of the reference vertices
        in the scan frame; ``landmarks`` (68, 3); ``covered`` (6706,) bool
        (scan surface within 1.5 mm, spikes, fragments and corrupted hits
        excluded); ``measured`` (6706,) bool (the scan measures the vertex
        correctly: covered and not in the corrupted part of the face);
        ``surface_vertices`` (11248, 3) the true surface the scanner saw (posed
        ICT face, head and neck, scan frame; ``[:6706]`` is ``reference_vertices``)
        and ``surface_faces`` (22288, 3) int its triangles (the same read-only
        array for every scan; not written per scan, :func:`load_truth` adds it);
        ``identity`` (100,); ``expression`` (53,); ``pose`` (4, 4) neutral
        frame -> scan frame (x' = s R x + t); ``units`` ``'mm'``;
        ``vertex_kind`` (n,) int8 (0 surface, 1 spike, 2 fragment, 3 corrupted);
        ``viewpoint`` (3,) the scanner position; ``defects`` JSON string. With
        colour (``make_scan(..., colour=...)``) also: ``reference_colour`` (6706, 3)
        the true sRGB albedo in [0, 1] on the reference vertices; ``colour_gain``
        (3,) the scan's exposure x white balance; ``colour_light`` (3,) the baked
        light direction (zeros: no shading).
    colour : dict or None
        Only with colour: ``linear`` (n, 3) the recorded linear RGB per vertex
        (before encoding), ``grid`` (n, 2) range-grid place (-1: fragment),
        ``spec`` the :class:`ColourSpec`.
    meta : dict
        ``profile``, ``seed``, ``n_vertices``, ``n_faces``, ``defects`` (one-line summary).
    """

    vertices: np.ndarray
    faces: np.ndarray
    truth: dict
    meta: dict
    colour: dict = None


def _profile(profile):
    if isinstance(profile, Profile):
        return profile
    try:
        return PROFILES[profile]
    except (KeyError, TypeError):
        raise ValueError(f"unknown profile {profile!r} (use one of {', '.join(PROFILES)})")


def make_scan(seed: int, profile: str = "realistic", colour=None, identity=None,
              expression=None) -> Scan:
    """Make one synthetic scan with its ground truth.

    Parameters
    ----------
    seed : int
        Non-negative; the same (seed, profile) gives the same scan.
    profile : str (a key of :data:`PROFILES`) or Profile
    colour : ColourSpec, str ('vertex' / 'texture'), dict, or None
        Also make the scan's colours and the true albedo (their own random
        stream: the geometry is the same with or without colour).
    identity : (100,) float, optional
        The identity weights instead of the drawn ones (a subject scanned several
        times, :mod:`data_synth.expressions`); the random stream is drawn as without it.
    expression : (53,) float, optional
        The expression weights instead of the profile's random mild expression.

    Returns
    -------
    Scan
    """
    spec = _profile(profile)
    cspec = _colour_spec(colour)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    ict = load_ict()
    src_faces = ict["faces"]

    given_identity, given_expression = identity, expression
    identity = rng.standard_normal(100)
    expression = np.zeros(53)
    if rng.random() < spec.expression_prob:
        k = int(rng.integers(spec.expression_count[0], spec.expression_count[1] + 1))
        ids = rng.choice(53, size=k, replace=False)
        expression[ids] = rng.uniform(*spec.expression_weight, size=k)
    if given_identity is not None:
        identity = np.array(given_identity, np.float64).reshape(100)
    if given_expression is not None:
        expression = np.array(given_expression, np.float64).reshape(53)

    yaw, pitch, roll = (rng.uniform(-a, a) if a else 0.0
                        for a in (spec.yaw, spec.pitch, spec.roll))
    scale = 1.0 + (rng.uniform(-spec.scale, spec.scale) if spec.scale else 0.0)
    t = rng.uniform(-spec.translation, spec.translation, 3) if spec.translation else np.zeros(3)
    pose = pose_matrix(yaw, pitch, roll, scale, t)
    population = None
    if spec.population.startswith("beyond"):   # its own random stream: nothing else changes
        kinds = tuple(k for k in spec.population.partition(":")[2].split("+") if k) or KINDS
        neutral, population = beyond_face(identity, expression, population_rng(seed),
                                          kinds=kinds)
    else:
        neutral = neutral_face(identity, expression)
    posed = apply_pose(pose, neutral)
    viewpoint = t + [rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(700, 900)]

    raw = range_scan(posed, src_faces, viewpoint, target_points=spec.target_points)
    n = len(raw.points)
    lateral = float(np.median(raw.ranges) * raw.spacing)
    nearest_src = src_faces[raw.triangle, raw.barycentric.argmax(1)]
    face_hit = nearest_src < N_REF
    record = [] if population is None else [dict(kind="population", **population)]
    remove = np.zeros(n, bool)
    corrupted_ref = np.zeros(N_REF, bool)

    # --- defect profiles: part of the face cut away, or measured wrongly ---
    if spec.cut:
        visible = np.zeros(N_REF, bool)
        hit_corners = src_faces[raw.triangle].ravel()
        visible[hit_corners[hit_corners < N_REF]] = True
        cut, rec = D.region_cut(spec.cut, neutral, ict["landmarks"], rng,
                                keep_range=spec.cut_keep, n_ref=N_REF, visible=visible)
        remove |= cut[nearest_src]
        record.append(rec)
    if spec.corrupt > 0:
        corrupted_ref = ~D.clean_blobs(neutral[:N_REF], 1.0 - spec.corrupt, rng)
        nb = int(rng.integers(spec.corrupt_bumps[0], spec.corrupt_bumps[1] + 1))
        bump_centres = neutral[rng.choice(np.flatnonzero(corrupted_ref), nb, replace=False)]

    # --- missing data: dark-area drop-outs, hole blobs, occlusion (hard) ---
    drop, rec = D.dark_dropouts(raw, src_faces, spec.dropout, rng)
    remove |= drop
    record += rec
    nh = int(rng.integers(spec.holes[0], spec.holes[1] + 1))
    hole, rec = D.hole_blobs(raw.points, np.flatnonzero(face_hit & ~remove), nh, rng,
                             radius_range=tuple(r * scale for r in spec.hole_radius))
    remove |= hole
    record += rec
    if spec.missing[1] > 0:
        occ, rec = D.occlusion(raw.points, face_hit, remove, rng.uniform(*spec.missing), rng)
        remove |= occ
        record.append(rec)

    faces = raw.faces[~remove[raw.faces].any(1)]
    used = np.zeros(n, bool)
    used[faces.ravel()] = True
    remap = np.cumsum(used) - 1
    faces = remap[faces]
    pts, dirs = raw.points[used], raw.directions[used]
    src_used = nearest_src[used]
    face_frac_missing = 1.0 - (face_hit & used).sum() / max(face_hit.sum(), 1)

    # --- range noise, spikes ---
    pts = pts + dirs * rng.normal(0.0, spec.noise, (len(pts), 1))
    kind = np.zeros(len(pts), np.int8)
    if spec.corrupt > 0:
        # smooth bumps (a field over the neutral face, so they move with the face) plus
        # heavy noise, along the ray, on every hit of the corrupted part of the face
        wrong = (src_used < N_REF) & corrupted_ref[np.minimum(src_used, N_REF - 1)]
        bump = D.smooth_bumps(neutral[src_used[wrong]], bump_centres, rng,
                              height=spec.corrupt_height)
        pts[wrong] += dirs[wrong] * (bump + rng.normal(0.0, spec.corrupt_noise, wrong.sum()))[:, None]
        kind[wrong] = D.CORRUPT
        record.append(dict(kind="corrupt", fraction_of_face=round(float(corrupted_ref.mean()), 4),
                           bumps=nb, height_mm=spec.corrupt_height,
                           noise_mm=spec.corrupt_noise, hits=int(wrong.sum())))
    if spec.spikes > 0:
        si, off = D.spikes(len(pts), spec.spikes, spec.spike_length, rng)
        pts[si] += dirs[si] * off[:, None]
        kind[si] = D.SPIKE
        record.append(dict(kind="spikes", count=int(len(si)),
                           length_mm=[float(spec.spike_length[0]), float(spec.spike_length[1])]))

    # --- floating fragments ---
    nf = int(rng.integers(spec.fragments[0], spec.fragments[1] + 1))
    if nf:
        fv, ff, rec = D.fragments(pts, nf, lateral, rng, size_range=spec.fragment_size)
        faces = np.concatenate([faces, ff + len(pts)])
        pts = np.concatenate([pts, fv])
        kind = np.concatenate([kind, np.full(len(fv), D.FRAGMENT, np.int8)])
        record += rec

    vertices = pts.astype(np.float32).astype(np.float64)
    faces = faces.astype(np.int64)
    colour_out = colour_truth = None
    if cspec is not None:
        colour_out, colour_truth = _make_colour(seed, cspec, posed, src_faces, raw, used,
                                                len(vertices) - int(used.sum()))

    ref = posed[:N_REF]
    real = faces[(kind[faces] == D.SURFACE).all(1)]
    covered = D.within_distance(ref, vertices, real, COVER_DISTANCE)
    measured = covered & ~corrupted_ref
    record.append(dict(kind="noise", sigma_mm=spec.noise))
    summary = _summary(record, expression, face_frac_missing)
    truth = dict(
        reference_vertices=ref, landmarks=ref[ict["landmarks"]], covered=covered,
        measured=measured, surface_vertices=posed, surface_faces=src_faces,
        identity=identity, expression=expression, pose=pose, units="mm",
        vertex_kind=kind, viewpoint=np.asarray(viewpoint, np.float64),
        defects=json.dumps(record, sort_keys=True),
    )
    if colour_truth is not None:
        truth.update(colour_truth)
    meta = dict(profile=spec.name, seed=int(seed), n_vertices=int(len(vertices)),
                n_faces=int(len(faces)), defects=summary,
                pose=dict(yaw=round(yaw, 3), pitch=round(pitch, 3), roll=round(roll, 3),
                          scale=round(scale, 4)))
    return Scan(vertices=vertices, faces=faces, truth=truth, meta=meta, colour=colour_out)


def _make_colour(seed, cspec, posed, src_faces, raw, used, n_fragment):
    """The scan's recorded colours and the colour truth (:mod:`data_synth.albedo`)."""
    from stages.model.colour import linear_to_srgb

    rng = A.colour_rng(seed)
    traits = A.draw_traits(rng)
    alb = A.albedo_linear(traits)
    gain, light = A.draw_capture(rng, cspec.exposure, cspec.white_balance, cspec.shading)
    normals = None
    if light is not None:
        fn = np.cross(posed[src_faces[:, 1]] - posed[src_faces[:, 0]],
                      posed[src_faces[:, 2]] - posed[src_faces[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
        normals = fn[raw.triangle]
    hits = A.hit_colours(alb, src_faces, raw.triangle, raw.barycentric, gain, light, normals)
    lin = hits[used]
    grid = raw.grid[used]
    if n_fragment:
        frag = A.lab_to_linear(np.array([rng.uniform(30, 70), rng.uniform(-5, 5),
                                         rng.uniform(-5, 15)]))
        lin = np.concatenate([lin, np.tile(np.clip(frag, 0, 1), (n_fragment, 1))])
        grid = np.concatenate([grid, np.full((n_fragment, 2), -1, np.int64)])
    truth = dict(reference_colour=np.clip(linear_to_srgb(alb[:N_REF]), 0, 1),
                 colour_gain=np.broadcast_to(np.asarray(gain, np.float64), (3,)).copy(),
                 colour_light=np.zeros(3) if light is None else light)
    return dict(linear=lin, grid=grid, spec=cspec), truth


def _summary(record, expression, missing):
    count = {}
    for r in record:
        count[r["kind"]] = count.get(r["kind"], 0) + 1
    parts = [f"holes={count.get('hole', 0)}"]
    drop = [r["area"] for r in record if r["kind"] == "dropout"]
    parts.append("dropouts=" + ("+".join(drop) if drop else "none"))
    sp = [r["count"] for r in record if r["kind"] == "spikes"]
    parts.append(f"spikes={sp[0] if sp else 0}")
    parts.append(f"fragments={count.get('fragment', 0)}")
    if count.get("occlusion"):
        parts.append("occlusion=yes")
    cut = [r["region"] for r in record if r["kind"] == "cut"]
    if cut:
        parts.append(f"cut={cut[0]}")
    if count.get("corrupt"):
        parts.append("corrupt=" + str([r["fraction_of_face"] for r in record
                                        if r["kind"] == "corrupt"][0]))
    parts.append(f"face_missing={missing:.3f}")
    parts.append(f"expression={int(np.count_nonzero(expression))}")
    parts.append(f"noise={[r['sigma_mm'] for r in record if r['kind'] == 'noise'][0]}")
    return ";".join(parts)


def scan_seed(seed, index):
    """Seed of scan ``index`` of a database made with ``seed`` (independent of n)."""
    ss = np.random.SeedSequence([int(seed), int(index)])
    return int(ss.generate_state(1, np.uint32)[0])


def scan_id(profile, seed, index):
    """Database scan id, e.g. ``realistic-0-0007``."""
    return f"{profile}-{int(seed)}-{int(index):04d}"


def save_npz(path, arrays):
    """Write a compressed ``.npz`` whose bytes depend only on ``arrays`` (fixed zip timestamps)."""
    tmp = f"{os.fspath(path)}.tmp{os.getpid()}"
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())
    os.replace(tmp, path)


def _write_one(args):
    out, profile, seed, index, points = args[:5]
    cspec = args[5] if len(args) > 5 else None
    sid = scan_id(profile, seed, index)
    spec = _profile(profile) if points is None else replace(_profile(profile),
                                                           target_points=int(points))
    s = make_scan(scan_seed(seed, index), spec, colour=cspec)
    extra = "" if points is None else f" target_points={int(points)}"
    comment = f"mfm data_synth {sid} profile={profile}{extra} units=mm"
    file = f"scans/{sid}.ply"
    if cspec is None:
        write_ply(os.path.join(out, "scans", f"{sid}.ply"), s.vertices, s.faces, comment=comment)
    elif cspec.kind == "vertex":
        write_ply(os.path.join(out, "scans", f"{sid}.ply"), s.vertices, s.faces, comment=comment,
                  colours=A.encode(s.colour["linear"], cspec.bits))
    else:
        from .texture import atlas, write_obj
        from stages.model.colour import linear_to_srgb

        uv, corner, img = atlas(s.colour["grid"], s.faces, np.clip(s.colour["linear"], 0, 1),
                                charts=cspec.charts, texels_per_step=cspec.texels_per_step)
        codes = np.round(np.clip(linear_to_srgb(img), 0, 1) * 255).astype(np.uint8)
        write_obj(os.path.join(out, "scans", f"{sid}.obj"), s.vertices, s.faces, uv, corner,
                  codes, comment=comment)
        file = f"scans/{sid}.obj"
    save_npz(os.path.join(out, "truth", f"{sid}.npz"),
             {k: v for k, v in s.truth.items() if k not in SHARED_TRUTH})
    return dict(scan_id=sid, file=file, truth=f"truth/{sid}.npz",
                profile=profile, seed=s.meta["seed"], defects=s.meta["defects"],
                n_vertices=s.meta["n_vertices"], n_faces=s.meta["n_faces"])


def run_jobs(fn, jobs, workers, bar, chunksize=4):
    """``[fn(job) for job in jobs]`` in order, in ``workers`` spawned processes when
    more than one (``bar``: a tqdm bar updated per job, closed at the end)."""
    rows = []
    if workers and workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing as mp

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            for row in ex.map(fn, jobs, chunksize=chunksize):
                rows.append(row)
                bar.update()
    else:
        for job in jobs:
            rows.append(fn(job))
            bar.update()
    bar.close()
    return rows


def write_database(out, n, seed=0, profile="realistic", progress=True, workers=1,
                   points=None, colour=None):
    """Write ``n`` synthetic scans with their truth and a manifest.

    Writes ``OUT/scans/<scan_id>.ply`` (binary PLY, mm), ``OUT/truth/<scan_id>.npz``
    (the :class:`Scan` truth dict) and ``OUT/manifest.csv``. Scan i depends only
    on (seed, i, profile), not on n.

    Parameters
    ----------
    out : str or PathLike
    n : int
        Number of scans, >= 1.
    seed : int
    profile : {'clean', 'realistic', 'hard'}
    progress : bool
        Show a progress bar on stderr.
    workers : int
        Processes; 1 = in this process.
    points : int, optional
        Ray hits wanted per scan before its defects (the profile's
        ``target_points`` replaced; ~35,000 by default). 1,560,000 gives
        natively dense scans of ~1.5 M vertices, like photogrammetry's.
        The same (seed, index) gives the same face and pose at any density (its
        defects are drawn anew).
    colour : ColourSpec, str ('vertex' / 'texture'), dict, or None
        Also write colour: ``vertex`` PLY scans with per-vertex sRGB colours,
        ``texture`` OBJ scans with ``<id>.mtl`` and a ``<id>.png`` UV atlas; the
        truth then holds ``reference_colour`` (the true sRGB albedo of the
        reference vertices). The geometry is the same as without colour.

    Returns
    -------
    pandas.DataFrame
        The manifest: scan_id, file, truth, profile, seed (per scan: pass it to
        :func:`make_scan`), defects, n_vertices, n_faces.
    """
    import sys

    import pandas as pd
    from tqdm import tqdm

    _profile(profile)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    out = os.fspath(out)
    for sub in ("scans", "truth"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    if points is not None and (isinstance(points, bool) or not isinstance(points, (int, np.integer))
                               or not 100 <= points <= 20_000_000):
        raise ValueError(f"points must be an integer in [100, 20000000], got {points!r}")
    cspec = _colour_spec(colour)
    jobs = [(out, profile, int(seed), i, points) + (() if cspec is None else (cspec,))
            for i in range(int(n))]
    tty = bool(getattr(sys.stderr, "isatty", lambda: False)())
    bar = tqdm(total=len(jobs), desc=f"synth {profile}", unit="scan", file=sys.stderr,
               disable=not progress, dynamic_ncols=tty, mininterval=0.1 if tty else 5.0)
    rows = run_jobs(_write_one, jobs, workers, bar, chunksize=4)
    manifest = pd.DataFrame(rows)
    manifest.to_csv(os.path.join(out, "manifest.csv"), index=False)
    return manifest


def load_truth(path):
    """Read a truth file written by :func:`write_database`.

    Returns
    -------
    dict
        The arrays of :attr:`Scan.truth`; ``units`` as str and ``defects`` parsed
        from JSON into a list of dicts (``kind``: hole, dropout, occlusion,
        spikes, fragment, noise, cut, corrupt); ``surface_faces`` (the triangles of
        ``surface_vertices``, the same for every scan) from the package data.
    """
    with np.load(path, allow_pickle=False) as d:
        out = {k: d[k] for k in d.files}
    out["units"] = str(out["units"])
    if "defects" in out:
        out["defects"] = json.loads(str(out["defects"]))
    if "surface_vertices" in out:
        out["surface_faces"] = load_ict()["faces"]
    return out
