"""``mfm reference --mesh FILE --landmarks FILE --out REF.npz``: prepare your own template.

Any face mesh (PLY, OBJ, STL, OFF, GLB; in any vertex order and resolution) with its
68 Multi-PIE landmarks (any format ``mfm calibrate`` reads: ``.csv``, ``.pp``,
``.ljson``, ``.npy``; positions, snapped to the surface as triangle + barycentric)
becomes a reference every command takes (``--reference REF.npz``, ``reference:`` in the
catalog): its normals (turned out of the face), its five model regions (eyes, nose,
mouth, chin, rest; from its landmarks, as for the built-in template), the check that
every landmark has a geodesic patch for the landmark stage. Registered faces, the
model, fit, repair and samples are then on its vertices and triangles.

REF.npz records the content hash of its inputs: run again on the same files, the
command finds it up to date and does nothing (``--force`` rebuilds).
"""
import json
import os

import click
import numpy as np

from pipeline.annotations import read_annotation
from pipeline.cmd_regions import draw_regions
from pipeline.fingerprint import hash_bytes, hash_params
from pipeline.io import read_mesh
from pipeline.options import units_option
from pipeline.reference import builtin_reference, read_reference, save_reference
from stages.errors import InputError
from stages.template.reference import prepare_reference
from stages.template.regions import regions_from_reference

#: version of the preparation (part of the inputs' hash)
VERSION = "1"


def _input_hash(mesh, landmarks, units):
    with open(mesh, "rb") as fa, open(landmarks, "rb") as fb:
        return hash_params({"mesh": hash_bytes(fa.read()), "landmarks": hash_bytes(fb.read()),
                            "units": units, "version": VERSION})


def _stored_hash(path):
    """The input hash recorded in an existing REF.npz, or None."""
    try:
        with np.load(path, allow_pickle=False) as d:
            return json.loads(str(d["provenance"])).get("input_hash")
    except Exception:   # not there / not ours / unreadable: rebuilt
        return None


def prepare(mesh, landmarks, out, units="mm", force=False):
    """Prepare the template; returns (reference, info dict, up_to_date bool).

    Raises InputError / ScanError (one line naming the file) for bad input."""
    for what, p in (("--mesh", mesh), ("--landmarks", landmarks)):
        if not os.path.isfile(p):
            raise InputError(f"{what} {p}: no such file")
    key = _input_hash(mesh, landmarks, units)
    if not force and os.path.isfile(out) and _stored_hash(out) == key:
        return read_reference(out), None, True
    vertices, faces = read_mesh(mesh, units=units)
    names = builtin_reference().landmark_names
    points = read_annotation(landmarks, names, units=units)
    try:
        ref, info = prepare_reference(vertices, faces, points, names)
    except ValueError as exc:
        raise InputError(f"{mesh}: {exc}")
    prov = dict(kind="own template (mfm reference)", mesh=os.path.abspath(mesh),
                landmarks=os.path.abspath(landmarks), units=units, input_hash=key,
                version=VERSION, n_vertices=int(len(ref.vertices)), n_faces=int(len(ref.faces)),
                flipped=info["flipped"],
                landmark_offset_max_mm=float(np.max(info["landmark_offset_mm"])),
                landmark_offset_median_mm=float(np.median(info["landmark_offset_mm"])),
                patch_vertices_min=int(np.min(info["patch_vertices"])),
                edge_length_median_mm=info["edge_length_mm"])
    d = os.path.dirname(os.path.abspath(out))
    try:
        os.makedirs(d, exist_ok=True)
        save_reference(out, ref, **prov)
    except OSError as exc:
        raise InputError(f"cannot write {out}: {exc.strerror or exc}")
    return ref, prov, False


@click.command(name="reference")
@click.option("--mesh", "mesh", required=True, type=click.Path(dir_okay=False),
              help="The template mesh (PLY, OBJ, STL, OFF, GLB): its vertices and triangles "
                   "become the topology of every registered face and of the model.")
@click.option("--landmarks", "landmarks", required=True, type=click.Path(dir_okay=False),
              help="Its 68 Multi-PIE landmarks (.csv index,name,x,y,z; .pp; .ljson; .npy "
                   "(68, 3)), positions in the mesh's units; all 68 are needed.")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="The reference to write (REF.npz).")
@units_option
@click.option("--png", "png", type=click.Path(dir_okay=False), default=None,
              help="Also draw the template's regions and landmarks into this PNG.")
@click.option("--force", is_flag=True, help="Rebuild REF.npz even when it is up to date.")
def command(mesh, landmarks, out, units, png, force):
    """Prepare your own template (mesh + 68 landmarks) as a reference REF.npz.

    The landmarks are snapped to the surface (triangle + barycentric); normals, the five
    regions and the landmark patches are derived from the template. Use it with
    `mfm build --reference REF.npz` (or `reference: REF.npz` in the catalog) and
    `mfm register --reference REF.npz`; the store records it and fit, repair, sample,
    evaluate and report then work on its topology (`mfm animate` needs the ICT one)."""
    ref, prov, up_to_date = prepare(mesh, landmarks, out, units=units, force=force)
    regions = regions_from_reference(ref)
    if png:
        draw_regions(ref, regions, png)
    if up_to_date:
        click.echo(f"mfm reference: {out} is up to date (same mesh and landmarks)"
                   + (f"; wrote {png}" if png else ""))
        return 0
    counts = ", ".join(f"{n} {int((regions.weights[:, k] > 0).sum())}"
                       for k, n in enumerate(regions.names))
    click.echo(f"mfm reference: {len(ref.vertices)} vertices, {len(ref.faces)} triangles "
               f"(median edge {prov['edge_length_median_mm']:.2f} mm"
               + (", winding turned to face out" if prov["flipped"] else "") + "); "
               f"68 landmarks snapped to the surface (median {prov['landmark_offset_median_mm']:.2f}"
               f", max {prov['landmark_offset_max_mm']:.2f} mm off it); regions: {counts}; "
               f"smallest landmark patch {prov['patch_vertices_min']} vertices -> {out}"
               + (f"; wrote {png}" if png else ""))
    return 0
