"""``mfm calibrate --scans GLOB --annotations DIR --out REF.npz``: the reference's
landmarks moved to where the user's annotators put them.

Each annotated point (``DIR/<scan_id>.csv|.pp|.ljson|.npy``, see
:mod:`pipeline.annotations`) is carried onto the reference surface through its
scan's registration (``--store``: the registrations of a build; otherwise every
annotated scan is registered here), a robust average per landmark (geometric
median) gives its calibrated place, and REF.npz is the reference with those
landmarks as surface points (triangle + barycentric). Prints, per landmark group,
the error before (mfm's landmarks against the annotation) and after (leave-one-out:
each scan's landmarks calibrated on the other scans), and writes a PNG of the
offsets on the reference.
"""
import glob
import os

import click
import numpy as np

from pipeline.annotations import find_annotation, read_annotation
from pipeline.io import read_mesh
from pipeline.options import reference_option, units_option
from pipeline.reference import read_reference, save_reference, store_reference
from stages.template import calibrate as C
from stages.errors import InputError, ScanError
from stages.template.reference import surface_points, with_surface_landmarks

#: scale factors tried when the points do not lie on the scan (another unit?)
_UNIT_GUESSES = {"cm → mm": 10.0, "m → mm": 1000.0, "mm → cm": 0.1, "inch → mm": 25.4}


def _scans(pattern):
    paths = sorted(glob.glob(pattern, recursive=True)) if not os.path.isdir(pattern) else \
        sorted(os.path.join(pattern, f) for f in os.listdir(pattern))
    return [(os.path.splitext(os.path.basename(p))[0], p) for p in paths if os.path.isfile(p)]


def _from_store(store, sid):
    """(registered, valid, landmarks) of ``sid`` in a built store, or None."""
    from pipeline import store as st

    root = store
    try:
        reg, _ = st.read_stage(root, sid, "resample", ("registered", "valid"))
        lm, _ = st.read_stage(root, sid, "landmarks", ("landmarks",))
    except Exception:   # not built, failed, or removed: the scan is skipped with a note
        return None
    return reg["registered"], reg["valid"].astype(bool), lm["landmarks"]


def _register(path, units, reference):
    from stages.registration.register import register

    v, f = read_mesh(path, units=units)
    reg = register(v, f, reference)
    return reg.registered, reg.valid, reg.landmarks


def _check_units(path, points, registered, valid, faces):
    """One line naming the file when its points do not lie on the scan."""
    _, _, d = C.carry_to_reference(registered, valid, faces, points, max_distance=np.inf)
    med = float(np.nanmedian(d))
    if med <= 10.0:
        return
    for what, s in _UNIT_GUESSES.items():
        _, _, ds = C.carry_to_reference(registered, valid, faces, points * s,
                                        max_distance=np.inf)
        if np.nanmedian(ds) <= 5.0:
            raise InputError(f"{path}: the points lie {med:.0f} mm (median) from the scan, "
                             f"but fit it when scaled {what} (x{s:g}): the annotation is in "
                             f"another unit (set --annotation-units)")
    raise InputError(f"{path}: the points lie {med:.0f} mm (median) from the registered scan: "
                     "not an annotation of this scan (or of its frame)")


def plot_offsets(reference, new_points, path):
    """PNG: the reference (frontal), its landmarks and arrows to the calibrated ones."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = np.asarray(reference.vertices)
    old = reference.landmark_points
    fig, ax = plt.subplots(figsize=(6, 7), dpi=110)
    ax.scatter(v[:, 0], v[:, 1], s=0.3, c=v[:, 2], cmap="Greys_r", alpha=0.5, linewidths=0)
    ax.scatter(old[:, 0], old[:, 1], s=10, c="tab:blue", label="builtin landmarks")
    ax.scatter(new_points[:, 0], new_points[:, 1], s=10, c="tab:red", label="calibrated")
    for a, b in zip(old, new_points):
        ax.annotate("", xy=b[:2], xytext=a[:2],
                    arrowprops=dict(arrowstyle="->", color="tab:red", lw=0.8))
    shift = np.linalg.norm(new_points - old, axis=1)
    ax.set_title(f"landmark calibration: median shift {np.median(shift):.1f} mm, "
                 f"max {shift.max():.1f} mm")
    ax.set_aspect("equal")
    ax.axis("off")
    ax.legend(loc="lower right", fontsize=8)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


@click.command(name="calibrate")
@click.option("--scans", "pattern", required=True,
              help="Folder or glob of the annotated scans (a scan's id is its file stem).")
@click.option("--annotations", "ann_dir", required=True, type=click.Path(file_okay=False),
              help="Folder of annotations DIR/<scan_id>.csv|.pp|.ljson|.npy "
                   "(Multi-PIE 68 numbering; missing points allowed).")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="The calibrated reference to write (REF.npz).")
@click.option("--store", default=None,
              help="Reuse the registrations of this build's store (else each annotated scan "
                   "is registered here); its reference is the one calibrated.")
@units_option
@reference_option
@click.option("--annotation-units", default=None,
              help="Units of the annotation files (default: the scans' --units).")
@click.option("--png", default=None, type=click.Path(dir_okay=False),
              help="Picture of the offsets on the reference (default: REF.png beside --out).")
@click.option("--min-scans", default=2, show_default=True, type=click.IntRange(1),
              help="A landmark annotated on fewer scans keeps its builtin place.")
def command(pattern, ann_dir, out, store, units, reference, annotation_units, png, min_scans):
    """Calibrate the reference's landmarks on annotated scans; write REF.npz.

    Use the result with `--reference REF.npz` (or `reference: REF.npz` in the catalog)."""
    from tqdm import tqdm

    if not os.path.isdir(ann_dir):
        raise InputError(f"{ann_dir}: no such annotation folder")
    ref = store_reference(store) if store else read_reference(reference)
    scans = _scans(pattern)
    if not scans:
        raise InputError(f"no scan files match {pattern!r}")
    todo = [(sid, p, find_annotation(ann_dir, sid)) for sid, p in scans]
    todo = [t for t in todo if t[2] is not None]
    if len(todo) < 2:
        raise InputError(f"{ann_dir}: {len(todo)} of the {len(scans)} scans have an annotation "
                         f"(<scan_id>.csv|.pp|.ljson|.npy); calibration needs at least 2")
    annotations = {sid: read_annotation(a, ref.landmark_names, annotation_units or units)
                   for sid, _, a in todo}      # every file read first: bad files stop early
    root = None
    if store:
        from pipeline import store as st
        root = st.open_store(store, mode="r")
    regs, skipped = {}, []
    for sid, path, _ in tqdm(todo, desc="calibrate: registrations", unit="scan",
                             disable=None, leave=False):
        try:
            r = _from_store(root, sid) if root is not None else _register(path, units, ref)
        except ScanError as exc:
            skipped.append(str(exc.with_scan(sid)))
            continue
        if r is None:
            skipped.append(f"{sid}: not registered in the store {store}")
            continue
        regs[sid] = r
    ids = [sid for sid, _, _ in todo if sid in regs]
    for s in skipped:
        click.echo(f"mfm calibrate: skipped {s}", err=True)
    if len(ids) < 2:
        raise InputError(f"only {len(ids)} annotated scans could be registered; need at least 2")
    for sid, _, a in todo:
        if sid in regs:
            _check_units(a, annotations[sid], regs[sid][0], regs[sid][1], ref.faces)

    carried = [C.carry_to_reference(regs[s][0], regs[s][1], ref.faces, annotations[s])
               for s in ids]
    T = np.stack([c[0] for c in carried])
    B = np.stack([c[1] for c in carried])
    tri, bary, count, spread = C.calibrate_landmarks(ref.vertices, ref.faces, T, B,
                                                     min_scans=min_scans)
    keep = tri >= 0
    # landmarks without enough annotations keep their builtin place (its vertex)
    own_t, own_b, _ = C.closest_surface_points(ref.vertices, ref.faces, ref.landmark_points)
    tri = np.where(keep, tri, own_t)
    bary = np.where(keep[:, None], bary, own_b)
    calibrated = with_surface_landmarks(ref, tri, bary)

    truth = np.stack([annotations[s] for s in ids])
    before = np.linalg.norm(np.stack([regs[s][2] for s in ids]) - truth, axis=2)
    loo = C.leave_one_out(ref.vertices, ref.faces, T, B, np.stack([regs[s][0] for s in ids]))
    after = np.linalg.norm(loo - truth, axis=2)
    shift = np.linalg.norm(calibrated.landmark_points - ref.landmark_points, axis=1)
    save_reference(out, calibrated, calibrated_from=ids, annotations=os.path.abspath(ann_dir),
                   count=count.tolist(), spread_mm=np.nan_to_num(spread, nan=-1).tolist())
    png = png or os.path.splitext(out)[0] + ".png"
    plot_offsets(ref, calibrated.landmark_points, png)

    gb, ga = C.group_errors(before), C.group_errors(after)
    click.echo(f"mfm calibrate: {len(ids)} annotated scans, {int(np.isfinite(truth).all(2).sum())}"
               f" points; {int(keep.sum())}/{len(keep)} landmarks calibrated "
               f"(median shift {np.median(shift[keep]):.2f} mm)")
    click.echo(f"{'group':10s}{'before (mm)':>14s}{'after, leave-one-out (mm)':>28s}")
    for g in list(C.GROUPS) + ["inner51"]:
        click.echo(f"{g:10s}{gb[g]:14.2f}{ga[g]:28.2f}")
    click.echo(f"wrote {out} and {png}")
