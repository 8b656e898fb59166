"""The per-region arrays of a :class:`stages.model.pca.RegionalModel` in a store group
(``regions/<name>/{vertex_ids, mean, components, variances}`` and ``weights``): the one
writer and reader of the descriptor model (``model/``) and the application model
(``model/application``)."""
import numpy as np

from stages.model import pca

from ..store import write_array


def write_regions(grp, model):
    """Write ``weights`` (V, K) and every region's arrays of ``model`` into ``grp``."""
    write_array(grp, "weights", model.weights.astype(np.float64))
    for k, name in enumerate(model.region_names):
        g = grp.require_group(f"regions/{name}")
        write_array(g, "vertex_ids", model.vertex_ids[k])
        write_array(g, "mean", model.means[k])
        write_array(g, "components", model.components[k])
        write_array(g, "variances", model.variances[k])


def read_regions(grp, names, faces, n_vertices, n_used=0):
    """The RegionalModel of ``grp`` (regions ``names``, triangles ``faces`` (F, 3),
    ``n_vertices``); KeyError when an array is missing."""
    ids, means, comps, variances = [], [], [], []
    for name in names:
        r = grp[f"regions/{name}"]
        ids.append(np.asarray(r["vertex_ids"][...], dtype=np.int64))
        means.append(np.asarray(r["mean"][...], dtype=np.float64))
        comps.append(np.asarray(r["components"][...], dtype=np.float64))
        variances.append(np.asarray(r["variances"][...], dtype=np.float64))
    weights = np.asarray(grp["weights"][...], dtype=np.float64)
    return pca.RegionalModel(np.asarray(names), ids, weights, means, comps, variances,
                             np.asarray(faces, dtype=np.int64), int(n_vertices), int(n_used))
