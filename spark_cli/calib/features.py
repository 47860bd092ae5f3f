"""Keypoints (OpenCV SIFT or ORB) lifted to 3D with registered depth, and matched between camera pairs.

Matches between cameras i and j taken at the *same* frame are rigidly related by T_i^-1 T_j even in dynamic
scenes (the scene is frozen within a synchronized frame), so matches of several frames can be pooled.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from spark_cli.geometry.projection import unproject_points


@dataclass
class Keypoints:
    uv: np.ndarray  # (M,2) float64 pixel coordinates (x=column, y=row)
    desc: np.ndarray  # (M,D) descriptors (float32 SIFT, uint8 ORB)
    xyz: np.ndarray  # (M,3) float64 camera-frame points lifted with depth, metres


@dataclass
class PairMatches:
    i: int
    j: int
    uv_i: np.ndarray  # (M,2)
    uv_j: np.ndarray
    xyz_i: np.ndarray  # (M,3) in camera i
    xyz_j: np.ndarray  # (M,3) in camera j

    def __len__(self) -> int:
        return len(self.uv_i)


def _detector(method: str, max_features: int):
    if method == "sift":
        return cv2.SIFT_create(nfeatures=max_features, enable_precise_upscale=True)
    if method == "orb":
        return cv2.ORB_create(nfeatures=max_features)
    raise ValueError(f"unknown feature method {method!r} (sift | orb)")


def lift(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, max_rel_step: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """3D points at pixels uv from the depth map; valid where depth > 0 and not on a depth edge (flying pixels)."""
    H, W = depth.shape
    c = np.clip(np.round(uv[:, 0]).astype(int), 1, W - 2)
    r = np.clip(np.round(uv[:, 1]).astype(int), 1, H - 2)
    z = depth[r, c].astype(np.float64)
    patch = np.stack([depth[r + dr, c + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)], axis=1).astype(np.float64)
    ok = (z > 0) & (patch.min(1) > 0) & (patch.max(1) - patch.min(1) < max_rel_step * np.maximum(z, 1e-6))
    # Sub-pixel ray through the keypoint, depth of its pixel: the reprojection term compares against uv.
    return unproject_points(uv[:, 0], uv[:, 1], z, K), ok


def detect(color: np.ndarray, depth: np.ndarray, K: np.ndarray, method: str = "sift", max_features: int = 2000) -> Keypoints:
    """Keypoints of one RGB image with valid depth (points without depth are dropped)."""
    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    kps, desc = _detector(method, max_features).detectAndCompute(gray, None)
    if desc is None or not kps:
        return Keypoints(np.zeros((0, 2)), np.zeros((0, 128 if method == "sift" else 32), np.float32 if method == "sift" else np.uint8), np.zeros((0, 3)))
    uv = np.array([k.pt for k in kps], dtype=np.float64)
    xyz, ok = lift(uv, depth, K)
    return Keypoints(uv[ok], desc[ok], xyz[ok])


def match(a: Keypoints, b: Keypoints, ratio: float = 0.95) -> np.ndarray:
    """Nearest neighbours in both directions (union) passing a loose ratio test: (M,2) index pairs into a and b.

    Wide baselines (cameras 45-90 deg apart) leave few correct matches and Lowe's 0.8 test or a mutual check
    throws most of them away; outliers are left to the 3D compatibility + RANSAC stage (rigidfit.py).
    """
    if len(a.desc) < 2 or len(b.desc) < 2:
        return np.zeros((0, 2), dtype=int)
    if a.desc.dtype != np.float32:  # binary (ORB): Hamming brute force
        bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        out = []
        for q, t, flip in ((a, b, False), (b, a, True)):
            for m in bf.knnMatch(q.desc, t.desc, k=2):
                if len(m) == 2 and m[0].distance < ratio * m[1].distance:
                    out.append((m[0].trainIdx, m[0].queryIdx) if flip else (m[0].queryIdx, m[0].trainIdx))
        return np.unique(np.array(out, dtype=int).reshape(-1, 2), axis=0)
    # SIFT: one product serves both directions. The 2 nearest of each row of A need only S = |b|^2 - 2 a.b (|a|^2
    # is constant along a row; added back for the ratio), fused into one addmm; those of each row of B are the
    # column minima of S + |a|^2 (contiguous after one transpose): no full distance matrix, no topk over strided
    # columns (~2x faster at 2000 x 2000 keypoints, identical matches).
    import torch

    A, B = torch.from_numpy(np.ascontiguousarray(a.desc, np.float32)), torch.from_numpy(np.ascontiguousarray(b.desc, np.float32))
    na, nb = (A * A).sum(1), (B * B).sum(1)
    S = torch.addmm(nb[None], A, B.T, alpha=-2.0)
    out = []
    for M, nq, flip in ((S, na, False), ((S + na[:, None]).T.contiguous(), None, True)):
        d, idx = torch.topk(M, 2, dim=1, largest=False)
        d = (d if nq is None else d + nq[:, None]).clamp(min=0)
        keep = d[:, 0].sqrt() < ratio * d[:, 1].sqrt()
        q = torch.nonzero(keep).squeeze(1)
        pair = torch.stack([idx[q, 0], q], 1) if flip else torch.stack([q, idx[q, 0]], 1)
        out.append(pair.numpy())
    return np.unique(np.concatenate(out).astype(int).reshape(-1, 2), axis=0)


def match_pair(a: Keypoints, b: Keypoints, i: int, j: int, ratio: float = 0.8) -> PairMatches:
    m = match(a, b, ratio)
    return PairMatches(i, j, a.uv[m[:, 0]], b.uv[m[:, 1]], a.xyz[m[:, 0]], b.xyz[m[:, 1]])


def concat(pms: list[PairMatches]) -> PairMatches:
    """Pool matches of one camera pair over frames."""
    return PairMatches(pms[0].i, pms[0].j, *(np.concatenate([getattr(p, f) for p in pms]) for f in ("uv_i", "uv_j", "xyz_i", "xyz_j")))


def subset(p: PairMatches, mask: np.ndarray) -> PairMatches:
    return PairMatches(p.i, p.j, p.uv_i[mask], p.uv_j[mask], p.xyz_i[mask], p.xyz_j[mask])
