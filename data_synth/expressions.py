"""Synthetic databases of subjects × expressions with exact truth (DESIGN.md §2.9, §3;
issue 28 item 6).

Every subject has one identity w ~ N(0, I_100) shared by all its scans; each of its
scans is a :func:`data_synth.database.make_scan` of that identity with one labelled
expression made of the ICT expression blendshapes (the truth of the expression model)
at a random intensity, its own random pose, scanner frame and defects. The truth npz of
every scan also holds the subject's true neutral face in that scan's frame
(``neutral_vertices`` (6706, 3), ``neutral_surface_vertices`` (11248, 3); the triangles are
``surface_faces``), the label, the intensity and the subject.

Labels (:data:`EXPRESSIONS`): ``neutral``; ``smile`` (mouthSmile L/R with a little
cheekSquint, intensity 0.5–1); ``open`` (jawOpen: the inner lips 8–20 mm apart);
``brows`` (browInnerUp and browOuterUp L/R, raised 0.5–1); ``closed`` (eyeBlink L/R,
0.8–1). Each blendshape of a recipe gets its own ±15% jitter (faces are not symmetric).

``write_expression_database(out, subjects, expressions)`` writes OUT/scans/<id>.ply,
OUT/truth/<id>.npz, OUT/manifest.csv and OUT/metadata.csv (``scan_id,subject,expression``,
the catalog's ``database: metadata:``). Scan ids: ``s0007_smile``.
"""
import os
from dataclasses import replace

import numpy as np

from .database import _profile, make_scan, run_jobs, save_npz
from .face import N_REF, N_EXPRESSION, apply_pose, load_ict, neutral_face
from .ply import write_ply

#: label -> (ICT blendshape -> weight at intensity 1, intensity range (lo, hi))
EXPRESSIONS = {
    "neutral": ({}, (0.0, 0.0)),
    "smile": ({"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "cheekSquint_L": 0.3,
               "cheekSquint_R": 0.3}, (0.5, 1.0)),
    # jawOpen 1.0 opens the inner lips (landmarks 62-66) by 38 mm: 0.53 -> 20 mm
    "open": ({"jawOpen": 0.53}, (0.4, 1.0)),
    "brows": ({"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 0.8,
               "browOuterUp_R": 0.8}, (0.5, 1.0)),
    "closed": ({"eyeBlink_L": 1.0, "eyeBlink_R": 1.0}, (0.8, 1.0)),
}
DEFAULT_EXPRESSIONS = ("neutral", "smile", "open", "brows")
JITTER = 0.15
_SALT = 0x6578_7072        # 'expr': the streams of this module, apart from database.py's


def check_labels(expressions):
    """The labels as a tuple (a comma-separated string or a sequence); ValueError when
    one is unknown, repeated, or ``neutral`` is missing."""
    labels = (tuple(e.strip() for e in expressions.split(",") if e.strip())
              if isinstance(expressions, str) else tuple(expressions))
    bad = [e for e in labels if e not in EXPRESSIONS]
    if bad:
        raise ValueError(f"unknown expression(s) {', '.join(bad)} (use {', '.join(EXPRESSIONS)})")
    if len(set(labels)) != len(labels):
        raise ValueError("an expression is listed twice")
    if "neutral" not in labels:
        raise ValueError("the expressions must include neutral (every subject's truth)")
    return labels


def expression_weights(label, rng):
    """ICT blendshape weights (53,) of ``label`` at a random intensity, and the intensity."""
    recipe, (lo, hi) = EXPRESSIONS[label]
    names = [str(n) for n in load_ict()["expression_names"]]
    w = np.zeros(N_EXPRESSION)
    t = float(rng.uniform(lo, hi)) if hi > 0 else 0.0
    for name, base in recipe.items():
        w[names.index(name)] = t * base * rng.uniform(1.0 - JITTER, 1.0 + JITTER)
    return w, t


def subject_identity(seed, subject):
    """The identity weights (100,) of subject ``subject`` of a database made with ``seed``."""
    ss = np.random.SeedSequence([int(seed), int(subject), _SALT])
    return np.random.default_rng(ss).standard_normal(100)


def _scan_rng(seed, subject, label):
    code = list(EXPRESSIONS).index(label)
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(subject), code, _SALT]))


def scan_id(subject, label):
    """Scan id, e.g. ``s0007_smile``."""
    return f"s{int(subject):04d}_{label}"


ID_PATTERN = r"(?P<subject>s\d+)_(?P<expression>[a-z]+)"


def make_expression_scan(seed, subject, label, profile="realistic"):
    """One scan of a subject with a labelled expression: a :class:`data_synth.Scan` whose
    truth also has neutral_vertices (6706, 3), neutral_surface_vertices (11248, 3) (the
    subject's neutral face in this scan's frame), label, intensity, subject."""
    rng = _scan_rng(seed, subject, label)
    w, t = expression_weights(label, rng)
    scan_seed = int(rng.integers(0, 2 ** 31 - 1))
    identity = subject_identity(seed, subject)
    s = make_scan(scan_seed, profile, identity=identity, expression=w)
    neutral = apply_pose(s.truth["pose"], neutral_face(identity))
    s.truth.update(neutral_vertices=neutral[:N_REF], neutral_surface_vertices=neutral,
                   label=label, intensity=t, subject=int(subject))
    s.meta.update(label=label, subject=int(subject), intensity=t)
    return s


def _write_one(args):
    out, seed, subject, label, profile, points = args
    spec = _profile(profile) if points is None else replace(_profile(profile),
                                                           target_points=int(points))
    s = make_expression_scan(seed, subject, label, spec)
    sid = scan_id(subject, label)
    write_ply(os.path.join(out, "scans", f"{sid}.ply"), s.vertices, s.faces,
              comment=f"mfm data_synth {sid} profile={profile} expression={label} units=mm")
    save_npz(os.path.join(out, "truth", f"{sid}.npz"),
             {k: v for k, v in s.truth.items() if k != "surface_faces"})
    return dict(scan_id=sid, file=f"scans/{sid}.ply", truth=f"truth/{sid}.npz",
                profile=profile, subject=f"s{int(subject):04d}", expression=label,
                intensity=round(s.meta["intensity"], 4), seed=s.meta["seed"],
                defects=s.meta["defects"], n_vertices=s.meta["n_vertices"],
                n_faces=s.meta["n_faces"])


def write_expression_database(out, subjects, expressions=DEFAULT_EXPRESSIONS, seed=0,
                              profile="realistic", progress=True, workers=1, points=None):
    """Write ``subjects`` × ``expressions`` scans with their truth, a manifest and the
    metadata CSV (``OUT/metadata.csv``: scan_id,subject,expression).

    Parameters
    ----------
    out : str or PathLike
    subjects : int >= 1
    expressions : sequence of labels or a comma-separated string (with ``neutral``)
    seed : int >= 0;  profile : a :data:`data_synth.PROFILES` key (its random mild
        expressions are replaced by the label's)
    workers : int (processes);  points : int, optional (ray hits per scan)

    Returns
    -------
    pandas.DataFrame: the manifest (scan_id, file, truth, profile, subject, expression,
    intensity, seed, defects, n_vertices, n_faces).
    """
    import sys

    import pandas as pd
    from tqdm import tqdm

    labels = check_labels(expressions)
    _profile(profile)
    if isinstance(subjects, bool) or not isinstance(subjects, (int, np.integer)) or subjects < 1:
        raise ValueError(f"subjects must be an integer >= 1, got {subjects!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    out = os.fspath(out)
    for sub in ("scans", "truth"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    jobs = [(out, int(seed), i, e, profile, points) for i in range(int(subjects)) for e in labels]
    bar = tqdm(total=len(jobs), desc=f"synth {profile} expressions", unit="scan",
               file=sys.stderr, disable=not progress, mininterval=5.0)
    rows = run_jobs(_write_one, jobs, workers, bar, chunksize=2)
    manifest = pd.DataFrame(rows)
    manifest.to_csv(os.path.join(out, "manifest.csv"), index=False)
    manifest[["scan_id", "subject", "expression"]].to_csv(os.path.join(out, "metadata.csv"),
                                                          index=False)
    return manifest
