"""The procedural texture supports keypoint calibration: SIFT + ratio test + rigid RANSAC between ring neighbours."""

from __future__ import annotations

import cv2
import numpy as np

from spark_cli.config import SynthConfig
from spark_cli.geometry import se3
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader
from spark_cli.synth import generate


def _lift(pts: np.ndarray, depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
    z = depth[v, u].astype(np.float64)
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1), z > 0


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """T (4x4) minimizing |T a - b| (rigid)."""
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return se3.make(R, cb - R @ ca)


def ransac_rigid(a: np.ndarray, b: np.ndarray, thresh: float, iters: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Minimal 3-point rigid RANSAC, refit on the best inlier set. Returns (T with T a ~ b, inlier mask)."""
    best = np.zeros(len(a), bool)
    for _ in range(iters):
        s = rng.choice(len(a), 3, replace=False)
        T = _kabsch(a[s], b[s])
        inl = np.linalg.norm(se3.apply(T, a) - b, axis=1) < thresh
        if inl.sum() > best.sum():
            best = inl
    T = _kabsch(a[best], b[best])
    return T, np.linalg.norm(se3.apply(T, a) - b, axis=1) < thresh


def test_sift_matches_between_ring_neighbours(tmp_path):
    root = generate(tmp_path / "ring", SynthConfig(scene="structured", cams=8, frames=1, width=640, height=480, noise="none", seed=0), progress=False)
    f = RigReader(root)[0]
    P = GroundTruth(root).poses()[0]
    sift = cv2.SIFT_create()
    feats = []
    for img in f.color:
        kp, des = sift.detectAndCompute(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), None)
        feats.append((np.array([k.pt for k in kp]), des))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    rng = np.random.default_rng(0)
    counts = []
    for i in range(8):
        j = (i + 1) % 8
        pairs = [m for m, n in matcher.knnMatch(feats[i][1], feats[j][1], k=2) if m.distance < 0.8 * n.distance]
        a, va = _lift(feats[i][0][[m.queryIdx for m in pairs]], f.depth[i], f.K[i])
        b, vb = _lift(feats[j][0][[m.trainIdx for m in pairs]], f.depth[j], f.K[j])
        a, b = a[va & vb], b[va & vb]
        T, inliers = ransac_rigid(a, b, thresh=0.02, iters=400, rng=rng)
        counts.append(int(inliers.sum()))
        # The matches are geometrically right: the fit is camera i's pose in camera j's frame.
        rot, trans = se3.pose_error(T, se3.inverse(P[j]) @ P[i])
        assert rot < 1.0 and trans < 0.03, (i, j, rot, trans)
    assert min(counts) >= 200, counts
