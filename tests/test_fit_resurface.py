"""stages.applications.resurface (issue 30 item 4): a registered face moved into the
model's correspondence: the slide along the surface undone, outliers along the normal
left out. Faces from the ICT identity modes (data generation only)."""
import numpy as np
import pytest

from helpers import ict_faces
from stages import applications as A
from stages.geometry.mesh import vertex_normals
from stages.template.regions import regions_from_reference


@pytest.fixture(scope="module")
def basis(ict, ref):
    from pipeline import modelbuild as mb

    res = mb.build_from_arrays(ict_faces(ict, 60, seed=1), None, regions_from_reference(ref),
                               ref, {"chunk": 30, "fill_rounds": 1, "qc": False,
                                     "procrustes_rounds": 0})
    return A.model_basis(res["model"])


def test_resurface_undoes_a_slide_and_leaves_out_outliers(basis, ict, ref):
    rng = np.random.default_rng(0)
    # a face of the model (its correspondence), slid and with spikes along the normal
    face = basis.mean + (basis.basis @ (basis.prior_sd * rng.standard_normal(
        basis.basis.shape[1]))).reshape(-1, 3)
    n = vertex_normals(face, ref.faces)
    # a smooth slide of ~2 mm along the surface (the tangential part of a smooth field)
    c = ref.vertices.mean(0)
    field = 2.0 * np.sin((ref.vertices - c) @ np.array([[0.05, 0.0, 0.02], [0.0, 0.04, 0.0],
                                                         [0.01, 0.0, 0.03]]))
    tang = field - n * np.einsum("ij,ij->i", field, n)[:, None]
    slid = face + tang
    valid = rng.random(len(face)) > 0.2
    spikes = rng.choice(np.flatnonzero(valid), 40, replace=False)
    slid[spikes] += 12.0 * n[spikes]
    y, kept = A.resurface(basis, slid, valid, ref.faces)
    ok = valid.copy()
    ok[spikes] = False
    err_in = np.sqrt(np.mean(np.sum((slid - face)[ok] ** 2, 1)))
    err_out = np.sqrt(np.mean(np.sum((y - face)[ok] ** 2, 1)))
    assert err_in > 1.0 and err_out < 0.3 * err_in, (err_out, err_in)
    assert not kept[spikes].any() and not kept[~valid].any()
    assert kept[valid].mean() > 0.9
    assert np.max(np.linalg.norm(y[spikes] - face[spikes], axis=1)) < 4.0
    # a face already in the model's correspondence and on its span is kept as it is
    g = basis.mean + (basis.basis @ (basis.prior_sd * rng.standard_normal(basis.basis.shape[1])))\
        .reshape(-1, 3)
    y2, kept2 = A.resurface(basis, g, np.ones(len(g), bool), ref.faces, beta=1e-6)
    assert kept2.all() and np.max(np.abs(y2 - g)) < 1e-3
