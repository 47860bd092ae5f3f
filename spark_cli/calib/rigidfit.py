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
    P, Q = P.astype(np.float32), Q.astype(np.float32)
    Dp = np.sqrt(np.maximum((P**2).sum(1)[:, None] + (P**2).sum(1)[None] - 2 * P @ P.T, 0))
    Dq = np.sqrt(np.maximum((Q**2).sum(1)[:, None] + (Q**2).sum(1)[None] - 2 * Q @ Q.T, 0))
    return ((np.abs(Dp - Dq) < threshold * (1.0 + Dp)) & (Dp > 3 * threshold)).sum(1)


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
    # Score every hypothesis on (at most 800 of) the points, in chunks to bound memory.
    sc = np.sort(rng.choice(M, 800, replace=False)) if M > 800 else np.arange(M)
    Ps, Qs = P[sc].astype(np.float32), Q[sc].astype(np.float32)
    best, best_count = None, -1
    for s in range(0, len(Ts), 512):
        Tc = Ts[s : s + 512].astype(np.float32)
        r = np.matmul(Ps[None], np.swapaxes(Tc[:, :3, :3], 1, 2)) + Tc[:, None, :3, 3] - Qs[None]
        counts = ((r**2).sum(-1) < threshold**2).sum(1)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best = int(counts[k]), Tc[k]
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
