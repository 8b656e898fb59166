"""Shared fixtures: the reference, and faces drawn from the ICT identity modes
(test data generation only; the method never sees the modes)."""
import numpy as np
import pytest

from data_synth.face import data_path as synth_data_path
from pipeline.reference import load_reference

V = 6706


@pytest.fixture(scope="module")
def ref():
    return load_reference()


@pytest.fixture(scope="module")
def ict():
    """(neutral (V,3), identity modes (100,V,3)) on the reference vertices, mm."""
    with synth_data_path("ict_synth_identity.npz").open("rb") as fh:
        d = np.load(fh)
        return d["neutral"][:V].astype(np.float64), d["identity_modes"][:, :V].astype(np.float64)
