"""Building blocks of the calibration on constructed point sets: rigid fit, spanning tree, Eq. 8 Jacobians, solvers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from spark_cli.calib.dense import Associations
from spark_cli.calib.posegraph import Edge, spanning_tree
from spark_cli.calib.rigidfit import kabsch, ransac_rigid
from spark_cli.calib.solver import Matches, Problem, residuals, solve
from spark_cli.geometry import se3


def random_pose(rng, rot=0.5, trans=1.0):
    return se3.from_rotvec_t(np.r_[rng.normal(0, rot, 3), rng.normal(0, trans, 3)])


def test_kabsch_exact_and_ransac_with_outliers():
    rng = np.random.default_rng(0)
    T = random_pose(rng)
    P = rng.uniform(-2, 2, (400, 3)) + [0, 0, 3]
    Q = se3.apply(T, P)
    np.testing.assert_allclose(kabsch(P, Q), T, atol=1e-10)
    # 95 % outliers (wide-baseline keypoints): plain sampling would need ~10^5 hypotheses; compatibility seeding finds it.
    bad = rng.random(400) < 0.95
    Qn = Q + rng.normal(0, 0.003, Q.shape)
    Qn[bad] = rng.uniform(-2, 2, (bad.sum(), 3)) + [0, 0, 3]
    fit = ransac_rigid(P, Qn, 0.02, 1000, rng, min_inliers=8, seeds=100)
    assert fit is not None
    r, t = se3.pose_error(fit.T, T)
    assert r < 0.5 and t < 0.01
    assert fit.inliers[~bad].mean() > 0.9 and fit.inliers[bad].mean() < 0.01


def test_spanning_tree_composes_strongest_chain():
    rng = np.random.default_rng(1)
    G = np.stack([np.eye(4)] + [random_pose(rng) for _ in range(3)])
    rel = lambda i, j: se3.inverse(G[i]) @ G[j]
    wrong = rel(0, 3) @ random_pose(rng, 0.2, 0.3)
    edges = [Edge(0, 1, rel(0, 1), 50, np.eye(6) * 1e-4), Edge(1, 2, rel(1, 2), 40, np.eye(6) * 1e-4),
             Edge(2, 3, rel(2, 3), 30, np.eye(6) * 1e-4), Edge(0, 3, wrong, 5, np.eye(6) * 1e-4)]  # weak, wrong edge
    poses, covs, tree = spanning_tree(5, edges, 0)
    for k in range(4):
        np.testing.assert_allclose(poses[k], G[k], atol=1e-10)
    assert poses[4] is None and len(tree) == 3
    assert np.trace(covs[3]) > np.trace(covs[1])  # uncertainty grows along the chain


def _problem(rng, T0, x_true=None):
    """len(T0) cameras (free: 1 and 2); sparse matches and point-to-plane associations generated from the true poses G."""
    N = len(T0)
    K = np.tile(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), (N, 1, 1))
    G = T0 if x_true is None else x_true
    M = 300
    i = rng.integers(0, N, M)
    j = (i + rng.integers(1, N, M)) % N
    X = rng.uniform(-1, 1, (M, 3)) + [0, 0, 4]  # world points
    p_i = np.stack([se3.apply(se3.inverse(G[a]), x[None])[0] for a, x in zip(i, X)])
    p_j = np.stack([se3.apply(se3.inverse(G[b]), x[None])[0] for b, x in zip(j, X)])
    uv = lambda p: p[:, :2] / p[:, 2:] * 500 + [320, 240]
    m = Matches(i, j, uv(p_i), uv(p_j), p_i, p_j)
    n = rng.normal(size=(M, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    n_j = np.stack([G[b][:3, :3].T @ v for b, v in zip(j, n)])
    d = Associations(i, j, p_i, p_j, n_j, np.full(M, 0.002))
    return Problem(T0, [1, 2], K, m, d, lam=1.0)


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(2)
    G = np.stack([np.eye(4), random_pose(rng), random_pose(rng)])
    prior = np.stack([g @ random_pose(rng, 0.05, 0.05) for g in G])
    pb = _problem(rng, G)
    pb.prior, pb.prior_sqrt_info = prior, np.tile(np.eye(6) * 5, (3, 1, 1))
    pb.temp, pb.temp_sqrt_info, pb.mu = prior, np.tile(np.eye(6) * 2, (3, 1, 1)), 0.5
    r, J = residuals(pb, np.zeros(12))
    Jn = np.zeros_like(J.toarray())
    for k in range(12):
        e = np.zeros(12)
        e[k] = 1e-6
        Jn[:, k] = (residuals(pb, e)[0] - residuals(pb, -e)[0]) / 2e-6
    np.testing.assert_allclose(J.toarray(), Jn, atol=1e-4 * np.abs(Jn).max())


@pytest.mark.parametrize("method", ["lm", "scipy"])
def test_solver_recovers_poses_and_methods_agree(method):
    rng = np.random.default_rng(3)
    G = np.stack([np.eye(4), random_pose(rng, 0.1, 0.3), random_pose(rng, 0.1, 0.3)])  # all see the points at z ~ 4 m
    start = np.stack([G[0]] + [g @ random_pose(rng, 0.03, 0.05) for g in G[1:]])
    pb = _problem(rng, G)
    pb.T0 = start
    sol = solve(pb, 50, method)
    r, t = se3.pose_error(sol.T, G)
    assert r.max() < 1e-5 and t.max() < 1e-6, (r, t)


@pytest.mark.parametrize("seed,ncam", [(4, 3), (5, 3), (6, 4), (7, 5), (8, 5)])
def test_normal_equations_equal_the_sparse_jacobian_products(seed, ncam):
    """The LM forms J^T W J and J^T W r straight from the residual blocks (the dense ones per camera pair in the
    target's frame, _dense_normal; unsorted input, pairs with fixed cameras included); they must equal the
    products of the sparse Jacobian least_squares gets (checked against finite differences above), Huber weights W.
    With and without the keypoint matches (their rows would otherwise dwarf the dense ones' errors)."""
    from spark_cli.calib.solver import _huber, _normal_eqs

    rng = np.random.default_rng(seed)
    G = np.stack([np.eye(4)] + [random_pose(rng, 0.1, 0.3) for _ in range(ncam - 1)])  # all see the points
    start = np.stack([G[0]] + [g @ random_pose(rng, 0.02, 0.02) for g in G[1:]])  # some residuals beyond Huber's k
    full = _problem(rng, G)
    x = rng.normal(0, 1e-3, 12)
    for matches in (full.matches, None):
        pb = Problem(start, [1, 2], full.K, matches, full.dense, lam=1.7)  # cameras 3, 4: associated, fixed (like the reference)
        pb.prior, pb.prior_sqrt_info = G, np.tile(np.eye(6) * 5, (ncam, 1, 1))
        pb.temp, pb.temp_sqrt_info, pb.mu = G, np.tile(np.eye(6) * 2, (ncam, 1, 1)), 0.5
        r, J = residuals(pb, x)
        cost, w = _huber(r, pb.robust_k)
        assert 0 < (w < 1).sum() < len(w)  # both branches of the robust loss are exercised
        J = J.toarray()
        c2, g, H, H_geo, m = _normal_eqs(pb, x)
        assert m == len(r) and c2 == pytest.approx(cost, rel=1e-12)
        np.testing.assert_allclose(H, J.T @ (w[:, None] * J), rtol=1e-9, atol=1e-9 * np.abs(H).max())
        np.testing.assert_allclose(g, J.T @ (w * r), rtol=1e-9, atol=1e-9 * np.abs(g).max())
        geo = slice(0, len(r) - 24)  # the last rows: L_net and L_temp, 6 each for the two free cameras
        np.testing.assert_allclose(H_geo, J[geo].T @ (w[geo, None] * J[geo]), rtol=1e-9, atol=1e-9 * np.abs(H_geo).max())


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_grouped_dense_rows_are_the_per_row_formula_bit_for_bit(seed):
    """solver._dense_sorted (the normal equations' dense rows, turned per camera-pair run, coordinates first) gives
    exactly the bits of _dense_block's per-row formula (gathered rotations, np.einsum), in group order: the solver's
    path through a calibration, and so its outcome, does not move (a plain-wall rig's refinement sits in a shallow
    valley where a last-bit change of the normal equations moved a camera 0.4 mm and flipped its creep check)."""
    from spark_cli.calib.solver import _dense_block, _dense_sorted, _poses

    rng = np.random.default_rng(seed)
    N = 5
    G = np.stack([np.eye(4)] + [random_pose(rng, 0.3, 1.0) for _ in range(N - 1)])
    M = 4000
    i = rng.integers(0, N, M)
    j = (i + rng.integers(1, N, M)) % N
    if seed % 2:  # in pair order (one frame's associate): no reordering needed; even seeds: in any order
        o = np.lexsort((j, i))
        i, j = i[o], j[o]
    n = rng.normal(size=(M, 3))
    d = Associations(i, j, rng.normal(size=(M, 3)) + [0, 0, 3], rng.normal(size=(M, 3)) + [0, 0, 3], n / np.linalg.norm(n, axis=1, keepdims=True),
                     rng.uniform(0.002, 0.02, M))
    # even seeds: camera 3 fixed like the reference (its rows and the reference's share groups: runs interleave)
    pb = Problem(G, [1, 2, 3, 4] if seed % 2 else [1, 2, 4], np.tile(np.eye(3), (N, 1, 1)), None, d, lam=1.3)
    for _ in range(2):  # the second evaluation reuses the cached order and buffer
        T = _poses(pb, rng.normal(0, 1e-2, 6 * len(pb.free)))
        r0, cams, _ = _dense_block(pb, T, np.sqrt(pb.lam))
        r1, _, _, (A, rows, rr, _, _) = _dense_sorted(pb, T, np.sqrt(pb.lam))
        A0 = np.concatenate([J.reshape(M, 6) for _, J in cams], axis=1)
        order = np.arange(M) if rows is None else rows
        assert (rows is None) == bool(seed % 2)
        assert np.array_equal(r1, r0) and np.array_equal(rr, r0[order, 0]) and np.array_equal(A, A0[order])


def test_dense_points_and_normals_on_a_tilted_plane():
    """Depth of a tilted plane with a step: the patch-mean points stay on the plane, the normals (taken only at
    looked-up pixels) are the plane's, facing the camera; pixels whose patch meets the step or the border are
    not used; two cameras seeing the plane associate with zero point-to-plane residual."""
    from spark_cli.calib import dense

    H, W = 60, 80
    K = np.array([[70.0, 0, 39.5], [0, 70, 29.5], [0, 0, 1]])
    nrm = np.array([0.2, -0.3, -1.0]) / np.linalg.norm([0.2, -0.3, -1.0])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    depth = (2.0 / -(rays @ nrm)).astype(np.float32)  # n . X = -2 m
    depth[:, 60:] += 0.5  # a step: occlusion boundary at column 60
    views = dense.prepare([depth, depth], np.stack([K, K]), 200, np.random.default_rng(0))
    valid = views.valid.reshape(2, H, W)[0].numpy()
    # Patches touching the step's flagged columns (59, 60) are those of columns 56-63.
    assert not valid[:3].any() and not valid[:, :3].any() and not valid[:, 56:64].any()
    assert valid[10:50, 10:56].all() and valid[10:50, 64:77].all()
    flat = torch.nonzero(views.valid).squeeze(1)[:500]
    P, N = views.pts[flat].double().numpy(), views.normals(flat).double().numpy()
    left = (flat.numpy() % W) < 53  # 53-55: the normal's stencil reaches the step (see dense._smoothed)
    np.testing.assert_allclose(P[left] @ nrm, -2.0, atol=2e-5)
    np.testing.assert_allclose(N[left], np.broadcast_to(nrm, N[left].shape), atol=1e-4)
    # Camera 1 = camera 0 (same depth): every association is exact.
    a = dense.associate(views, np.stack([np.eye(4), np.eye(4)]), [(0, 1), (1, 0)], 0.02, 0.0012, 0.0019)
    assert len(a) > 300
    np.testing.assert_allclose(((a.p - a.q) * a.n).sum(1), 0.0, atol=1e-6)


def test_creep_extrapolates_a_shrinking_one_way_walk():
    """refine.creep: steps d, q d, q^2 d (q = 0.8) leave the geometric tail |q^2 d| q / (1 - q) = 4 |q^2 d| to go;
    steps that turn (settling back and forth) or fewer than 3 steps say nothing (0); a walk that does not slow down is
    capped at q = 0.95 (19 more steps)."""
    from spark_cli.calib.refine import creep

    rng = np.random.default_rng(3)
    for _ in range(5):
        d = rng.normal(0, 1e-3, 3)
        assert np.isclose(creep([d, 0.8 * d, 0.64 * d]), 4 * 0.64 * np.linalg.norm(d))
        assert np.isclose(creep([d, d, d]), 19 * np.linalg.norm(d))
        assert creep([d, 0.8 * d, -0.5 * d]) == 0.0 and creep([d, 0.8 * d]) == 0.0 and creep([d, d, np.zeros(3)]) == 0.0
        side = np.cross(d, rng.normal(0, 1, 3))  # a right-angle turn
        assert creep([d, 0.7 * d, side / np.linalg.norm(side) * 0.5 * np.linalg.norm(d)]) == 0.0


def test_a_creeping_camera_is_flagged_uncertain_with_the_reason():
    """runner.uncertainty: a camera whose refinement would still creep by more than accuracy / accuracy_sigmas is
    flagged even with a tiny sigma (its covariance describes the last associations, not the valley); below, not."""
    from spark_cli.calib.refine import CameraStats
    from spark_cli.calib.runner import uncertainty
    from spark_cli.config import CalibConfig

    cfg = CalibConfig()
    s = CameraStats(1.0, 1.2, 5000, 0, 0.005, 0.3, 0.005, 0.3, 0.2)
    assert uncertainty(s, cfg) == ""
    lim = 1000 * cfg.accuracy_t / cfg.accuracy_sigmas  # mm
    assert uncertainty(dataclasses.replace(s, creep=(0.0, 0.9 * lim)), cfg) == ""
    why = uncertainty(dataclasses.replace(s, creep=(0.0, 1.1 * lim)), cfg)
    assert "still creeping" in why and f"{1.1 * lim:.1f} mm" in why


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_box_sums_are_window_sums_with_the_padded_bits(seed):
    """dense._box: the k x k mean with zeros beyond the image (against a float64 loop) and bit for bit the running
    sums over a zero-padded copy it replaced (so the refinement's results did not move)."""
    import torch.nn.functional as F

    from spark_cli.calib.dense import _box

    rng = np.random.default_rng(seed)
    x = torch.as_tensor(rng.normal(0, 3, (2, 3, 17, 23)), dtype=torch.float32)
    x[0, 1, :4] = -0.0
    for r in (1, 3):
        k = 2 * r + 1
        c = F.pad(x, (r + 1, r, r + 1, r)).cumsum(-1)
        c = c[..., k:] - c[..., :-k]
        c = c.cumsum(-2)
        padded = (c[..., k:, :] - c[..., :-k, :]) / (k * k)
        got = _box(x, k, r)
        assert torch.equal(got.view(torch.int32), padded.view(torch.int32))
        xp = np.pad(x.double().numpy(), ((0, 0), (0, 0), (r, r), (r, r)))
        ref = sum(xp[..., dy : dy + 17, dx : dx + 23] for dy in range(k) for dx in range(k)) / (k * k)
        np.testing.assert_allclose(got.numpy(), ref, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_covariance_inverse_is_pinv(seed):
    """solver._pinv: the LU inverse where no singular value is cut, np.linalg.pinv itself where one is (a camera
    the geometry does not pin: its covariance must stay finite, as before)."""
    from spark_cli.calib.solver import _pinv

    rng = np.random.default_rng(seed)
    A = rng.normal(size=(42, 60))
    H = A @ A.T * 1e6 + 1e-12 * np.eye(42)  # well conditioned
    np.testing.assert_allclose(_pinv(H), np.linalg.pinv(H), rtol=0, atol=1e-10 * np.abs(np.linalg.pinv(H)).max())
    B = rng.normal(size=(42, 30))
    Hs = B @ B.T * 1e6 + 1e-12 * np.eye(42)  # rank 30: twelve directions at 1e-12
    np.testing.assert_array_equal(_pinv(Hs), np.linalg.pinv(Hs))
    assert np.abs(_pinv(Hs)).max() < 1e3


def test_planarity_keeps_a_plane_and_drops_the_patches_across_a_crease():
    """A tilted plane keeps every patch (its means lie on it: zero second difference). A roof (two planes meeting
    in a convex crease between columns 39 and 40, no depth jump): a patch mean at column q sits off the surface when
    its 7 columns straddle the crease (q in 37-42), and the test at p reads the means at p and p +- 3, so only
    columns 34-45 can be removed, and 37-42 (their own mean off the surface) must be."""
    from spark_cli.calib import dense

    H, W = 60, 80
    K = np.array([[70.0, 0, 39.5], [0, 70, 29.5], [0, 0, 1]])
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)

    def plane(n, d):  # depth of n . X = d
        n = np.asarray(n, float) / np.linalg.norm(n)
        return d / (rays @ n)

    flat = plane([0.2, -0.3, 1.0], 2.0)
    roof = np.where(u < 40, plane([0.5, 0.0, 1.0], 2.0), plane([-0.5, 0.0, 1.0], 2.0))  # both 2 m away at the crease
    planar = (3.0, 0.0012, 0.0019)
    for depth, crease in ((flat, False), (roof, True)):
        d = depth.astype(np.float32)
        on = dense.prepare([d], K[None], 500, np.random.default_rng(0)).valid.reshape(H, W).numpy()
        views = dense.prepare([d], K[None], 500, np.random.default_rng(0), planar=planar)
        got = views.valid.reshape(H, W).numpy()
        assert not (got & ~on).any()  # the test only removes
        if not crease:
            np.testing.assert_array_equal(got, on)
        else:
            assert on[10:50, 37:43].all() and not got[:, 37:43].any()
            np.testing.assert_array_equal(got[:, :34], on[:, :34])
            np.testing.assert_array_equal(got[:, 46:], on[:, 46:])
        assert all(bool(views.valid[s].all()) for s in views.samples)  # samples drawn from what is kept
