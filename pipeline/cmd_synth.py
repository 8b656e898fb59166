"""``mfm synth``: write a synthetic scan database with exact ground truth."""
import dataclasses
import os
import time

import click

import data_synth
from data_synth.expressions import check_labels, write_expression_database
from stages.errors import InputError

PROFILE_NAMES = ("clean", "realistic", "hard", "turned", "beyond", "partial", "half", "lower",
                 "upper", "corrupt")


def _check_out(out):
    """Create OUT/scans and OUT/truth or raise InputError (one line)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"OUT {out!r} exists and is not a folder")
    try:
        for sub in ("scans", "truth"):
            os.makedirs(os.path.join(out, sub), exist_ok=True)
        probe = os.path.join(out, f".mfm-write-test-{os.getpid()}")
        with open(probe, "wb"):
            pass
        os.remove(probe)
    except OSError as exc:
        raise InputError(f"cannot write to OUT {out!r}: {exc.strerror or exc}")


@click.command(name="synth")
@click.argument("out", type=str)
@click.option("--n", "n", type=int, default=20, show_default=True, help="Number of scans (>= 1).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Database seed (>= 0); scan i depends only on (seed, i, profile).")
@click.option("--profile", default="realistic", show_default=True,
              help="clean (frontal, noise only) | realistic (~35k points, holes, drop-outs, "
                   "spikes, fragments, pose, mild expressions) | hard (large pose, scale, "
                   "up to 30% of the face missing, heavy spikes) | turned (realistic, the face turned "
                   "up to 60 degrees yaw, 25 pitch and roll) | beyond (realistic scans of faces outside "
                   "the ICT model's span: extreme, mixed, scaled, deformed) | defect profiles, realistic "
                   "plus: partial (20-30% of the face kept), half, lower, upper (one side, mouth "
                   "and chin, or eyes and forehead missing), corrupt (80% of the face wrong).")
@click.option("--points", type=int, default=None,
              help="Ray hits per scan before its defects (default: the profile's, ~35,000). "
                   "1560000 makes natively dense scans of ~1.5 M vertices, like "
                   "photogrammetry's (about 30 s and 1.4 GB each), to try the build's "
                   "working copy on (scans above 50,000 vertices register on a decimated "
                   "copy).")
@click.option("--colour", "colour", type=click.Choice(["none", "vertex", "texture"]),
              default="none", show_default=True,
              help="Also write colour: vertex = PLY scans with per-vertex sRGB colours, texture = "
                   "OBJ scans with an MTL and a PNG texture atlas; the truth then holds the "
                   "true colour of the reference vertices (reference_colour). The geometry is "
                   "the same as without colour.")
@click.option("--exposure", type=float, default=0.0, show_default=True,
              help="With --colour: per-scan exposure spread, gain 2**U(-e, e).")
@click.option("--white-balance", "white_balance", type=float, default=0.0, show_default=True,
              help="With --colour: per-channel gain spread U(-w, w).")
@click.option("--shading/--no-shading", default=False, show_default=True,
              help="With --colour: bake a Lambert shading into the colours.")
@click.option("--colour-bits", "colour_bits", type=click.Choice(["8", "16"]), default="8",
              show_default=True, help="With --colour vertex: 8 or 16 bits per channel.")
@click.option("--preview", "preview", type=click.Path(dir_okay=False), default=None,
              help="Also write a PNG of the first few scans with their true landmarks.")
@click.option("--subjects", type=int, default=None,
              help="Write a database of SUBJECTS people x --expressions instead of --n "
                   "independent scans: each subject's identity shared by its scans, its true "
                   "neutral face in every scan's truth, OUT/metadata.csv (scan_id,subject,"
                   "expression) for the catalog's database.metadata.")
@click.option("--expressions", default="neutral,smile,open,brows", show_default=True,
              help="With --subjects: the labels (neutral, smile, open (mouth open up to 20 mm), "
                   "brows (raised), closed (eyes)), ICT blendshapes at random intensities.")
@click.option("--workers", type=int, default=1, show_default=True,
              help="Processes to use (1 = this process).")
@click.option("--progress/--no-progress", default=True, show_default=True,
              help="Show a progress bar on stderr.")
def command(out, n, seed, profile, points, colour, exposure, white_balance, shading, colour_bits,
            preview, subjects, expressions, workers, progress):
    """Write a synthetic scan database to OUT: OUT/scans/<id>.ply (binary PLY, mm),
    OUT/truth/<id>.npz (true reference vertices, landmarks, coverage, identity,
    expression, pose, defects) and OUT/manifest.csv.

    Scans come from a virtual range scanner (a grid of rays cast at the posed ICT
    face/head/neck surface), so their topology is unrelated to the reference."""
    if profile not in PROFILE_NAMES:
        raise InputError(f"unknown profile {profile!r} (use one of {', '.join(PROFILE_NAMES)})")
    if n < 1:
        raise InputError(f"--n must be at least 1, got {n}")
    if seed < 0:
        raise InputError(f"--seed must be >= 0, got {seed}")
    if points is not None and not 100 <= points <= 20_000_000:
        raise InputError(f"--points must be in [100, 20000000], got {points}")
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    if preview:
        pdir = os.path.dirname(os.path.abspath(preview))
        if not os.path.isdir(pdir) or not os.access(pdir, os.W_OK):
            raise InputError(f"cannot write the preview {preview!r}: folder missing or not writable")
    cspec = None
    if colour != "none":
        try:
            cspec = data_synth.ColourSpec(kind=colour, exposure=exposure,
                                          white_balance=white_balance, shading=shading,
                                          bits=int(colour_bits))
        except ValueError as exc:
            raise InputError(str(exc))
    elif exposure or white_balance or shading or colour_bits != "8":
        raise InputError("--exposure, --white-balance, --shading and --colour-bits need --colour")
    _check_out(out)
    if subjects is not None:
        return _expression_database(out, subjects, expressions, seed, profile, points, cspec,
                                    preview, workers, progress)
    t0 = time.perf_counter()
    manifest = data_synth.write_database(out, n, seed=seed, profile=profile,
                                         progress=progress, workers=workers, points=points,
                                         colour=cspec)
    dt = time.perf_counter() - t0
    click.echo(f"wrote {len(manifest)} {profile} scans to {out} "
               f"({manifest.n_vertices.mean():.0f} points/scan, {dt:.1f} s); "
               f"manifest: {os.path.join(out, 'manifest.csv')}")
    if preview:
        spec = data_synth.PROFILES[profile] if points is None else dataclasses.replace(
            data_synth.PROFILES[profile], target_points=points)
        scans = [data_synth.make_scan(int(s), spec) for s in manifest.seed[:6]]
        data_synth.render_preview(scans, preview, titles=[
            f"{sid}  {sc.meta['n_vertices']} pts" for sid, sc in zip(manifest.scan_id, scans)])
        click.echo(f"preview: {preview}")


def _expression_database(out, subjects, expressions, seed, profile, points, cspec, preview,
                         workers, progress):
    """``mfm synth --subjects N``: :func:`data_synth.expressions.write_expression_database`."""
    if subjects < 1:
        raise InputError(f"--subjects must be at least 1, got {subjects}")
    if cspec is not None or preview:
        raise InputError("--subjects does not take --colour or --preview")
    try:
        labels = check_labels(expressions)
    except ValueError as exc:
        raise InputError(f"--expressions: {exc}")
    t0 = time.perf_counter()
    manifest = write_expression_database(out, subjects, labels, seed=seed, profile=profile,
                                         progress=progress, workers=workers, points=points)
    click.echo(f"wrote {len(manifest)} {profile} scans of {subjects} subjects x "
               f"{len(labels)} expressions ({', '.join(labels)}) to {out} "
               f"({time.perf_counter() - t0:.1f} s); metadata: "
               f"{os.path.join(out, 'metadata.csv')}")
