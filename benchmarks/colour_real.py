"""The colour stage on a real textured scan, checked by eye (issue 27 item 7): the
Cyberware scan "fran_cut" (VTK's test data; tests/data/fran-cyberware/, Apache-2.0 + VTK's
BSD notice) registered to the reference and coloured from its own texture through
the map-back.

The legacy VTK file (2,205 points, metres, per-point texture coordinates) is turned
into OBJ + MTL + PNG once (``--convert``, the form the repository keeps); then the
OBJ is registered (``stages.registration.register``, units m), coloured
(``stages.registration.colour``) and drawn: the scan with its texture, and the
registered reference vertices in the colours read for them (invalid ones grey).

    python benchmarks/colour_real.py --out benchmarks/results/colour_fran.png
"""
import argparse
import json
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, REPO)

DATA = os.path.join(REPO, "tests", "data", "fran-cyberware")


def read_legacy_vtk(path):
    """(points (n, 3), triangles (m, 3), uv (n, 2)) of an ASCII legacy VTK polydata."""
    with open(path) as fh:
        tok = fh.read().split()
    i = tok.index("POINTS")
    n = int(tok[i + 1])
    pts = np.array(tok[i + 3:i + 3 + 3 * n], float).reshape(n, 3)
    i = tok.index("POLYGONS")
    m, size = int(tok[i + 1]), int(tok[i + 2])
    cells = np.array(tok[i + 3:i + 3 + size], int)
    tris, at = [], 0
    while at < len(cells):
        k = cells[at]
        poly = cells[at + 1:at + 1 + k]
        tris += [[poly[0], poly[j], poly[j + 1]] for j in range(1, k - 1)]
        at += k + 1
    i = tok.index("TEXTURE_COORDINATES")
    uv = np.array(tok[i + 4:i + 4 + 2 * n], float).reshape(n, 2)
    return pts, np.array(tris, np.int64), uv


def convert(src_dir, out_dir):
    """fran_cut.vtk + .png -> fran.obj, fran.mtl, fran.png (RGB) in out_dir."""
    from PIL import Image

    pts, tris, uv = read_legacy_vtk(os.path.join(src_dir, "fran_cut.vtk"))
    os.makedirs(out_dir, exist_ok=True)
    Image.open(os.path.join(src_dir, "fran_cut.png")).convert("RGB").save(
        os.path.join(out_dir, "fran.png"))
    with open(os.path.join(out_dir, "fran.mtl"), "w") as fh:
        fh.write("newmtl fran\nKd 1 1 1\nmap_Kd fran.png\n")
    with open(os.path.join(out_dir, "fran.obj"), "w") as fh:
        fh.write("# fran_cut (VTK test data, Cyberware laser scan), metres; see NOTICE.md\n"
                 "mtllib fran.mtl\n")
        fh.writelines(f"v {x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist())
        fh.writelines(f"vt {u!r} {v!r}\n" for u, v in uv.tolist())
        fh.write("usemtl fran\n")
        fh.writelines(f"f {a}/{a} {b}/{b} {c}/{c}\n" for a, b, c in (tris + 1).tolist())
    return os.path.join(out_dir, "fran.obj")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--convert", default=None, help="folder of fran_cut.vtk/.png to convert")
    ap.add_argument("--out", default=os.path.join(HERE, "results", "colour_fran.png"))
    a = ap.parse_args()
    if a.convert:
        print(convert(a.convert, DATA))
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pipeline.io import read_colour, read_mesh
    from pipeline.reference import load_reference
    from stages.registration import colour as RC
    from stages.registration.cleanup import CleanupParams, cleanup
    from stages.registration.register import register

    path = os.path.join(DATA, "fran.obj")
    v, f = read_mesh(path, units="m")
    ref = load_reference()
    reg = register(v, f, ref)
    kept = cleanup(v, f, CleanupParams()).kept_vertex_ids
    src = read_colour(path, n_vertices=len(v))
    corners, bary, matched = RC.map_back(reg.valid, reg.triangle, reg.barycentric,
                                         reg.cleaned_faces, kept, src.vertices, src.faces)
    res = RC.colour(reg.valid, corners, bary, matched, reg.kind, uv=src.uv, image=src.image)
    scan_rgb = RC.bilinear(src.image, src.uv)
    # view: the reference frame (the registration's rigid T_r inverted), looking along -z
    T = np.linalg.inv(reg.rigid)

    def to_ref(p):
        return p @ T[:3, :3].T + T[:3, 3]

    from matplotlib.collections import PolyCollection

    ok_faces = ref.faces[res.valid[ref.faces].all(1)]
    fig, ax = plt.subplots(1, 3, figsize=(15, 6.5))
    panels = ((to_ref(v), f, scan_rgb, f"scan ({len(v)} points) in its own texture"),
              (to_ref(reg.registered), ref.faces, np.where(res.valid[:, None], res.colour, 0.75),
               f"registration: {res.valid.sum()} of {len(res.valid)} vertices coloured "
               f"(grey: none)"),
              (to_ref(reg.registered), ok_faces, res.colour, "coloured registration only"))
    for k, (p, tri, col, title) in enumerate(panels):
        depth = p[tri, 2].mean(1)
        order = np.argsort(depth)
        polys = p[tri[order]][:, :, :2]
        fc = np.clip(col[tri[order]].mean(1), 0, 1)
        ax[k].add_collection(PolyCollection(polys, facecolors=fc, edgecolors="none"))
        ax[k].set_xlim(p[:, 0].min(), p[:, 0].max())
        ax[k].set_ylim(p[:, 1].min(), p[:, 1].max())
        ax[k].set_aspect("equal")
        ax[k].set_title(title, fontsize=10)
        ax[k].axis("off")
    fig.tight_layout()
    fig.savefig(a.out, dpi=80)
    summary = dict(n_points=len(v), valid=int(reg.valid.sum()), coloured=int(res.valid.sum()),
                   n_unmatched=res.n_unmatched, n_seam=res.n_seam,
                   landmark_residual_median=float(np.median(reg.landmark_residual)),
                   picture=os.path.relpath(a.out, REPO))
    print(json.dumps(summary, indent=1))
    with open(os.path.splitext(a.out)[0] + ".json", "w") as fh:
        json.dump(summary, fh, indent=1)


if __name__ == "__main__":
    main()
