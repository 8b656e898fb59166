"""Textured synthetic scans: a UV atlas over the range grid, its image, OBJ+MTL+PNG files.

The scan's triangles join range-grid neighbours, so the grid is a natural
parametrisation: the atlas cuts the grid into ``charts`` vertical strips (a
triangle belongs to the strip of its smallest grid column; the vertices on a cut
get one UV per strip, i.e. a UV seam) laid side by side with a gutter.
Texel j of strip k covers grid column ``b_k + (j + 0.5 - x_k) / s`` (``s`` texels
per grid step); its colour is the scan's per-vertex colour interpolated on the
grid triangle under it (exactly the mesh's piecewise-linear colour), and texels
under no triangle take the nearest covered texel (padding, so bilinear reads at
chart borders do not mix in background). Fragment vertices (no grid place) map
to a small patch of their own colour.

UV convention (OBJ): u to the right, v up; image row 0 is the top (v = 1).
"""
import os

import numpy as np

GUTTER = 4        # texels between charts and around the atlas


def atlas(grid, faces, colours, charts=3, texels_per_step=2.0, fragment_colour=None):
    """UV atlas and texture image of a range-grid scan.

    Parameters
    ----------
    grid : (n, 2) int
        (row, column) of each vertex in the range grid; -1 for vertices off the grid
        (fragments).
    faces : (m, 3) int
    colours : (n, 3) float
        Per-vertex colour in the space the image stores (any, interpolated linearly).
    charts : int
        Vertical strips of the grid.
    texels_per_step : float
        Texels per grid step.
    fragment_colour : (3,) float, optional
        Colour of the off-grid patch (default: the mean of the off-grid vertices).

    Returns
    -------
    uv : (k, 2) float64
        The atlas's texture coordinates in [0, 1].
    corner_uv : (m, 3) int64
        Index into ``uv`` of every face corner.
    image : (H, W, 3) float64
        Texels (row 0 at the top).
    """
    from scipy.ndimage import distance_transform_edt

    grid = np.asarray(grid, np.int64)
    faces = np.asarray(faces, np.int64)
    colours = np.asarray(colours, np.float64)
    s = float(texels_per_step)
    on = grid[:, 0] >= 0
    rmin, cmin = grid[on].min(0)
    rmax, cmax = grid[on].max(0)
    bounds = np.unique(np.round(np.linspace(cmin, cmax, charts + 1)).astype(np.int64))
    K = len(bounds) - 1
    face_on = on[faces].all(1)
    fg = grid[faces]                                          # (m, 3, 2)
    fmin = fg.min(1)
    chart = np.where(face_on, np.clip(np.searchsorted(bounds, fmin[:, 1], side="right") - 1,
                                      0, K - 1), K)          # K: off-grid faces
    # chart rectangles: rows of their own faces
    ox, oy, heights = [], [], []
    x = GUTTER
    for k in range(K):
        sel = chart == k
        r0 = int(fg[sel][..., 0].min()) if sel.any() else int(rmin)
        r1 = int(fg[sel][..., 0].max()) if sel.any() else int(rmin)
        ox.append(x)
        oy.append((r0, r1))
        heights.append((r1 - r0) * s)
        x += (bounds[k + 1] - bounds[k]) * s + GUTTER
    patch_x = x
    W = int(np.ceil(patch_x + 6 + GUTTER))
    H = int(np.ceil(max(heights + [6.0]) + 2 * GUTTER))

    # texture coordinates: one per (vertex, chart) used by a face corner
    key = (faces * (K + 1) + chart[:, None]).ravel()
    ukey, inv = np.unique(key, return_inverse=True)
    vid, vch = ukey // (K + 1), ukey % (K + 1)
    X = np.empty(len(ukey))
    Y = np.empty(len(ukey))
    for k in range(K):
        m = vch == k
        X[m] = ox[k] + (grid[vid[m], 1] - bounds[k]) * s
        Y[m] = GUTTER + (grid[vid[m], 0] - oy[k][0]) * s
    m = vch == K
    X[m], Y[m] = patch_x + 3.0, GUTTER + 3.0
    uv = np.stack([X / W, Y / H], 1)
    corner_uv = inv.reshape(-1, 3).astype(np.int64)

    # image: per texel, the colour of the grid triangle under it
    nr, nc = rmax - rmin + 2, cmax - cmin + 2
    vert_at = np.full((nr, nc), -1, np.int64)
    vert_at[grid[on, 0] - rmin, grid[on, 1] - cmin] = np.flatnonzero(on)
    exists = np.zeros((nr, nc, 2), bool)
    g = fg[face_on] - [rmin, cmin]
    c0 = g.min(1)
    # half 0 = (r, c), (r, c+1), (r+1, c+1); half 1 = (r, c), (r+1, c+1), (r+1, c)
    has_up = ((g[:, :, 0] == c0[:, None, 0]) & (g[:, :, 1] == c0[:, None, 1] + 1)).any(1)
    exists[c0[:, 0], c0[:, 1], np.where(has_up, 0, 1)] = True
    img = np.zeros((H, W, 3))
    filled = np.zeros((H, W), bool)
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    Xc, Yc = jj + 0.5, H - (ii + 0.5)
    for k in range(K):
        x0 = ox[k]
        x1 = x0 + (bounds[k + 1] - bounds[k]) * s
        y0 = GUTTER
        y1 = y0 + (oy[k][1] - oy[k][0]) * s
        inside = (Xc >= x0) & (Xc < x1) & (Yc >= y0) & (Yc < y1)
        gc = bounds[k] + (Xc[inside] - x0) / s - cmin
        gr = oy[k][0] + (Yc[inside] - y0) / s - rmin
        r, c = np.floor(gr).astype(np.int64), np.floor(gc).astype(np.int64)
        fr, fc = gr - r, gc - c
        half = np.where(fc >= fr, 0, 1)
        ok = exists[r, c, half]
        a, b = vert_at[r, c], vert_at[r, c + 1]
        cc, d = vert_at[r + 1, c], vert_at[r + 1, c + 1]
        w0 = np.where(half == 0, 1 - fc, 1 - fr)
        w1 = np.where(half == 0, fc - fr, fc)           # b (half 0) or d (half 1)
        w2 = np.where(half == 0, fr, fr - fc)           # d (half 0) or c (half 1)
        i1 = np.where(half == 0, b, d)
        i2 = np.where(half == 0, d, cc)
        col = (w0[:, None] * colours[np.maximum(a, 0)] + w1[:, None] * colours[np.maximum(i1, 0)]
               + w2[:, None] * colours[np.maximum(i2, 0)])
        rows, cols = ii[inside][ok], jj[inside][ok]
        img[rows, cols] = col[ok]
        filled[rows, cols] = True
    off = ~on
    frag = (np.asarray(fragment_colour, np.float64) if fragment_colour is not None
            else colours[off].mean(0) if off.any() else np.full(3, 0.5))
    prow = slice(int(H - GUTTER - 6), int(H - GUTTER))
    pcol = slice(int(patch_x), int(patch_x + 6))
    img[prow, pcol] = frag
    filled[prow, pcol] = True
    if not filled.all():                                  # padding: nearest covered texel
        idx = distance_transform_edt(~filled, return_distances=False, return_indices=True)
        img = img[idx[0], idx[1]]
    return uv, corner_uv, img


def write_obj(path, vertices, faces, uv, corner_uv, image_u8, material="skin", comment=None):
    """Write OBJ + MTL + PNG: ``path`` (.obj), ``<stem>.mtl``, ``<stem>.png`` beside it.

    Returns the list of written file names (obj, mtl, png)."""
    from PIL import Image

    path = os.fspath(path)
    folder, base = os.path.split(path)
    stem = os.path.splitext(base)[0]
    mtl, png = f"{stem}.mtl", f"{stem}.png"
    Image.fromarray(np.ascontiguousarray(image_u8)).save(os.path.join(folder, png),
                                                        optimize=False, compress_level=6)
    with open(os.path.join(folder, mtl), "w") as fh:
        fh.write(f"newmtl {material}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {png}\n")
    v = np.asarray(vertices, np.float32)
    f = np.asarray(faces, np.int64) + 1
    t = np.asarray(corner_uv, np.int64) + 1
    lines = []
    if comment:
        lines.append("# " + comment.replace("\n", " "))
    lines += [f"mtllib {mtl}", f"o {stem}"]
    body = "\n".join(lines) + "\n"
    vs = "\n".join(f"v {a!r} {b!r} {c!r}" for a, b, c in v.astype(float).tolist()) + "\n"
    ts = "\n".join(f"vt {a:.8f} {b:.8f}" for a, b in np.asarray(uv).tolist()) + "\n"
    fs = "\n".join(f"f {a}/{ta} {b}/{tb} {c}/{tc}" for (a, b, c), (ta, tb, tc)
                   in zip(f.tolist(), t.tolist())) + "\n"
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        fh.write(body + vs + ts + f"usemtl {material}\n" + fs)
    os.replace(tmp, path)
    return [base, mtl, png]
