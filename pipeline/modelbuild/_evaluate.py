"""Evaluation of the model (DESIGN.md §4): C(c), G(c), S(c), regional vs global."""
import dataclasses

import numpy as np

from stages.model import pca
from stages.errors import InputError
from stages.model.model_quality import compactness, generalisation, specificity
from stages.template.regions import regions_from_arrays

from ..reference import store_reference
from ._params import ModelParams, as_model_params
from ._reduce import StoreFaces, _prepared, reduce_model
from ._store import load_model, model_info


def evaluate_faces(train, test, regions, triangles, c_max=10, test_valid=None,
                   n_samples=100, seed=0):
    """Compactness, generalisation and specificity of the regional model (c = 1..c_max
    per region, 5c parameters) beside a global PCA with the same number of parameters.

    Parameters
    ----------
    train : (N, V, 3) float, mm — aligned, complete training faces
    test : (M, V, 3) float, mm — aligned held-out faces (not in ``train``)
    regions : stages.template.regions.Regions
    triangles : (F, 3) int
    test_valid : (M, V) bool, optional — vertices where the error is measured

    Returns
    -------
    dict (JSON-able): c, params, regional {C, G, S, C_region, G_region, S_region,
    surface}, global {components, C, G, S, surface}; ``surface`` = {c, G, S}: the
    surface-error G and S (mm, ``stages.model.model_quality`` with triangles) at c = 5 per
    region (global: 5K components).
    """
    train = np.asarray(train, dtype=np.float64)
    K = len(regions.names)
    cs = list(range(1, c_max + 1))
    rank = min(len(train) - 1, max(K * c_max, 64))
    reg = pca.fit_model(train, regions.names, regions.vertex_ids, regions.weights, triangles,
                        n_components=c_max, rank=rank)
    glo = pca.global_model(train, triangles, n_components=K * c_max, rank=rank)
    # compactness: variance kept / total variance (per region, and pooled over regions)
    tot = [float(np.sum(X.var(axis=0, ddof=1))) for X in pca.region_data(train, regions.vertex_ids)]
    Ck = np.stack([compactness(v, t, c_max) for v, t in zip(reg.variances, tot)], axis=1)
    Cpool = (Ck * np.asarray(tot)).sum(axis=1) / sum(tot)
    gtot = float(np.sum(train.reshape(len(train), -1).var(axis=0, ddof=1)))
    Cg = compactness(glo.variances[0], gtot, K * c_max)
    Gr = generalisation(reg, test, test_valid, cs, regions=regions.vertex_ids)
    Gg = generalisation(glo, test, test_valid, [K * c for c in cs], regions=regions.vertex_ids)
    Sr = specificity(reg, train, cs, n_samples, seed, regions=regions.vertex_ids)
    Sg = specificity(glo, train, [K * c for c in cs], n_samples, seed, regions=regions.vertex_ids)
    # surface error (DESIGN.md §4) at c = 5 per region (or c_max): G to the held-out face's
    # surface, S to the nearest training face's surface (20 samples; it costs more)
    cS = min(5, c_max)
    surf = {name: {"c": c, "G": float(generalisation(m, test, test_valid, [c], triangles=triangles)
                                      ["G_surface"][0]),
                   "S": float(specificity(m, train, [c], min(n_samples, 20), seed,
                                          triangles=triangles, surface_candidates=1)
                              ["S_surface"][0])}
            for name, m, c in (("regional", reg, cS), ("global", glo, K * cS))}
    names = [str(n) for n in regions.names]

    def per_region(A):
        return {n: [float(x) for x in A[:, k]] for k, n in enumerate(names)}

    return {
        "c": cs, "params": [K * c for c in cs], "n_train": int(len(train)),
        "n_test": int(len(test)), "regions": names,
        "regional": {"C": Cpool.tolist(), "G": Gr["G"].tolist(), "S": Sr["S"].tolist(),
                     "C_region": per_region(Ck), "G_region": per_region(Gr["G_region"]),
                     "S_region": per_region(Sr["S_region"]), "surface": surf["regional"]},
        "global": {"components": [K * c for c in cs], "C": Cg[[K * c - 1 for c in cs]].tolist(),
                   "G": Gg["G"].tolist(), "S": Sg["S"].tolist(),
                   "G_region": per_region(Gg["G_region"]), "surface": surf["global"]},
    }


def split_train_test(ids, test_fraction=0.2):
    """Deterministic split: every ⌈1/test_fraction⌉-th id is held out. (train, test)."""
    ids = list(ids)
    step = max(2, int(round(1.0 / test_fraction)))
    test = ids[step - 1::step]
    held = set(test)
    return [i for i in ids if i not in held], test


def split_model(load, train_ids, test_ids, regions, reference, params=None, client=None,
                log=None):
    """Everything the evaluation of one split uses, from the training split only.

    The Procrustes mean and the fill model are built by :func:`reduce_model` (the code
    path of the build: generalised Procrustes, warp fills, then fills from the model)
    on ``train_ids`` alone, QC off (the ids are the build's QC-passed scans). The
    training faces are aligned to that mean and filled from that model; the held-out
    faces are aligned to the same mean (similarity, on their own valid vertices) and
    their missing vertices filled from the training-split model — no held-out face
    enters the mean, the fills or the model.

    ``params``: ModelParams or a dict of its fields. Returns dict: train (n, V, 3) mm,
    test (m, V, 3) mm, test_valid (m, V) bool, target (V, 3), model (the training-split
    RegionalModel).
    """
    p = dataclasses.replace(as_model_params(params), qc=False)
    held = set(test_ids)
    if held & set(train_ids):
        raise InputError("the held-out scans must not be in the training split")
    res = reduce_model(load, list(train_ids), regions, reference, p, client, log)
    target, model = res["target"], res["model"]
    train, _ = _prepared(load, list(train_ids), target, model, p.beta)
    test, test_valid = _prepared(load, list(test_ids), target, model, p.beta)
    return {"train": train, "test": test, "test_valid": test_valid, "target": target,
            "model": model}


def evaluate_store(root, c_max=10, test_fraction=0.2, n_samples=100, seed=0, client=None,
                   log=None):
    """:func:`evaluate_faces` on the model's scans, without leaking the held-out faces.

    The build's usable scans (``scans_used``) are split into train/test; the stored
    model (fitted on all of them) is NOT used for anything but its regions and
    parameters: :func:`split_model` rebuilds the Procrustes mean and the fill model on
    the training split, so G(c) is measured on faces that influenced nothing it uses.
    G is measured on the held-out faces' valid vertices only (fit to those vertices
    only), the same vertices for the regional and the global model."""
    info = model_info(root)
    if info is None:
        raise InputError("the store holds no complete model (run `mfm build` first)")
    model = load_model(root)
    ids = list(info["scans_used"])
    train_ids, test_ids = split_train_test(ids, test_fraction)
    if len(train_ids) < 3 or not test_ids:
        raise InputError(f"evaluation needs at least 5 scans in the model, it has {len(ids)}")
    known = {f.name for f in dataclasses.fields(ModelParams)}
    params = {k: v for k, v in (info.get("params") or {}).items() if k in known}
    params["min_scans"] = min(int(params.get("min_scans", 3)), len(train_ids))
    reference = store_reference(root)
    regions = regions_from_arrays(model.region_names, model.weights)
    split = split_model(StoreFaces(root), train_ids, test_ids, regions, reference, params,
                        client, log)
    out = evaluate_faces(split["train"], split["test"], regions, reference.faces, c_max,
                         split["test_valid"], n_samples, seed)
    out["source"] = "store"
    out["split"] = {"train": [str(i) for i in train_ids], "test": [str(i) for i in test_ids],
                    "models_fitted_on": "training split (Procrustes mean, fills, PCA)"}
    return out


def plot_evaluation(result, path):
    """PNG of C, G, S against the number of parameters: regional (K·c) vs global."""
    import matplotlib  # lazy: matplotlib (~1 s) only for the figure
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # lazy: matplotlib, as above

    x = result["params"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    for ax, key, title, unit in zip(axes, "CGS", ("compactness C", "generalisation G",
                                                 "specificity S"), ("fraction", "mm", "mm")):
        ax.plot(x, result["regional"][key], "o-", label=f"regional ({len(result['regions'])} × c)")
        ax.plot(x, result["global"][key], "s--", label="global (same parameters)")
        ax.set_xlabel("parameters (regions × c, or global components)")
        ax.set_ylabel(unit)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(f"mfm evaluate: {result['n_train']} training, {result['n_test']} held-out faces"
                 f" ({result.get('source', '')})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
