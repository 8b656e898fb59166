"""Export of the stored model: ``model.npz`` and PLY meshes."""
import os

import numpy as np

from stages.model import pca

from ..io import write_ply
from ._colour import export_colour_model, load_colour_model, mean_colour_u8
from ._expression import export_expression_model
from ._store import load_model


def export_model(root, out_dir):
    """Write ``model.npz`` and PLY meshes (mean; ±3σ of every component of every region).

    model.npz: faces (F, 3), region_names (K,), weights (V, K), and per region k
    ``vertex_ids_<name>``, ``mean_<name>`` (V_k, 3), ``components_<name>`` (3V_k, c),
    ``variances_<name>`` (c,), plus ``mean_face`` (V, 3). With a colour model
    (``colour_model/``) every PLY carries the mean colour, and its own files are written
    too (``_colour.export_colour_model``); with an expression model (``model/expression``)
    its arrays and faces too (``_expression.export_expression_model``). Returns the
    written paths."""
    m = load_model(root)
    cm = load_colour_model(root)
    rgb = None if cm is None else mean_colour_u8(*cm)
    os.makedirs(out_dir, exist_ok=True)
    arrays = {"faces": m.faces, "region_names": np.asarray(m.region_names),
              "weights": m.weights, "mean_face": m.mean_face()}
    for k, name in enumerate(m.region_names):
        arrays[f"vertex_ids_{name}"] = m.vertex_ids[k]
        arrays[f"mean_{name}"] = m.means[k]
        arrays[f"components_{name}"] = m.components[k]
        arrays[f"variances_{name}"] = m.variances[k]
    paths = [os.path.join(out_dir, "model.npz")]
    np.savez_compressed(paths[0], **arrays)
    paths.append(os.path.join(out_dir, "mean.ply"))
    write_ply(paths[-1], m.mean_face(), m.faces, vertex_colors=rgb)
    c = m.n_components
    for k, name in enumerate(m.region_names):
        for j in range(c):
            for sign, tag in ((3.0, "plus3sd"), (-3.0, "minus3sd")):
                W = np.zeros((c, m.n_regions))
                W[j, k] = sign * np.sqrt(m.variances[k][j])
                paths.append(os.path.join(out_dir, f"{name}_pc{j + 1}_{tag}.ply"))
                write_ply(paths[-1], pca.reconstruct(m, W), m.faces, vertex_colors=rgb)
    return (paths + export_colour_model(root, out_dir, m.mean_face(), m.faces)
            + export_expression_model(root, out_dir, m.mean_face(), m.faces))
