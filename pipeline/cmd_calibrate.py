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

Points named outside the Multi-PIE 68 (a lab's own scheme: any names) are the
user's *own points*: calibrated the same way and stored in REF.npz with their names
(``extra_user_landmark_*``: triangle + barycentric on the reference), reported by every
registration with that reference beside the 68 (``mfm register``'s landmarks.csv,
``mfm export``); their leave-one-out error is printed per point and drawn
(``REF.points.png``).
"""
import glob
import os

import click
import numpy as np

from pipeline import store as st
from pipeline.annotations import find_annotation, read_names, read_points
from pipeline.io import read_mesh
from pipeline.options import reference_option, units_option
from pipeline.reference import read_reference, save_reference, store_reference
from stages.template import calibrate as C
from stages.errors import InputError, ScanError
from stages.registration.register import register
from stages.template.reference import surface_points, with_surface_landmarks, \
    with_user_landmarks

#: scale factors tried when the points do not lie on the scan (another unit?)
_UNIT_GUESSES = {"cm → mm": 10.0, "m → mm": 1000.0, "mm → cm": 0.1, "inch → mm": 25.4}


def _scans(pattern):
    paths = sorted(glob.glob(pattern, recursive=True)) if not os.path.isdir(pattern) else \
        sorted(os.path.join(pattern, f) for f in os.listdir(pattern))
    return [(os.path.splitext(os.path.basename(p))[0], p) for p in paths if os.path.isfile(p)]


def _from_store(store, sid):
    """(registered, valid, landmarks) of ``sid`` in a built store, or None."""
    root = store
    try:
        reg, _ = st.read_stage(root, sid, "resample", ("registered", "valid"))
        lm, _ = st.read_stage(root, sid, "landmarks", ("landmarks",))
    except Exception:   # not built, failed, or removed: the scan is skipped with a note
        return None
    return reg["registered"], reg["valid"].astype(bool), lm["landmarks"]


def _register(path, units, reference):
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
    import matplotlib  # lazy: matplotlib, only pictures
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib, as above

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


def plot_points(reference, names, points, errors, path):
    """PNG: the user's own calibrated points on the reference (frontal), coloured by
    their leave-one-out error (median over the scans, mm), each with its name."""
    import matplotlib  # lazy: matplotlib, only pictures
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib, as above

    v = np.asarray(reference.vertices)
    fig, ax = plt.subplots(figsize=(6, 7), dpi=110)
    ax.scatter(v[:, 0], v[:, 1], s=0.3, c=v[:, 2], cmap="Greys_r", alpha=0.5, linewidths=0)
    e = np.asarray(errors, float)
    sc = ax.scatter(points[:, 0], points[:, 1], s=28, c=np.nan_to_num(e, nan=0.0), cmap="magma_r",
                    vmin=0.0, vmax=max(1.0, float(np.nanmax(e)) if np.isfinite(e).any() else 1.0),
                    edgecolors="k", linewidths=0.4, zorder=3)
    for n, q in zip(names, points):
        ax.annotate(str(n), q[:2], xytext=(3, 3), textcoords="offset points", fontsize=6)
    fig.colorbar(sc, ax=ax, shrink=0.6, label="leave-one-out error, median (mm)")
    ax.set_title(f"own points: {len(names)}; leave-one-out error per point (median over the "
                 f"scans): {np.nanmin(e):.2f}-{np.nanmax(e):.2f} mm" if np.isfinite(e).any()
                 else "own points", fontsize=9)
    ax.set_aspect("equal")
    ax.axis("off")
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def _own_array(own, ids, names):
    """(S, U, 3) mm of the own points of each scan (NaN: not annotated)."""
    out = np.full((len(ids), len(names), 3), np.nan)
    col = {n: j for j, n in enumerate(names)}
    for i, sid in enumerate(ids):
        for n, p in own[sid].items():
            out[i, col[n]] = p
    return out


@click.command(name="calibrate")
@click.option("--scans", "pattern", required=True,
              help="Folder or glob of the annotated scans (a scan's id is its file stem).")
@click.option("--annotations", "ann_dir", required=True, type=click.Path(file_okay=False),
              help="Folder of annotations DIR/<scan_id>.csv|.pp|.ljson|.npy: the Multi-PIE "
                   "68 (by name or index 0-67) and/or points of your own scheme under any "
                   "other names; missing points allowed.")
@click.option("--names", "names_file", default=None, type=click.Path(dir_okay=False),
              help="Names of the rows of .npy/.ljson annotations, one per line "
                   "(default: DIR/names.txt when present).")
@click.option("--own-points", is_flag=True, default=False,
              help="Every annotated point is one of your own points, whatever its name "
                   "(e.g. points named 1..22), none a Multi-PIE landmark.")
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
              help="A landmark annotated on fewer scans keeps its builtin place; an own "
                   "point annotated on fewer is left out.")
def command(pattern, ann_dir, names_file, own_points, out, store, units, reference,
            annotation_units, png, min_scans):
    """Calibrate the reference's landmarks on annotated scans; write REF.npz.

    Use the result with `--reference REF.npz` (or `reference: REF.npz` in the catalog)."""
    from tqdm import tqdm  # lazy: tqdm (0.1 s), only progress bars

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
    if names_file is None and os.path.isfile(os.path.join(ann_dir, "names.txt")):
        names_file = os.path.join(ann_dir, "names.txt")
    row_names = read_names(names_file) if names_file else None
    annotations, own = {}, {}
    for sid, _, a in todo:                  # every file read first: bad files stop early
        annotations[sid], own[sid] = read_points(a, ref.landmark_names, annotation_units or units,
                                                 point_names=row_names, own=own_points)
    root = None
    if store:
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
    own_names = list(dict.fromkeys(n for s in ids for n in own[s]))     # first seen first
    own_pts = _own_array(own, ids, own_names)
    for i, (sid, _, a) in enumerate(t for t in todo if t[0] in regs):
        _check_units(a, np.concatenate([annotations[sid], own_pts[i]]), regs[sid][0],
                     regs[sid][1], ref.faces)
    has68 = any(np.isfinite(annotations[s]).all(axis=1).any() for s in ids)
    regd = np.stack([regs[s][0] for s in ids])
    calibrated = _calibrate68(ref, ids, regs, annotations, regd, min_scans) if has68 else None
    own_cal = _calibrate_own(ref, ids, regs, own_names, own_pts, regd, min_scans)
    base = calibrated[0] if calibrated else ref
    names_kept, tri_o, bary_o, count_o, spread_o, loo_o = own_cal
    if not calibrated and not len(names_kept):
        raise InputError(f"{ann_dir}: no point is annotated on at least {min_scans} of the "
                         f"{len(ids)} registered scans (--min-scans)")
    # own points of this calibration replace the reference's earlier ones; none: kept
    final = with_user_landmarks(base, names_kept, tri_o, bary_o) if len(names_kept) else base
    prov = dict(calibrated_from=ids, annotations=os.path.abspath(ann_dir))
    if calibrated:
        prov.update(count=calibrated[1].tolist(),
                    spread_mm=np.nan_to_num(calibrated[2], nan=-1).tolist())
    if len(names_kept):
        prov.update(own_points=list(names_kept), own_count=count_o.tolist(),
                    own_spread_mm=np.nan_to_num(spread_o, nan=-1).tolist(),
                    own_loo_median_mm=np.nan_to_num(np.nanmedian(loo_o, axis=0)
                                                    if len(loo_o) else [], nan=-1).tolist())
    save_reference(out, final, **prov)
    png = png or os.path.splitext(out)[0] + ".png"
    written = [out]
    if calibrated:
        plot_offsets(ref, final.landmark_points, png)
        written.append(png)
        _report68(calibrated[3], len(ids))
    if own_names:
        _report_own(own_names, names_kept, own_pts, count_o, loo_o, len(ids))
    if len(names_kept):
        ppng = os.path.splitext(png)[0] + ".points.png"
        plot_points(ref, names_kept, surface_points(ref.vertices, ref.faces, tri_o, bary_o),
                    np.nanmedian(loo_o, axis=0) if np.isfinite(loo_o).any() else
                    np.full(len(names_kept), np.nan), ppng)
        written.append(ppng)
    click.echo(f"wrote {' and '.join(written)}")


def _calibrate68(ref, ids, regs, annotations, regd, min_scans):
    """The Multi-PIE 68 calibrated: (reference, count, spread, printed figures)."""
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
    loo = C.leave_one_out(ref.vertices, ref.faces, T, B, regd)
    after = np.linalg.norm(loo - truth, axis=2)
    shift = np.linalg.norm(calibrated.landmark_points - ref.landmark_points, axis=1)
    return calibrated, count, spread, (before, after, truth, keep, shift)


def _report68(figures, n_scans):
    before, after, truth, keep, shift = figures
    gb, ga = C.group_errors(before), C.group_errors(after)
    click.echo(f"mfm calibrate: {n_scans} annotated scans, {int(np.isfinite(truth).all(2).sum())}"
               f" points; {int(keep.sum())}/{len(keep)} landmarks calibrated "
               f"(median shift {np.median(shift[keep]):.2f} mm)")
    click.echo(f"{'group':10s}{'before (mm)':>14s}{'after, leave-one-out (mm)':>28s}")
    for g in list(C.GROUPS) + ["inner51"]:
        click.echo(f"{g:10s}{gb[g]:14.2f}{ga[g]:28.2f}")


def _calibrate_own(ref, ids, regs, names, pts, regd, min_scans):
    """The user's own points calibrated: (names kept, triangles, barycentric, count,
    spread, leave-one-out errors (S, U') mm) of the points annotated on >= min_scans."""
    if not names:
        z = np.zeros(0, np.int64)
        return np.zeros(0, str), z, np.zeros((0, 3)), z, np.zeros(0), np.zeros((len(ids), 0))
    carried = [C.carry_to_reference(regs[s][0], regs[s][1], ref.faces, pts[i])
               for i, s in enumerate(ids)]
    T = np.stack([c[0] for c in carried])
    B = np.stack([c[1] for c in carried])
    tri, bary, count, spread = C.calibrate_landmarks(ref.vertices, ref.faces, T, B,
                                                     min_scans=min_scans)
    keep = tri >= 0
    loo = C.leave_one_out(ref.vertices, ref.faces, T[:, keep], B[:, keep], regd)
    err = np.linalg.norm(loo - pts[:, keep], axis=2)
    return (np.asarray(names, str)[keep], tri[keep], bary[keep], count[keep], spread[keep], err)


def _report_own(names, kept, pts, count, err, n_scans):
    """Per own point: scans annotated, leave-one-out median and largest error (mm)."""
    given = np.isfinite(pts).all(axis=2).sum(axis=0)
    click.echo(f"mfm calibrate: {len(kept)}/{len(names)} own points calibrated on "
               f"{n_scans} annotated scans; leave-one-out error "
               f"{np.nanmedian(err) if np.isfinite(err).any() else float('nan'):.2f} mm (median)")
    click.echo(f"{'own point':16s}{'scans':>6s}{'leave-one-out median (mm)':>28s}{'max (mm)':>10s}")
    col = {n: j for j, n in enumerate(kept)}
    for k, n in enumerate(names):
        if n not in col:
            click.echo(f"{n:16s}{int(given[k]):6d}{'not calibrated (too few scans)':>38s}")
            continue
        e = err[:, col[n]]
        med = float(np.nanmedian(e)) if np.isfinite(e).any() else float("nan")
        mx = float(np.nanmax(e)) if np.isfinite(e).any() else float("nan")
        click.echo(f"{n:16s}{int(given[k]):6d}{med:28.2f}{mx:10.2f}")
