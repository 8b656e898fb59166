"""The report's figures (PNG bytes, matplotlib's object API; no pyplot state)."""
import io
import math
import textwrap
from collections import Counter

import numpy as np
from scipy.spatial.transform import Rotation

from stages.model.colour import from_space
from stages.model.pca import reconstruct


def _png(fig, dpi=90):
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return buf.getvalue()


def _figure(w, h):
    from matplotlib.figure import Figure  # lazy: matplotlib (~1 s) only when drawing

    return Figure(figsize=(w, h))


def _shade(vertices, faces, view=(0.0, 0.0, 1.0), light=(0.3, 0.4, 1.0)):
    """(F,) Lambert shading in [0.25, 1] of triangles seen along +``view``."""
    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if np.median(n @ np.asarray(view)) < 0:
        n = -n
    light = np.asarray(light, float) / np.linalg.norm(light)
    return 0.25 + 0.75 * np.clip(np.abs(n @ light), 0, 1)


RASTER_PX = 240     # pixels along the longer side of a drawn mesh (resampled by matplotlib)


def _barycentric_grid(k):
    """(s, 3) float: the barycentric coordinates (i/k, j/k, 1 - (i+j)/k), i + j <= k."""
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
    keep = i + j <= k
    a, b = i[keep] / k, j[keep] / k
    return np.stack([a, b, 1.0 - a - b], axis=1)


def raster_mesh(vertices, faces, colors, size=RASTER_PX, bounds=None):
    """Z-buffer raster of a mesh seen along -z (x right, y up; the nearest surface has
    the largest z), each triangle flat-coloured.

    Every triangle is sampled on a barycentric grid no coarser than one pixel; each pixel
    keeps the nearest sample. Thousands of times cheaper to draw than one polygon per
    triangle, and right where triangles overlap (a nose in front of a cheek).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int (rows with non-finite vertices are left out)
    colors : (m, 3) float in [0, 1], a colour per face
    size : int, pixels along the longer of the x / y extents
    bounds : ((2,) float, (2,) float), optional
        The (x, y) minimum and maximum of the frame (default: the vertices' own), so
        that several meshes share one scale.

    Returns
    -------
    image : (h, w, 4) float RGBA, row 0 at the bottom (alpha 0 where nothing is drawn)
    extent : (x0, x1, y0, y1) float, the image's bounds in the vertices' units
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    ok = np.isfinite(v[f]).all(axis=(1, 2))
    f, colors = f[ok], np.asarray(colors, float)[ok]
    if bounds is None:
        fin = np.isfinite(v).all(1)
        lo, hi = v[fin, :2].min(0), v[fin, :2].max(0)
    else:
        lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
    span = max(float((hi - lo).max()), 1e-9)
    scale = (size - 1) / span
    w, h = (np.floor((hi - lo) * scale).astype(int) + 1)
    tri = v[f]                                            # (m, 3, 3)
    px = (tri[:, :, :2] - lo) * scale
    edge = np.linalg.norm(px - np.roll(px, 1, axis=1), axis=2).max(1)
    ks = np.clip(np.ceil(1.5 * edge).astype(int), 1, 256)   # samples < 0.7 px apart
    pix, depth, col = [], [], []
    for k in np.unique(ks):
        sel = np.flatnonzero(ks == k)
        g = _barycentric_grid(int(k))                      # (s, 3)
        pts = np.matmul(g, px[sel])                        # (m_k, s, 2)
        z = tri[sel, :, 2] @ g.T                           # (m_k, s)
        ij = np.floor(pts + 0.5).astype(np.int64)          # not rint: 2.5 and 3.5 skip 3
        pix.append((np.clip(ij[..., 1], 0, h - 1) * w + np.clip(ij[..., 0], 0, w - 1)).ravel())
        depth.append(z.ravel())
        col.append(np.repeat(sel, g.shape[0]))
    pix, depth, col = np.concatenate(pix), np.concatenate(depth), np.concatenate(col)
    zbuf = np.full(h * w, -np.inf)
    np.maximum.at(zbuf, pix, depth)                        # the nearest depth per pixel
    win = np.flatnonzero(depth >= zbuf[pix])
    win = win[np.unique(pix[win], return_index=True)[1]]   # one sample per pixel
    image = np.zeros((h * w, 4))
    image[pix[win], :3] = colors[col[win]]
    image[pix[win], 3] = 1.0
    return image.reshape(h, w, 4), (lo[0], lo[0] + (w - 1) / scale, lo[1], lo[1] + (h - 1) / scale)


def face_colours(vertex_colours, faces, base=(0.82, 0.82, 0.82)):
    """(F, 3) flat colours of triangles from per-vertex sRGB colours (n, 3) in [0, 1]: the
    mean of the three corners, ``base`` (grey) where a corner is uncoloured (NaN row)."""
    c = np.asarray(vertex_colours, float)[np.asarray(faces, np.int64)]     # (F, 3, 3)
    ok = np.isfinite(c).all(axis=(1, 2))
    out = np.tile(np.asarray(base, float), (len(c), 1))
    out[ok] = c[ok].mean(1)
    return np.clip(out, 0, 1)


def mesh_image(vertices, faces, values=None, cmap="viridis", vmin=None, vmax=None,
               base=(0.82, 0.82, 0.82), size=RASTER_PX, bounds=None, vertex_colours=None):
    """The shaded raster of a mesh seen along -z (:func:`raster_mesh`), coloured by
    per-vertex ``values`` when given, else by ``vertex_colours`` ((n, 3) sRGB in [0, 1],
    NaN rows grey: :func:`face_colours`) when given, else ``base``. Returns (image
    (h, w, 4) RGBA, row 0 at the bottom; extent (x0, x1, y0, y1); a ScalarMappable of
    the colours or None)."""
    import matplotlib as mpl  # lazy: matplotlib (~1 s) only when drawing

    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    f = f[np.isfinite(v[f]).all(axis=(1, 2))]
    shade = _shade(v, f)
    sm = None
    if values is None and vertex_colours is not None:
        # the scan's own colours, lit less steeply than the grey (they carry the detail)
        rgb = face_colours(vertex_colours, f, base) * (0.45 + 0.55 * shade[:, None])
        image, extent = raster_mesh(v, f, np.clip(rgb, 0, 1), size=size, bounds=bounds)
        return image, extent, None
    if values is not None:
        val = np.asarray(values, float)[f].mean(1)
        norm = mpl.colors.Normalize(vmin=np.nanmin(val) if vmin is None else vmin,
                                    vmax=np.nanmax(val) if vmax is None else vmax)
        cm = mpl.colormaps[cmap]
        rgb = cm(norm(val))[:, :3]
        sm = mpl.cm.ScalarMappable(norm=norm, cmap=cm)
    else:
        rgb = np.tile(base, (len(f), 1))
    rgb = np.clip(rgb * shade[:, None], 0, 1)
    image, extent = raster_mesh(v, f, rgb, size=size, bounds=bounds)
    return image, extent, sm


def draw_mesh(ax, vertices, faces, values=None, cmap="viridis", vmin=None, vmax=None,
              base=(0.82, 0.82, 0.82), vertex_colours=None):
    """Draw a mesh seen along -z (x right, y up) on ``ax``: :func:`mesh_image` shown by
    one imshow. Returns a ScalarMappable or None."""
    image, extent, sm = mesh_image(vertices, faces, values, cmap, vmin, vmax, base,
                                   vertex_colours=vertex_colours)
    ax.imshow(image, extent=extent, origin="lower", interpolation="antialiased")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.axis("off")
    return sm


def fig_histograms(df, th, p_threshold):
    """Histograms of coverage, landmark residual and outlier p-value, thresholds drawn."""
    fig = _figure(13, 3.2)
    axes = fig.subplots(1, 3)
    fig.subplots_adjust(wspace=0.3)
    spec = [("supported", f"coverage (hits ≤ {th.coverage_distance:g} mm; all valid: dashed)",
             [th.min_coverage], False),
            ("landmark_median", "landmark residual, mm (median; worst: dashed)",
             [th.max_landmark_median], False),
            ("outlier_p", "model outlier p-value (χ², log10)", [p_threshold], True)]
    for ax, (col, title, lines, logp) in zip(axes, spec):
        x = df[col].dropna().to_numpy(float)
        if logp:
            x = np.log10(np.maximum(x, 1e-300))
            lines = [math.log10(v) for v in lines]
        if len(x):
            ax.hist(x, bins=min(30, max(5, len(x) // 2)), color="#4c78a8")
        else:
            ax.text(0.5, 0.5, "no values", ha="center", transform=ax.transAxes)
        if col == "supported":
            w = df["coverage"].dropna().to_numpy(float)
            if len(w):
                ax.hist(w, bins=min(30, max(5, len(w) // 2)), histtype="step", color="#54a24b",
                        ls="--")
        if col == "landmark_median":
            w = df["landmark_worst"].dropna().to_numpy(float)
            if len(w):
                ax.hist(w, bins=min(30, max(5, len(w) // 2)), histtype="step", color="#f58518",
                        ls="--")
            top = max([th.max_landmark_median] + ([w.max()] if len(w) else []) +
                      ([x.max()] if len(x) else [])) * 1.15
            if th.max_landmark_worst <= top:
                ax.axvline(th.max_landmark_worst, color="#f58518", ls=":", lw=1.5)
            else:
                ax.text(0.02, 0.6, f"worst bound {th.max_landmark_worst:g} mm →", ha="left",
                        va="top", fontsize=7, color="#f58518", transform=ax.transAxes)
            ax.set_xlim(0, top)
        for v in lines:
            ax.axvline(v, color="#e45756", lw=2)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("scans")
    return _png(fig)


def fig_missing(reference, valid_rate, of=""):
    """The reference coloured by the fraction of registered scans missing each vertex
    (``of``: which scans, appended to the title)."""
    fig = _figure(4.5, 5)
    ax = fig.subplots()
    sm = draw_mesh(ax, reference.vertices, reference.faces, 1.0 - valid_rate, cmap="magma_r",
                   vmin=0.0, vmax=1.0)
    fig.colorbar(sm, ax=ax, shrink=0.7, label="fraction of scans missing the vertex")
    ax.set_title("where the scans are missing data" + of, fontsize=9)
    return _png(fig)


def fig_landmarks(reference, residuals, of=""):
    """Median residual of each landmark over scans, drawn on the reference (``of``:
    which scans, appended to the title)."""
    fig = _figure(4.5, 5)
    ax = fig.subplots()
    draw_mesh(ax, reference.vertices, reference.faces)
    p = reference.landmark_points
    med = np.nanmedian(residuals, axis=0)
    sc = ax.scatter(p[:, 0], p[:, 1], c=med, cmap="plasma", s=28, edgecolors="k",
                    linewidths=0.4, zorder=3)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="median landmark residual, mm")
    ax.set_title("per-landmark residual (median over scans)" + of, fontsize=9)
    return _png(fig)


def fig_failures(df):
    """Failure reasons by stage (and QC flag reasons), as horizontal bars."""
    c = Counter()
    for _, r in df.iterrows():
        parts = [p for p in r.reasons.split("; ") if p]
        if r.status == "failed":          # "stage: reason" first, then QC flags that explain it
            c[f"failed · {parts[0]}"] += 1
            for p in parts[1:]:
                c[f"failed, QC says · {p.split(':')[0]}"] += 1
        elif r.status == "flagged":
            for p in parts:
                c[f"flagged · {p.split(':')[0]}"] += 1
    fig = _figure(7, 0.6 + 0.35 * max(len(c), 1))
    ax = fig.subplots()
    if c:
        labels, counts = zip(*sorted(c.items()))
        colors = ["#e45756" if k.startswith("failed ·") else "#b279a2" if k.startswith("failed,")
                  else "#f2a93b" for k in labels]
        ax.barh(range(len(labels)), counts, color=colors)
        ax.set_yticks(range(len(labels)), labels, fontsize=8)
        ax.invert_yaxis()
        ax.set_xlabel("scans")
    else:
        ax.text(0.5, 0.5, "no failed or flagged scans", ha="center", va="center",
                transform=ax.transAxes)
        ax.axis("off")
    ax.set_title("failure (stage: reason) and flag reasons", fontsize=9)
    return _png(fig)


def fig_model(model, n_show=1):
    """Mean face and ±3σ of the first component(s) of each region, coloured by the
    displacement from the mean (mm)."""
    K, c = model.n_regions, model.n_components
    W0 = np.zeros((c, K))
    mean = reconstruct(model, W0)
    rows = []
    for k in range(K):
        for j in range(min(n_show, c)):
            sd = float(np.sqrt(max(model.variances[k][j], 0.0)))
            faces = []
            for sgn in (-3, 3):
                W = W0.copy()
                W[j, k] = sgn * sd
                faces.append(reconstruct(model, W))
            rows.append((f"{model.region_names[k]} · PC{j + 1}", faces))
    vmax = max([np.linalg.norm(f - mean, axis=1).max() for _, fs in rows for f in fs] + [1e-9])
    # one mosaic of panels on a shared scale, shown by one imshow: a figure with an axes
    # per panel costs seconds in matplotlib's layout alone
    allv = np.vstack([mean] + [f for _, fs in rows for f in fs])
    allv = allv[np.isfinite(allv).all(1)]
    bounds = (allv[:, :2].min(0), allv[:, :2].max(0))
    title_px, gap = 22, 8
    tiles, titles, sm = [], [], None
    for i, (name, (lo, hi)) in enumerate(rows):
        for j, (face, lab) in enumerate(zip((lo, mean, hi), ("−3σ", "mean", "+3σ"))):
            vals = None if face is mean else np.linalg.norm(face - mean, axis=1)
            img, _, s_ = mesh_image(face, model.faces, vals, "viridis", 0, vmax, bounds=bounds)
            sm = s_ or sm
            tiles.append((i, j, img[::-1]))
            titles.append((i, j, f"{name} {lab}" if face is not mean else "mean"))
    th, tw = tiles[0][2].shape[:2]
    ch, cw = th + title_px + gap, tw + gap
    canvas = np.ones((ch * len(rows), cw * 3, 4))
    for i, j, img in tiles:
        y, x = i * ch + title_px, j * cw
        a = img[..., 3:]
        canvas[y:y + th, x:x + tw, :3] = img[..., :3] * a + (1 - a)
    fig = _figure(2.2 * 3, 2.5 * len(rows))
    ax = fig.add_axes([0.0, 0.0, 0.84, 1.0])
    ax.imshow(canvas, interpolation="antialiased")
    for i, j, text in titles:
        ax.text(j * cw + tw / 2, i * ch + title_px - 4, text, ha="center", va="bottom",
                fontsize=8)
    ax.axis("off")
    if sm is not None:
        cax = fig.add_axes([0.88, 0.3, 0.025, 0.4])
        fig.colorbar(sm, cax=cax, label="displacement from mean, mm")
    return _png(fig, dpi=70)


def _frontal(vertices, faces, landmarks, reference):
    """Rotate a scan (and its landmarks) so that it is seen frontally: by the rotation
    of the reference landmarks onto the scan's when landmarks exist, else by PCA
    (height = largest spread, depth = smallest, facing the viewer)."""
    v = np.asarray(vertices, float)
    if landmarks is not None and np.isfinite(landmarks).all():
        p = reference.landmark_points
        q = np.asarray(landmarks, float)
        R, _ = Rotation.align_vectors(p - p.mean(0), q - q.mean(0))
        c = q.mean(0)
        return R.apply(v - c), R.apply(q - c)
    c = v.mean(0)
    _, _, vt = np.linalg.svd(v[:: max(1, len(v) // 5000)] - c, full_matrices=False)
    out = ((v - c) @ vt.T)[:, [1, 0, 2]]
    f = np.asarray(faces, np.int64)
    n = np.cross(out[f[:, 1]] - out[f[:, 0]], out[f[:, 2]] - out[f[:, 0]])
    if np.sum(n[:, 2]) < 0:  # look at the side the surface faces (winding assumed outward)
        out[:, 2] *= -1
        out[:, 0] *= -1
    return out, None


def fig_thumbnail(vertices, faces, landmarks, reference, title, note=None,
                  vertex_colours=None):
    """A small render of a scan with its landmarks (red); points only when it has no
    faces; the ``note`` (e.g. the failure message) when there is nothing to draw.
    ``vertex_colours``: (n, 3) sRGB in [0, 1] of the vertices (NaN rows: uncoloured,
    grey), e.g. the colour stage's on the registered face."""
    fig = _figure(2.6, 2.9)
    ax = fig.subplots()
    if vertices is None or len(vertices) == 0:
        ax.text(0.5, 0.5, textwrap.fill(note or "no mesh", 28), ha="center", va="center",
                fontsize=7, transform=ax.transAxes)
        ax.axis("off")
    elif faces is None or len(faces) == 0:
        v = np.asarray(vertices, float)
        v = v[:: max(1, len(v) // 20000)]
        c = v.mean(0)
        _, _, vt = np.linalg.svd(v - c, full_matrices=False)
        p = (v - c) @ vt.T
        ax.scatter(p[:, 1], p[:, 0], s=0.3, c=p[:, 2], cmap="gray")
        ax.set_aspect("equal")
        ax.axis("off")
    else:
        f = np.asarray(faces)
        if len(f) > 60000:
            f = f[np.random.default_rng(0).choice(len(f), 60000, replace=False)]
        v, lm = _frontal(vertices, f, landmarks, reference)
        draw_mesh(ax, v, f, vertex_colours=vertex_colours)
        if lm is not None:
            ax.scatter(lm[:, 0], lm[:, 1], s=5, c="#d62728", zorder=3)
    ax.set_title("\n".join(textwrap.fill(t, 40) for t in title.split("\n")), fontsize=7)
    return _png(fig, dpi=72)


def _mosaic(tiles, n_cols, title_px=22, gap=8):
    """One white canvas of image tiles ((row, col, RGBA (h, w, 4) row 0 at the top,
    title)), each centred in a cell of the largest tile's size: (canvas (H, W, 3),
    [(x, y, title)] the titles' anchors, cell size (ch, cw))."""
    th = max(t[2].shape[0] for t in tiles)
    tw = max(t[2].shape[1] for t in tiles)
    n_rows = max(t[0] for t in tiles) + 1
    ch, cw = th + title_px + gap, tw + gap
    canvas = np.ones((ch * n_rows, cw * n_cols, 3))
    anchors = []
    for i, j, img, title in tiles:
        h, w = img.shape[:2]
        y, x = i * ch + title_px + (th - h) // 2, j * cw + (tw - w) // 2
        a = img[..., 3:]
        canvas[y:y + h, x:x + w] = img[..., :3] * a + (1 - a)
        anchors.append((j * cw + tw / 2, i * ch + title_px - 4, title))
    return canvas, anchors, (ch, cw)


def _show_mosaic(canvas, anchors, fontsize=11):
    """PNG bytes of a :func:`_mosaic` canvas with its titles, written by Pillow (no
    matplotlib figure: its layout and savefig cost more than the drawing)."""
    from PIL import Image, ImageDraw, ImageFont  # lazy: Pillow only when drawing

    img = Image.fromarray(np.round(np.clip(canvas, 0, 1) * 255).astype(np.uint8))
    draw = ImageDraw.Draw(img)
    from matplotlib import get_data_path  # lazy: matplotlib's DejaVu font (σ, −)

    try:
        font = ImageFont.truetype(f"{get_data_path()}/fonts/ttf/DejaVuSans.ttf", fontsize)
    except OSError:             # no FreeType: Pillow's bitmap font
        font = ImageFont.load_default()
    for x, y, text in anchors:
        lines = text.split("\n")
        for k, line in enumerate(lines):
            draw.text((x, y - (len(lines) - 1 - k) * (fontsize + 2)), line, fill=(30, 30, 30),
                      font=font, anchor="ms")
    buf = io.BytesIO()
    img.save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def fig_colour_model(shape_model, colour_model, space, n_show=1, size=160):
    """The colour modes: per region of the colour model, its first ``n_show``
    component(s) at −3σ, the mean and +3σ, drawn in colour on the shape model's mean
    face (one mosaic, one imshow). ``space``: the colour model's space."""
    shape = shape_model.mean_face()
    cm = colour_model
    K, c = cm.n_regions, cm.n_components
    W0 = np.zeros((c, K))
    mean = from_space(reconstruct(cm, W0), space)
    fin = shape[np.isfinite(shape).all(1)]
    bounds = (fin[:, :2].min(0), fin[:, :2].max(0))

    def tile(col):
        return mesh_image(shape, shape_model.faces, vertex_colours=col, size=size,
                          bounds=bounds)[0][::-1]

    tiles, row = [], 0
    mean_img = tile(mean)
    for k in range(K):
        for j in range(min(n_show, c)):
            sd = float(np.sqrt(max(cm.variances[k][j], 0.0)))
            if not sd > 0:
                continue
            name = f"{cm.region_names[k]} · PC{j + 1}"
            for col, (sgn, lab) in enumerate(((-3, "−3σ"), (0, "mean"), (3, "+3σ"))):
                if sgn == 0:
                    tiles.append((row, col, mean_img, "mean"))
                    continue
                W = W0.copy()
                W[j, k] = sgn * sd
                tiles.append((row, col, tile(from_space(reconstruct(cm, W), space)),
                              f"{name} {lab}"))
            row += 1
    if not tiles:
        tiles = [(0, 1, mean_img, "mean colour (no variance)")]
    canvas, anchors, _ = _mosaic(tiles, 3)
    return _show_mosaic(canvas, anchors)


def _frontal_registered(vertices, reference):
    """A registered face (V, 3) (the reference's vertices in a scan's frame) rotated to
    the reference's frontal view: the rotation of the reference's vertices onto it."""
    v = np.asarray(vertices, float)
    ok = np.flatnonzero(np.isfinite(v).all(1))[::4]
    p, q = reference.vertices[ok], v[ok]
    R, _ = Rotation.align_vectors(p - p.mean(0), q - q.mean(0))
    return R.apply(v - q.mean(0))


def fig_colour_scans(items, reference, n_cols=4, size=150):
    """A mosaic of registered scans in their own colours: ``items`` (title, registered
    (V, 3) mm in the scan's frame, sRGB (V, 3) with NaN rows uncoloured (grey)), drawn
    frontally on the reference's faces (one PNG)."""
    tiles = []
    for n, (title, v, col) in enumerate(items):
        fv = _frontal_registered(v, reference)
        img = mesh_image(fv, reference.faces, vertex_colours=col, size=size)[0][::-1]
        tiles.append((n // n_cols, n % n_cols, img, title))
    canvas, anchors, _ = _mosaic(tiles, min(n_cols, len(tiles)), title_px=30)
    return _show_mosaic(canvas, anchors, fontsize=10)


def fig_colour_scatter(df):
    """The scans' mean colours: a* and b* against L* (each point in its own sRGB mean
    colour; colour-flagged scans ringed in red)."""
    d = df[df.colour_L.notna()]
    fig = _figure(9, 3.2)
    axes = fig.subplots(1, 2)
    fig.subplots_adjust(wspace=0.3)
    if not len(d):
        return _png(fig)
    sw = [c if isinstance(c, str) else "#bbbbbb" for c in d.colour_srgb]
    bad = d.colour_flags.notna().to_numpy()
    for ax, col in zip(axes, ("colour_a", "colour_b")):
        x, y = d.colour_L.to_numpy(float), d[col].to_numpy(float)
        ax.scatter(x, y, c=sw, s=26, edgecolors="#555555", linewidths=0.4, zorder=2)
        if bad.any():
            ax.scatter(x[bad], y[bad], s=90, facecolors="none", edgecolors="#e45756",
                       linewidths=1.6, zorder=3)
        ax.set_xlabel("mean L*")
        ax.set_ylabel(f"mean {col[-1]}*")
        ax.set_title(f"mean colour per scan: {col[-1]}* vs L* (red ring: colour flag)",
                     fontsize=9)
    return _png(fig)
