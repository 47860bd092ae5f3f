"""Robust rigid fit of 3D-3D correspondences: vectorized Kabsch inside RANSAC, then least-squares refinement.

All hypotheses of one round are solved at once (batched 3x3 SVD), so a few thousand hypotheses cost
a few milliseconds; no Python loop over hypotheses or points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spark_cli.geometry import se3


def kabsch(P: np.ndarray, Q: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Rigid T (4,4) minimising sum w |T P - Q|^2; batched: P, Q (..., M, 3), w (..., M)."""
    P, Q = np.asarray(P, np.float64), np.asarray(Q, np.float64)
    if w is None:
        w = np.ones(P.shape[:-1])
    w = w / np.maximum(w.sum(-1, keepdims=True), 1e-12)
    mp = np.einsum("...m,...mi->...i", w, P)
    mq = np.einsum("...m,...mi->...i", w, Q)
    H = np.einsum("...m,...mi,...mj->...ij", w, P - mp[..., None, :], Q - mq[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    t = mq - np.einsum("...ij,...j->...i", R, mp)
    return se3.make(R, t)


@dataclass
class RigidFit:
    T: np.ndarray  # (4,4) maps P (source frame) to Q (target frame)
    inliers: np.ndarray  # (M,) bool
    rms: float  # inlier RMS distance, metres
    cov: np.ndarray  # (6,6) covariance of a left increment [rotvec, t] of T (rad, m)

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def fit_covariance(Q: np.ndarray, sigma: float) -> np.ndarray:
    """Covariance (6,6) of a left increment of T from the Gauss-Newton normal matrix of 3D residuals at points Q."""
    Q = np.asarray(Q, np.float64)
    H = np.zeros((6, 6))
    # J_k = [-[q]x, I]; sum J^T J in closed form.
    S = np.einsum("mi,mj->ij", Q, Q)
    c = Q.sum(0)
    n = len(Q)
    H[:3, :3] = np.trace(S) * np.eye(3) - S
    cx = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
    H[:3, 3:] = cx
    H[3:, :3] = cx.T
    H[3:, 3:] = n * np.eye(3)
    return sigma**2 * np.linalg.pinv(H + 1e-12 * np.eye(6))


def compatibility(P: np.ndarray, Q: np.ndarray, threshold: float) -> np.ndarray:
    """Per correspondence: how many others keep their mutual distance (rigid motions preserve it).

    Correct matches agree with each other, wrong ones only by chance, so the score ranks matches even at
    1-5% inlier ratios (wide-baseline keypoints), where plain RANSAC would need 10^5+ hypotheses.
    """
    import torch

    P, Q = torch.from_numpy(np.asarray(P, np.float32)), torch.from_numpy(np.asarray(Q, np.float32))
    Dp, Dq = torch.cdist(P, P), torch.cdist(Q, Q)  # torch: 2.7x faster than the numpy Gram form at 1500 points
    return (((Dp - Dq).abs_() < threshold * (1.0 + Dp)) & (Dp > 3 * threshold)).sum(1).numpy()


def ransac_rigid(P: np.ndarray, Q: np.ndarray, threshold: float, iterations: int = 2000, rng: np.random.Generator | None = None,
                 min_inliers: int = 6, seeds: int = 0) -> RigidFit | None:
    """Q ~ T P with outliers. threshold: inlier distance in metres. Returns None with < min_inliers support.

    seeds > 0: hypotheses are drawn only from the `seeds` most compatible correspondences (see compatibility),
    and scored on all of them.
    """
    P, Q = np.asarray(P, np.float64), np.asarray(Q, np.float64)
    M = len(P)
    if M < max(3, min_inliers):
        return None
    rng = rng or np.random.default_rng(0)
    pool = np.arange(M)
    if seeds and M > seeds:
        # Compatibility is quadratic in M: rank a random subset of at most 1500 when there are more.
        cand = np.sort(rng.choice(M, 1500, replace=False)) if M > 1500 else np.arange(M)
        pool = cand[np.argsort(-compatibility(P[cand], Q[cand], threshold / 3.0), kind="stable")[:seeds]]
    idx = pool[rng.integers(0, len(pool), size=(iterations, 3))]
    ok = (idx[:, 0] != idx[:, 1]) & (idx[:, 1] != idx[:, 2]) & (idx[:, 0] != idx[:, 2])
    idx = idx[ok]
    # Reject near-collinear samples: they leave a rotation about their line undetermined.
    a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    idx = idx[area > 1e-4]
    if not len(idx):
        return None
    Ts = kabsch(P[idx], Q[idx])
    # Score every hypothesis on (at most 800 of) the points: |R p + t - q|^2 expanded into one (points x 16) @
    # (16 x hypotheses) product, [q p^T, p, q, 1] . [-2 R, 2 R^T t, -2 t, |t|^2] + |p|^2 + |q|^2 (no batched 3x3
    # products, which were most of the keypoint prior's RANSAC time; float32 is exact enough at metres vs a 3 cm gate).
    import torch

    sc = np.sort(rng.choice(M, 800, replace=False)) if M > 800 else np.arange(M)
    Ps, Qs = P[sc], Q[sc]
    R, t = Ts[:, :3, :3], Ts[:, :3, 3]
    F = np.concatenate([(Qs[:, :, None] * Ps[:, None, :]).reshape(-1, 9), Ps, Qs, np.ones((len(sc), 1))], 1)
    C = np.concatenate([-2 * R.reshape(-1, 9), 2 * np.einsum("hab,ha->hb", R, t), -2 * t, (t * t).sum(1, keepdims=True)], 1)
    d2 = torch.addmm(torch.from_numpy(((Ps * Ps).sum(1) + (Qs * Qs).sum(1)).astype(np.float32))[:, None],
                     torch.from_numpy(F.astype(np.float32)), torch.from_numpy(C.T.astype(np.float32)))
    counts = (d2 < threshold**2).sum(0)
    k = int(torch.argmax(counts))
    best_count, best = int(counts[k]), Ts[k]
    if best_count < min_inliers * len(sc) / M:
        return None
    T = best.astype(np.float64)
    # Refine: least squares on inliers, re-select, twice with a tightening threshold.
    for th in (threshold, threshold * 0.75, threshold * 0.75):
        d = np.linalg.norm(se3.apply(T, P) - Q, axis=1)
        inl = d < th
        if inl.sum() < min_inliers:
            return None
        T = kabsch(P[inl], Q[inl])
    d = np.linalg.norm(se3.apply(T, P) - Q, axis=1)
    inl = d < threshold * 0.75
    if inl.sum() < min_inliers:
        return None
    rms = float(np.sqrt(np.mean(d[inl] ** 2)))
    return RigidFit(T, inl, rms, fit_covariance(Q[inl], max(rms, 1e-4) / np.sqrt(3.0)))
