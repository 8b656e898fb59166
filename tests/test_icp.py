"""stages.geometry.icp: transforms, mesh helpers, correspondences, ICP recovering known transforms."""
import numpy as np
import pytest

from stages.geometry import icp


def _similarity(deg, scale, t):
    R = icp.rotation_from_vector(np.deg2rad(np.asarray(deg, float)))
    return icp.similarity_matrix(scale, R, t)


def _rot_angle_deg(A, B):
    """Angle between the rotation parts of two similarities."""
    _, Ra, _ = icp.decompose_similarity(A)
    _, Rb, _ = icp.decompose_similarity(B)
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


def test_rotation_and_similarity_helpers():
    w = np.array([0.3, -0.2, 0.5])
    R = icp.rotation_from_vector(w)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R @ w, w)                                   # axis is fixed
    assert np.isclose(np.degrees(np.arccos((np.trace(R) - 1) / 2)), np.degrees(np.linalg.norm(w)))
    T = icp.similarity_matrix(1.3, R, [1, 2, 3])
    s, R2, t = icp.decompose_similarity(T)
    assert np.isclose(s, 1.3) and np.allclose(R2, R) and np.allclose(t, [1, 2, 3])
    p = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(icp.apply_transform(T, p), 1.3 * p @ R.T + [1, 2, 3])
    n = icp.transform_normals(T, p / np.linalg.norm(p, axis=1, keepdims=True))
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)


def test_mesh_helpers():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    assert np.allclose(icp.vertex_normals(v, f), [0, 0, 1])
    assert icp.boundary_vertices(f, 4).all()
    # closed tetrahedron: no boundary; remove one face: its three vertices are boundary
    tv = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    tf = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    assert not icp.boundary_vertices(tf, 4).any()
    assert icp.boundary_vertices(tf[1:], 4).sum() == 3
    # outward normals of the closed tetrahedron point away from its centroid
    n = icp.vertex_normals(tv, tf)
    assert (np.einsum("ij,ij->i", n, tv - tv.mean(0)) > 0).all()


def test_check_mesh_errors():
    v = np.zeros((4, 3))
    f = np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match=r"vertices must have shape \(n, 3\)"):
        icp.check_mesh(np.zeros((4, 2)), f)
    with pytest.raises(ValueError, match=r"faces must have shape \(m, 3\)"):
        icp.check_mesh(v, np.array([[0, 1]]))
    with pytest.raises(ValueError, match="integer"):
        icp.check_mesh(v, f.astype(float))
    with pytest.raises(ValueError, match="out of range"):
        icp.check_mesh(v, np.array([[0, 1, 4]]))
    bad = v.copy()
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        icp.check_mesh(bad, f)


def test_match_rejections():
    # target: a flat grid (z = 0) with its border; source points above it
    g = np.mgrid[0:21, 0:21].reshape(2, -1).T.astype(float)
    v = np.c_[g, np.zeros(len(g))]
    idx = np.arange(441).reshape(21, 21)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    f = np.r_[np.c_[a, c, d], np.c_[a, d, b]]
    tg = icp.build_target(v, f)
    assert tg.boundary.sum() == 80
    pts = np.array([[10, 10, 0.5], [0, 10, 0.2], [10, 10, 8.0], [5, 5, 0.3], [12, 12, 0.4]])
    nrm = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 0, 1.0]])
    n_up = np.sign(tg.normals[0, 2])
    m = icp.match(tg, pts, nrm * n_up, max_distance=5.0, k_median=np.inf)
    # 0 ok; 1 on the border; 2 too far; 3 normal at 90 degrees; 4 ok
    assert m.inlier.tolist() == [True, False, False, False, True]
    assert np.allclose(np.abs(m.residual[[0, 4]]), [0.5, 0.4])
    # median rule: a point 4 mm off among points 0.5 mm off is rejected with k = 3
    pts2 = np.array([[5, 5, 0.5], [6, 6, 0.5], [7, 7, 0.5], [8, 8, 4.0]])
    m2 = icp.match(tg, pts2, None, k_median=3.0, min_cutoff=0.1)
    assert m2.inlier.tolist() == [True, True, True, False]


def test_icp_recovers_similarity(ref):
    rng = np.random.default_rng(1)
    T = _similarity([8, -12, 5], 1.07, [5.0, -3.0, 8.0])
    tv = icp.apply_transform(T, ref.vertices)
    tv += rng.normal(0, 0.05, tv.shape)                       # light noise on the target
    tg = icp.build_target(tv, ref.faces)
    sub = rng.choice(len(ref.vertices), 1500, replace=False)
    res = icp.icp(ref.vertices[sub], ref.normals[sub], tg, model="similarity", n_iter=60,
                  tol=1e-5)
    s, _, t = icp.decompose_similarity(res.transform)
    assert abs(s - 1.07) < 2e-3
    assert _rot_angle_deg(res.transform, T) < 0.15
    # points move by < 0.1 mm over the face
    err = np.linalg.norm(icp.apply_transform(res.transform, ref.vertices)
                         - icp.apply_transform(T, ref.vertices), axis=1)
    assert err.max() < 0.2 and np.median(err) < 0.08
    assert res.rms < 0.2 and res.inlier_fraction > 0.9
    # the rigid model cannot absorb the scale: clearly worse
    rig = icp.icp(ref.vertices[sub], ref.normals[sub], tg, model="rigid", n_iter=60)
    assert rig.rms > 2 * res.rms


def test_icp_recovers_affine(ref):
    A = _similarity([4, 6, -3], 1.0, [2.0, 1.0, -4.0])
    A[:3, :3] = A[:3, :3] @ np.array([[1.06, 0.03, 0.0], [0.0, 0.95, 0.02], [0.01, 0.0, 1.03]])
    tg = icp.build_target(icp.apply_transform(A, ref.vertices), ref.faces)
    rng = np.random.default_rng(2)
    sub = rng.choice(len(ref.vertices), 2000, replace=False)
    sim = icp.icp(ref.vertices[sub], ref.normals[sub], tg, model="similarity", n_iter=50)
    aff = icp.icp(ref.vertices[sub], ref.normals[sub], tg, sim.transform, model="affine",
                  n_iter=80, tol=1e-6)
    assert np.abs(aff.transform[:3, :3] - A[:3, :3]).max() < 2e-3
    assert np.abs(aff.transform[:3, 3] - A[:3, 3]).max() < 0.3
    assert aff.rms < 0.05 < sim.rms
    # the grouped (regularised) solver with lambda = 0 gets the same
    x = icp.apply_transform(sim.transform, ref.vertices[sub])
    xn = icp.transform_normals(sim.transform, ref.normals[sub])
    Tg, m, _ = icp.grouped_affine_icp(x, xn, tg, n_iter=80, tol=1e-6, k_median=3.0)
    G = Tg[0] @ sim.transform
    assert np.abs(G[:3, :3] - A[:3, :3]).max() < 2e-3
    assert np.abs(G[:3, 3] - A[:3, 3]).max() < 0.3


def test_solve_affine_batched_matches_single_and_regularisation():
    rng = np.random.default_rng(3)
    k = 200
    src = rng.normal(size=(k, 3)) * 10
    n = rng.normal(size=(k, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    A = np.eye(4)
    A[:3, :3] += rng.normal(0, 0.05, (3, 3))
    A[:3, 3] = [1.0, -2.0, 0.5]
    dst = icp.apply_transform(A, src)
    groups = np.repeat([0, 2], k // 2)                    # group 1 empty
    Tb = icp.solve_affine(src, dst, n, groups=groups, n_groups=3)
    T0 = icp.solve_affine(src[:100], dst[:100], n[:100])[0]
    assert np.allclose(Tb[0], T0) and np.allclose(Tb[1], np.eye(4))
    assert np.allclose(Tb[0], A, atol=1e-6) and np.allclose(Tb[2], A, atol=1e-6)
    # strong Tikhonov pulls the solution to the identity
    Tr = icp.solve_affine(src, dst, n, regularization=1e6)[0]
    assert np.abs(Tr - np.eye(4)).max() < 1e-3
    # similarity batched: identity for an empty group, exact for a pure translation
    D = icp.solve_similarity_batched(src, src + [0.5, 0, 0], np.tile([1.0, 0, 0], (k, 1)),
                                     groups=np.repeat([0, 1], k // 2), n_groups=3)
    assert np.allclose(D[0][:3, 3], [0.5, 0, 0], atol=1e-9) and np.allclose(D[2], np.eye(4))


def test_batched_solvers_equal_and_unequal_groups_agree():
    """The equal-size fast path and the general path give the same per-group solves."""
    rng = np.random.default_rng(4)
    src = rng.normal(size=(90, 3)) * 10
    n = rng.normal(size=(90, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    dst = src + rng.normal(0, 0.3, src.shape)
    w = rng.uniform(0.5, 1.0, 90)
    for groups in (np.repeat([0, 1, 2], 30), np.repeat([0, 1, 2], [30, 15, 45])):
        Ta = icp.solve_affine(src, dst, n, w, groups=groups, n_groups=3, regularization=0.1)
        Ts = icp.solve_similarity_batched(src, dst, n, w, groups=groups, n_groups=3)
        for g in range(3):
            i = groups == g
            assert np.allclose(Ta[g], icp.solve_affine(src[i], dst[i], n[i], w[i],
                                                       regularization=0.1)[0])
            assert np.allclose(Ts[g], icp.solve_similarity(src[i], dst[i], n[i], w[i]))


def test_transform_grouped_equals_per_point_transforms():
    """Equal-size groups (batched products) and ragged groups give T_g x and A_g^-T n."""
    rng = np.random.default_rng(3)
    G, P = 6, 9
    T = np.tile(np.eye(4), (G, 1, 1))
    T[:, :3, :3] += rng.normal(0, 0.3, (G, 3, 3))
    T[:, :3, 3] = rng.normal(0, 5, (G, 3))
    x = rng.normal(0, 10, (G * P, 3))
    n = rng.normal(0, 1, (G * P, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    for groups in (np.repeat(np.arange(G), P), np.sort(rng.integers(0, G, G * P))):
        y, yn = icp.transform_grouped(T, groups, x, n)
        for i in range(0, G * P, 5):
            A = T[groups[i], :3, :3]
            assert np.allclose(y[i], A @ x[i] + T[groups[i], :3, 3])
            m = np.linalg.solve(A.T, n[i])
            assert np.allclose(yn[i], m / np.linalg.norm(m))
