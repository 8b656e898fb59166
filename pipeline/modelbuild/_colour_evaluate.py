"""The colour model's quality figures for ``mfm evaluate`` (DESIGN.md §4, issue 27):
compactness, and generalisation and specificity in ΔE (CIEDE2000 on sRGB), of a colour
model refitted on the training split of the store's coloured scans."""
import dataclasses

import numpy as np

from stages.model import colour as MC
from stages.template.regions import regions_from_arrays

from ..store import read_stage
from ._colour import (STAGE, ColourModelParams, StoreColours, _filled, colour_model_info,
                      coloured_scans, reduce_colour, stored_srgb)
from ._evaluate import split_train_test
from ._store import load_model, model_info


def evaluate_colour_store(root, c_max=10, test_fraction=0.2, n_samples=100, seed=0,
                          client=None):
    """Compactness, generalisation and specificity of the colour model (``mfm evaluate``,
    DESIGN.md §4), in ΔE (CIEDE2000 on sRGB) for G and S, c = 1..c_max per region.

    The shape model's scans that have colour are split as shape's are
    (``split_train_test``; at least one held out); the colour model is rebuilt on the
    training split alone (:func:`reduce_colour`, the store's colour-model parameters,
    c_max components), so the held-out colours influence nothing used to evaluate them.
    C(c): the training split's variance kept (:func:`stages.model.colour.colour_compactness`);
    G(c): the held-out colours fitted on their coloured vertices
    (:func:`stages.model.colour.colour_generalisation`), beside the mean colour's error;
    S(c): ``n_samples`` random model colours against the nearest training colour
    (:func:`stages.model.colour.colour_specificity`).

    Returns None without a colour model, a dict with ``reason`` when there are too few
    coloured scans, else a JSON-able dict."""
    info = colour_model_info(root)
    if info is None:
        return None
    shape = model_info(root)
    ids = [sid for sid, _ in coloured_scans(root, list((shape or {}).get("scans_used", [])))]
    train, test = split_train_test(ids, test_fraction)
    if not test and len(ids) >= 4:
        train, test = ids[:-1], ids[-1:]
    if len(train) < 3 or not test:
        return {"reason": f"{len(ids)} coloured scan(s) in the model; the colour evaluation "
                          "needs at least 4"}
    known = {f.name for f in dataclasses.fields(ColourModelParams)}
    stored = {k: v for k, v in (info.get("params") or {}).items() if k in known}
    params = dataclasses.replace(ColourModelParams(**stored), components=int(c_max))
    space = params.space
    model = load_model(root)
    regions = regions_from_arrays(model.region_names, model.weights)
    load = StoreColours(root, space)
    res = reduce_colour(load, train, regions, model.faces, params, client)
    cm = res["model"]
    X, _ = _filled(load, train, res["mean"], cm, params.beta)
    cs = list(range(1, int(c_max) + 1))
    srgb, valid = [], []
    for sid in test:
        a, _ = read_stage(root, sid, STAGE, names=["colour", "valid"])
        srgb.append(stored_srgb(a["colour"]))
        valid.append(np.asarray(a["valid"], bool))
    G = MC.colour_generalisation(cm, space, np.stack(srgb), np.stack(valid), cs)
    S = MC.colour_specificity(cm, space, MC.from_space(X, space), cs, n_samples, seed)
    return {"space": space, "c": cs, "n_train": len(train), "n_test": len(test),
            "C": MC.colour_compactness(cm, X, int(c_max)).tolist(),
            "G": G["G"].tolist(), "G_median": G["G_median"].tolist(),
            "S": S.tolist(), "mean_colour_G": G["mean_colour"],
            "mean_colour_G_median": G["mean_colour_median"], "unit": "ΔE (CIEDE2000, sRGB)",
            "split": {"train": [str(i) for i in train], "test": [str(i) for i in test],
                      "models_fitted_on": "training split (colour mean, fills, PCA)"}}
