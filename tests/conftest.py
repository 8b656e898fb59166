"""Shared fixtures: the reference, and faces drawn from the ICT identity modes
(test data generation only; the method never sees the modes).

Every test runs from an empty temporary folder (``_outside_the_checkout``): no
test may find the checkout's ``catalog.yaml``, ``data/`` or ``store/`` through
the current folder, so a checkout after `mfm build` tests the same as a fresh
clone. Files of the test suite are found from ``__file__``."""
import os

import numpy as np
import pytest

import pipeline.cmd_build  # noqa: F401  the commands' --<stage>-<parameter> options are made
import pipeline.cmd_register  # noqa: F401  from the stage table at import: before any test stubs it
from data_synth.face import data_path as synth_data_path
from pipeline.reference import load_reference

V = 6706
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="session", autouse=True)
def _outside_the_checkout(tmp_path_factory):
    """The whole session runs in an empty temporary folder (session scope: before any
    module fixture), and subprocesses import this checkout's code from there."""
    cwd = tmp_path_factory.mktemp("cwd")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(cwd)
        path = os.environ.get("PYTHONPATH")
        mp.setenv("PYTHONPATH", REPO + (os.pathsep + path if path else ""))
        yield cwd


@pytest.fixture(scope="module")
def ref():
    return load_reference()


@pytest.fixture(scope="module")
def ict():
    """(neutral (V,3), identity modes (100,V,3)) on the reference vertices, mm."""
    with synth_data_path("ict_synth_identity.npz").open("rb") as fh:
        d = np.load(fh)
        return d["neutral"][:V].astype(np.float64), d["identity_modes"][:, :V].astype(np.float64)
