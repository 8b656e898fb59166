"""Preview images of synthetic scans (matplotlib, headless)."""
import os

import numpy as np

from .defects import FRAGMENT, SPIKE


def _shade(vertices, faces, light=(0.35, 0.45, 1.0)):
    v = vertices[faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    n[n[:, 2] < 0] *= -1                       # two-sided lighting
    l = np.asarray(light, float) / np.linalg.norm(light)
    return 0.15 + 0.85 * np.clip(n @ l, 0, 1)


def render_preview(scans, png_path, titles=None, max_scans=6, dpi=110):
    """Draw scans as the scanner saw them, with their true landmarks.

    Each panel shows one scan projected along the scanner's viewing axis (-z
    of the scan frame), Lambert-shaded, with the 68 true landmarks: filled red
    where the scan covers them, hollow where it does not; spikes show as dark
    specks, floating fragments in blue.

    Parameters
    ----------
    scans : sequence of Scan
        At most ``max_scans`` are drawn.
    png_path : str or PathLike
        Output PNG.
    titles : sequence of str, optional
        One per scan (default: profile, seed and pose).

    Returns
    -------
    str
        ``png_path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    scans = list(scans)[:max_scans]
    if not scans:
        raise ValueError("render_preview needs at least one scan")
    cols = min(3, len(scans))
    rows = -(-len(scans) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 5.0 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for k, s in enumerate(scans):
        ax = axes.ravel()[k]
        v, f = s.vertices, s.faces
        kind = s.truth.get("vertex_kind", np.zeros(len(v), np.int8))
        order = np.argsort(v[f, 2].mean(1), kind="stable")      # far first
        f = f[order]
        frag = (kind[f] == FRAGMENT).any(1)
        for sel, cmap, top in ((~frag, "gray", 1.0), (frag, "Blues", 1.3)):
            if sel.any():
                ax.tripcolor(Triangulation(v[:, 0], v[:, 1], f[sel]),
                             facecolors=_shade(v, f[sel]), cmap=cmap, vmin=0, vmax=top,
                             shading="flat", edgecolors="none")
        sp = kind == SPIKE
        ax.plot(v[sp, 0], v[sp, 1], ",", color="k")
        lm = s.truth["landmarks"]
        cov = s.truth["covered"][_landmark_ids()]
        ax.scatter(lm[cov, 0], lm[cov, 1], s=9, c="red", zorder=3, linewidths=0)
        ax.scatter(lm[~cov, 0], lm[~cov, 1], s=12, facecolors="none", edgecolors="orange",
                   zorder=3, linewidths=0.8)
        ax.set_aspect("equal")
        m = s.meta
        title = titles[k] if titles else (
            f"{m['profile']} seed {m['seed']}  {m['n_vertices']} pts\n"
            f"yaw {m['pose']['yaw']:+.0f}° pitch {m['pose']['pitch']:+.0f}° "
            f"roll {m['pose']['roll']:+.0f}°")
        ax.set_title(title, fontsize=9)
    fig.suptitle("mfm synthetic scans (red: true landmarks, orange ring: not covered)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(os.fspath(png_path), dpi=dpi)
    plt.close(fig)
    return os.fspath(png_path)


def _landmark_ids():
    from .face import load_ict

    return load_ict()["landmarks"]
