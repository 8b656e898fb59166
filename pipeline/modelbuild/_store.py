"""The model in the store: usable scans, fingerprint, the ``model/`` group, the
model's outlier flags on the scans."""
import os

import numpy as np

from stages.errors import InputError
from stages.template.regions import regions_from_reference

from ..fingerprint import hash_arrays, hash_params
from ..reference import store_reference
from ..store import (_jsonable, open_store, scan_attrs, stage_fingerprint,
                     update_scan_attrs, write_array)
from ._application import build_application_model
from ._colour import build_colour_model
from ._colour_params import colour_model_params
from ._model_group import read_regions, write_regions
from ._params import MODEL_FLAG, VERSION, model_params
from ._reduce import StoreFaces, _prepared, reduce_model


def _regions_hash(regions):
    return hash_arrays({"names": np.asarray(regions.names), "weights": regions.weights})


def usable_scans(root, scan_ids, index=None):
    """(id, resample fingerprint) of scans with a committed resample stage, no
    failure and no flag other than the model's own: list of pairs. ``index``: a
    :class:`pipeline.store.ScanIndex` to read them from (default: the scan groups)."""
    out = []
    for sid in scan_ids:
        fp = (index.fingerprint(sid, "resample") if index is not None
              else stage_fingerprint(root, sid, "resample"))
        if fp is None:
            continue
        a = index.attrs(sid) if index is not None else scan_attrs(root, sid)
        if a.get("failure"):
            continue
        other = [f for f in (a.get("flags") or []) if not str(f).startswith(MODEL_FLAG)]
        if other:
            continue
        out.append((sid, fp))
    return out


def model_fingerprint(usable, params, regions):
    """Hash of the usable scans' resample fingerprints, the model params (ModelParams
    or its dict), the regions and the code version."""
    return hash_params({"version": VERSION, "params": params, "regions": _regions_hash(regions),
                        "scans": sorted(usable)})


def write_model(root, result, fingerprint):
    """Write the ``model/`` group: arrays first, the commit marker last."""
    m = result["model"]
    grp = root.require_group("model")
    grp.attrs.put({"committed": False})
    write_regions(grp, m)
    write_array(grp, "faces", np.asarray(m.faces, dtype=np.int64))
    write_array(grp, "procrustes_mean", result["target"])
    if result.get("prior_cov") is not None:     # joint prior of fit / repair / sample
        write_array(grp, "prior_cov", result["prior_cov"])
    p = result["params"]
    grp.attrs.put(_jsonable({
        "c": p["components"], "r": p["rank"], "chunk": p["chunk"], "params": p,
        "region_names": [str(n) for n in m.region_names], "n_vertices": m.n_vertices,
        "scans_used": result["used"], "n_used": len(result["used"]),
        "flagged": result["flagged"], "dof": result["dof"], "version": VERSION,
        "fingerprint": fingerprint, "committed": True}))


def _update_flags(root, result, ids):
    flagged = set(result["flagged"])
    for sid in ids:
        flags = [f for f in (scan_attrs(root, sid).get("flags") or [])
                 if not str(f).startswith(MODEL_FLAG)]
        vals = {}
        if sid in result["scores"]:
            chi, pv, nfill = result["scores"][sid]
            vals = {"outlier_chi2": chi, "outlier_p": pv, "model_filled": nfill,
                    "outlier_dof": result["dof"]}
            if sid in flagged:
                flags.append(f"{MODEL_FLAG}: chi2={chi:.1f} on {result['dof']} dof, p={pv:.2e}")
        update_scan_attrs(root, sid, flags=flags, **vals)


def build_model(root, catalog, scan_ids, client=None, reference=None, log=None, index=None):
    """Build (or skip, when up to date) the model of the store's usable scans.

    Parameters
    ----------
    root : zarr.Group (the store, writable)
    catalog : Catalog or dict (its ``model:`` section)
    scan_ids : iterable of str (the scans of the build)
    client : dask.distributed.Client, optional
    index : pipeline.store.ScanIndex, optional (where the usable scans are read)
    reference : stages.template.reference.Reference, optional
        The template the scans were registered to (default: the store's, root attrs
        ``reference`` / ``reference_hash``).

    Returns
    -------
    dict: skipped (bool), fingerprint, n_used, flagged, c, r.
    """
    params = model_params(catalog)
    reference = reference or store_reference(root)
    regions = regions_from_reference(reference)
    usable = usable_scans(root, list(scan_ids), index)
    fp = model_fingerprint(usable, params.to_dict(), regions)
    old = _model_attrs(root)
    url = (catalog or {}).get("store") if client is not None else None
    if url is not None and "://" in str(url) and str(url).startswith("memory://"):
        url = None
    if old and old.get("fingerprint") == fp:
        out = {"skipped": True, "fingerprint": fp, "n_used": old.get("n_used"),
               "flagged": old.get("flagged", []), "c": old.get("c"), "r": old.get("r")}
        used = old.get("scans_used") or []
        out["application"] = build_application_model(root, catalog, used, load_model(root),
                                                      regions, reference, client, url, log)
        return _with_colour(out, root, used, regions, reference, client, url, log, catalog)
    ids = [sid for sid, _ in usable]
    result = reduce_model(StoreFaces(root, url), ids, regions, reference, params, client, log)
    write_model(root, result, fp)
    _update_flags(root, result, ids)
    out = {"skipped": False, "fingerprint": fp, "n_used": len(result["used"]),
           "flagged": result["flagged"], "c": params.components, "r": params.rank}
    # the application model beside the descriptor (``model/application``, issue 30)
    out["application"] = build_application_model(root, catalog, result["used"],
                                                  result["model"], regions, reference, client,
                                                  url, log)
    return _with_colour(out, root, result["used"], regions, reference, client, url, log, catalog)


def _with_colour(out, root, used, regions, reference, client, url, log, catalog=None):
    """The colour model beside the (finished) shape model, over its scans that have
    colour (``_colour``): ``out["colour"]``. Built after the shape model and from its
    own group, it cannot change the shape model. Its options: the catalog's
    ``model: colour:`` (``._colour_params``)."""
    out["colour"] = build_colour_model(root, list(used), regions, reference.faces,
                                       colour_model_params(catalog), client=client, url=url,
                                       log=log)
    return out


def _model_attrs(root):
    try:
        a = root["model"].attrs.asdict()
    except (KeyError, Exception):
        return None
    return a if a.get("committed") is True else None


def _open(store_url_or_root):
    root = store_url_or_root
    if isinstance(root, (str, os.PathLike)):
        root = open_store(root, mode="r")
    return root


def load_model(store_url_or_root):
    """The :class:`stages.model.pca.RegionalModel` stored in a build's ``model/`` group.

    Raises InputError when the store, or a complete model in it, is missing."""
    root = _open(store_url_or_root)
    a = _model_attrs(root)
    if a is None:
        raise InputError("the store holds no complete model (run `mfm build` first)")
    try:
        g = root["model"]
        return read_regions(g, [str(n) for n in a["region_names"]], g["faces"][...],
                            a["n_vertices"], a.get("n_used", 0))
    except KeyError as exc:
        raise InputError(f"the store's model is incomplete (missing {exc}); rebuild it")


def model_info(store_url_or_root):
    """The ``model/`` attrs (c, r, scans_used, flagged, fingerprint, ...) or None."""
    return _model_attrs(_open(store_url_or_root))


def load_training_faces(root, ids, model=None, beta=1.0, target=None):
    """Aligned, filled faces of scans (for the evaluation): (faces (n, V, 3) mm in the
    model frame, valid (n, V)). Aligned to the stored Procrustes mean; missing
    vertices from the warp, then from ``model`` when given."""
    if target is None:
        target = np.asarray(root["model/procrustes_mean"][...], dtype=np.float64)
    return _prepared(StoreFaces(root), list(ids), target, model, beta)
