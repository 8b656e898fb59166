"""The colour model's quality figures (issue 27, `mfm evaluate`): compactness,
generalisation and specificity in ΔE (CIEDE2000) on the synthetic albedo."""
import numpy as np
import pytest

from data_synth import albedo as A
from pipeline.modelbuild._colour import ArrayColours, ColourModelParams, reduce_colour
from stages.model import colour as MC
from stages.template.regions import regions_from_reference


@pytest.fixture(scope="module")
def albedos(ref):
    V = ref.n_vertices
    return np.stack([np.clip(MC.linear_to_srgb(A.albedo_linear(A.draw_traits(
        A.colour_rng(s))))[:V], 0, 1) for s in range(16)])


def test_colour_c_g_s_on_held_out_albedos(ref, albedos):
    regions = regions_from_reference(ref)
    train, test = albedos[:12], albedos[12:]
    ok = np.ones(train.shape[:2], bool)
    model = reduce_colour(ArrayColours(train, ok, "lab"), range(12), regions, ref.faces,
                          ColourModelParams(components=11, chunk=6))["model"]
    cs = [1, 2, 5, 11]
    X = MC.to_space(train, "lab")
    C = MC.colour_compactness(model, X, 11)
    assert np.all(np.diff(C) >= -1e-12) and 0 < C[0] < C[-1] <= 1 + 1e-9
    assert C[-1] > 0.999                   # 11 components of 12 faces keep all their variance
    # a face against itself: the training faces with all components come back exactly
    self_ = MC.colour_generalisation(model, "lab", train[:3], ok[:3], [11])
    assert self_["G"][0] < 0.05 and self_["mean_colour"] > 2
    # held-out faces, with a third of each one's colour missing (fit on the rest)
    tv = np.ones(test.shape[:2], bool)
    tv[:, ::3] = False
    G = MC.colour_generalisation(model, "lab", test, tv, cs)
    assert G["G"][2] < 0.6 * G["mean_colour"]            # c = 5: well below the mean colour
    assert G["G"][0] < G["mean_colour"] and G["G"][2] < G["G"][0]
    assert G["G_median"][2] < G["mean_colour_median"]
    S = MC.colour_specificity(model, "lab", train, cs, n_samples=8, seed=1)
    assert np.all(S > 0) and np.all(np.isfinite(S))
    assert S[0] < MC.colour_specificity(model, "lab", 1 - train, [1], 8, 1)[0]   # nearest is near
    # another space gives other figures, the same shape of result
    lin = reduce_colour(ArrayColours(train, ok, "linear"), range(12), regions, ref.faces,
                        ColourModelParams(space="linear", components=5))["model"]
    Gl = MC.colour_generalisation(lin, "linear", test, tv, [5])
    assert Gl["G"][0] < Gl["mean_colour"] and not np.isclose(Gl["G"][0], G["G"][2])
