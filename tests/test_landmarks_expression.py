"""stages.registration.landmarks, stage 2b: the reference's expression blendshapes as a
prior (issue 28 item 2) against the synthetic truth; a reference without blendshapes
registers exactly as with the prior off."""
import dataclasses

import numpy as np
import pytest

from stages.geometry import icp
from stages.registration.landmarks import LandmarkParams, find_landmarks
from stages.registration.landmarks._expression import (MODES_KEY, expression_sample,
                                                       fit_expression, reference_modes)

CORNERS = [48, 54]                     # outer mouth corners (Multi-PIE 49, 55)
OFF = LandmarkParams(expression_iterations=0)


def _without_modes(ref):
    extras = {k: v for k, v in ref.extras.items() if k != MODES_KEY}
    return dataclasses.replace(ref, extras=extras)


def test_fit_recovers_a_smile_of_the_reference(ref):
    """The reference smiling (mouthSmile L/R 0.7) under a known similarity: the fitted
    weights put the smile on mouthSmile (>= 0.45 each) and the deformed sample lies on
    the scan (median 0.3 mm, from 3.5 mm at the neutral reference)."""
    from pipeline.reference import load_blendshapes

    names = [str(n) for n in load_blendshapes()[0]]
    modes = reference_modes(ref)
    w0 = np.zeros(len(modes))
    smile = [names.index("mouthSmile_L"), names.index("mouthSmile_R")]
    w0[smile] = 0.7
    G = icp.similarity_matrix(1.05, icp.rotation_from_vector([0.1, -0.3, 0.05]), [5., -3, 20])
    v = icp.apply_transform(G, ref.vertices + np.tensordot(w0, modes, axes=1))
    target = icp.build_target(v, ref.faces)
    p = LandmarkParams()
    sel = expression_sample(ref, p)
    w = fit_expression(G, target, ref, modes, sel, p)
    assert w.shape == (len(modes),) and (w >= 0).all() and (w <= 1).all()
    assert w[smile].min() >= 0.45, w[smile]

    def off(weights):
        x = icp.apply_transform(G, ref.vertices + np.tensordot(weights, modes, axes=1))
        return np.linalg.norm(x - v, axis=1)[sel]

    moving = np.linalg.norm(np.tensordot(w0, modes, axes=1), axis=1)[sel] > 2.0
    assert np.median(off(np.zeros_like(w))[moving]) > 3.0
    assert np.median(off(w)[moving]) < 1.0


@pytest.fixture(scope="module")
def smile_scans():
    """Two realistic synthetic smile scans (data_synth.expressions, seed 28; subjects
    whose smile is strong), cleaned, with their true landmarks."""
    from data_synth.expressions import make_expression_scan
    from stages.registration.cleanup import cleanup

    out = []
    for subject in (2, 8):
        s = make_expression_scan(28, subject, "smile")
        cl = cleanup(s.vertices, s.faces)
        out.append((cl.vertices, cl.faces, s.truth["landmarks"]))
    return out


def test_smile_mouth_corners_with_the_prior(ref, smile_scans):
    """With the ICT blendshapes of the built-in reference the mouth corners of a smile
    land within 5 mm of the truth (each corner of 2 scans), their
    mean error below 0.4 x that of the same stage without the prior, which leaves them
    9-14 mm off (the local patches cannot follow corners pulled back along the
    cheek); the inner-51 median improves too."""
    for v, f, truth in smile_scans:
        on = find_landmarks(v, f, ref)
        off = find_landmarks(v, f, ref, OFF)
        e_on = np.linalg.norm(on.landmarks - truth, axis=1)
        e_off = np.linalg.norm(off.landmarks - truth, axis=1)
        assert e_on[CORNERS].max() < 5.0, e_on[CORNERS]
        assert e_off[CORNERS].mean() > 8.0, e_off[CORNERS]
        assert e_on[CORNERS].mean() < 0.4 * e_off[CORNERS].mean()
        assert np.median(e_on[17:]) < np.median(e_off[17:])
        assert len(on.expression_weights) == 53 and off.expression_weights == ()


def test_a_reference_without_blendshapes_registers_as_with_the_prior_off(ref, smile_scans):
    """A user template without ``expression_modes`` is unchanged by the prior: the
    same landmarks, bit for bit, as the stage with ``expression_iterations=0``."""
    v, f, _ = smile_scans[0]
    plain = _without_modes(ref)
    a = find_landmarks(v, f, plain)
    b = find_landmarks(v, f, ref, OFF)
    assert a.expression_weights == () and np.array_equal(a.landmarks, b.landmarks)
    assert np.array_equal(a.local, b.local)


def test_blendshapes_of_the_wrong_shape_are_refused(ref, smile_scans):
    v, f, _ = smile_scans[0]
    bad = dataclasses.replace(ref, extras={**ref.extras, MODES_KEY: np.zeros((3, 10, 3))})
    with pytest.raises(ValueError, match="expression_modes"):
        find_landmarks(v, f, bad)
    with pytest.raises(ValueError, match="expression_iterations"):
        LandmarkParams(expression_iterations=-1)
    with pytest.raises(ValueError, match="expression_regularization"):
        LandmarkParams(expression_regularization=-0.1)
