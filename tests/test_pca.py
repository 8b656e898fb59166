"""Incremental PCA summaries = batch SVD; merge order; Procrustes; projection."""
import numpy as np
import pytest

from stages.model import pca
from stages.geometry.procrustes import apply_similarity, generalized_procrustes, similarity_procrustes


def low_rank(n, d, rank, seed=0):
    rng = np.random.default_rng(seed)
    scales = np.geomspace(30.0, 0.5, rank)
    return (rng.standard_normal((n, rank)) * scales) @ np.linalg.qr(
        rng.standard_normal((d, rank)))[0].T + rng.standard_normal(d) * 10


def principal_angles(A, B):
    """Largest principal angle (rad) between the row spaces of A, B (orthonormal rows)."""
    s = np.linalg.svd(A @ B.T, compute_uv=False)
    return float(np.arccos(np.clip(s.min(), -1.0, 1.0)))


def chunked(X, size, rank):
    return [pca.summarize(X[i:i + size], rank) for i in range(0, len(X), size)]


def test_incremental_equals_batch_when_rank_covers_data():
    X = low_rank(90, 400, 20)
    batch = np.linalg.svd(X - X.mean(0), full_matrices=False)
    inc = pca.merge_tree(chunked(X, 13, 32), 32)          # r = 32 >= rank 20
    var_b = batch[1][:20] ** 2 / 89
    assert inc.n == 90
    np.testing.assert_allclose(inc.mean, X.mean(0), atol=1e-10)
    assert np.max(np.abs(inc.variances[:20] / var_b - 1)) <= 1e-6
    for c in (1, 5, 20):
        assert principal_angles(inc.vt[:c], batch[2][:c]) <= 1e-4
    assert len(inc.s) == 20            # numerically zero directions are dropped


def test_truncated_reduction_keeps_the_dominant_subspace():
    X = low_rank(120, 300, 40, seed=1)
    batch = np.linalg.svd(X - X.mean(0), full_matrices=False)
    inc = pca.merge_tree(chunked(X, 10, 25), 25)            # r = 25 < rank 40
    assert principal_angles(inc.vt[:3], batch[2][:3]) < 0.05
    assert np.max(np.abs(inc.variances[:3] / (batch[1][:3] ** 2 / 119) - 1)) < 0.02
    # and truncation really loses something further down: a test that could fail
    assert principal_angles(inc.vt[:25], batch[2][:25]) > 1e-3


def test_tree_and_sequential_merge_give_the_same_summary():
    X = low_rank(70, 200, 15, seed=2)
    parts = chunked(X, 9, 20)
    tree = pca.merge_tree(parts, 20)
    seq = parts[0]
    for p in parts[1:]:
        seq = pca.merge(seq, p, 20)
    rev = parts[-1]
    for p in parts[-2::-1]:
        rev = pca.merge(p, rev, 20)
    for other in (seq, rev):
        np.testing.assert_allclose(other.mean, tree.mean, atol=1e-10)
        np.testing.assert_allclose(other.s, tree.s, rtol=1e-9)
        assert principal_angles(other.vt, tree.vt) <= 1e-6


def test_merge_with_an_empty_summary_and_single_faces():
    X = low_rank(8, 50, 5, seed=3)
    empty = pca.summarize(np.zeros((0, 50)), 10)
    one_by_one = pca.merge_tree([pca.summarize(x[None], 10) for x in X], 10)
    full = pca.summarize(X, 10)
    np.testing.assert_allclose(pca.merge(empty, full, 10).s, full.s)
    np.testing.assert_allclose(one_by_one.s, full.s, rtol=1e-9)
    np.testing.assert_allclose(one_by_one.mean, full.mean, atol=1e-12)


def random_similarity(rng):
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return rng.uniform(0.8, 1.25), Q, rng.uniform(-100, 100, 3)


def test_similarity_procrustes_recovers_a_known_transform():
    rng = np.random.default_rng(4)
    X = rng.standard_normal((500, 3)) * [60, 80, 30]
    s, R, t = random_similarity(rng)
    Y = apply_similarity(X, s, R, t)
    w = rng.random(500) > 0.4
    Y_bad = Y.copy()
    Y_bad[~w] += 1000.0                                     # ignored (weight 0)
    s2, R2, t2 = similarity_procrustes(X, Y_bad, w)
    assert abs(s2 - s) < 1e-10 and np.abs(R2 - R).max() < 1e-10 and np.abs(t2 - t).max() < 1e-8
    with pytest.raises(ValueError):
        similarity_procrustes(X[:2], Y[:2])


def test_generalized_procrustes_removes_pose():
    rng = np.random.default_rng(5)
    base = rng.standard_normal((300, 3)) * [60, 80, 30]
    shapes = base + rng.standard_normal((12, 300, 3)) * 2.0
    posed = np.stack([apply_similarity(f, *random_similarity(rng)) for f in shapes])
    valid = rng.random((12, 300)) > 0.2
    aligned, T = generalized_procrustes(posed, valid, n_iter=5, reference=base)
    assert len(T) == 12
    # aligned faces agree with the unposed shapes up to one common similarity ≈ identity
    err = np.linalg.norm(aligned - shapes, axis=2).mean()
    spread = np.linalg.norm(posed - shapes, axis=2).mean()
    assert err < 1.0 and spread > 20


def tiny_model(n_faces=6, c=5, seed=6):
    """Two overlapping 'regions' on a 40-vertex strip and a model spanning n-1 dims."""
    rng = np.random.default_rng(seed)
    V = 40
    w = np.zeros((V, 2))
    w[:, 0] = np.clip((25 - np.arange(V)) / 10, 0, 1)
    w[:, 1] = 1 - w[:, 0]
    ids = [np.flatnonzero(w[:, k] > 0) for k in range(2)]
    faces = rng.standard_normal((n_faces, V, 3)) * 5
    model = pca.fit_model(faces, np.array(["a", "b"]), ids, w, np.zeros((0, 3), int), c, 16)
    return model, faces, rng


def test_project_reconstruct_round_trip_in_the_model_span():
    model, faces, rng = tiny_model()
    coef = rng.standard_normal(6)
    coef /= coef.sum()                                  # affine combination: stays in span
    face = np.einsum("n,nvk->vk", coef, faces)
    W = pca.project(model, face)
    assert W.shape == (5, 2)
    np.testing.assert_allclose(pca.reconstruct(model, W), face, atol=1e-9)
    # a face outside the span is not reproduced (the check can fail)
    off = face + rng.standard_normal(face.shape)
    assert np.abs(pca.reconstruct(model, pca.project(model, off)) - off).max() > 0.5
    # the partial fit on 60% of the vertices, no prior, finds the same parameters
    valid = rng.random(40) < 0.6
    Wp = pca.project_partial(model, face, valid, beta=0.0)
    np.testing.assert_allclose(Wp, W, atol=1e-6)
    # a strong prior pulls the parameters towards the mean (0)
    Wb = pca.project_partial(model, face, valid, beta=1e6)
    assert np.abs(Wb).max() < 0.1 * np.abs(W).max()


def test_global_model_and_truncate_shapes():
    model, faces, _ = tiny_model(n_faces=10, c=9)
    g = pca.global_model(faces, np.zeros((0, 3), int), n_components=9)
    assert g.n_regions == 1 and g.components[0].shape == (120, 9)
    P = g.components[0]
    np.testing.assert_allclose(P.T @ P, np.eye(9), atol=1e-10)
    assert pca.truncate(model, 3).components[1].shape[1] == 3
    np.testing.assert_allclose(g.mean_face(), faces.mean(0), atol=1e-10)


def test_align_to_model_undoes_a_pose():
    model, faces, rng = tiny_model(n_faces=8, c=5)
    target = model.mean_face()
    s, R, t = random_similarity(rng)
    posed = apply_similarity(target, s, R, t)
    aligned, (s2, _, _) = pca.align_to_model(model, posed)
    np.testing.assert_allclose(aligned, target, atol=1e-8)
    assert abs(s2 * s - 1) < 1e-10
