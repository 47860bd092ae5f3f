"""Multi-view geometric consistency E_geom (paper Eq. 17), computed the same way for every method.

For an output point p and camera i, the observation gamma_i(p) is camera i's back-projected point (with the
extrinsics the method used) nearest to p, if it lies within the association radius. Points with >= 2
observations count; E_geom = mean over p of mean_i ||gamma_i(p) - mean_i gamma_i(p)||^2 (m^2; reported mm^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from spark_cli.geometry.projection import backproject, transform


def camera_points(depth: list[np.ndarray], K: np.ndarray, poses: np.ndarray) -> list[np.ndarray]:
    """World points (Mi,3) float64 of each camera's valid depth pixels, back-projected with `poses` (N,4,4)."""
    out = []
    for d, k, T in zip(depth, K, poses):
        dt = torch.as_tensor(np.asarray(d, dtype=np.float32))[None]
        pts = transform(torch.as_tensor(T, dtype=torch.float64)[None], backproject(dt.double(), torch.as_tensor(k, dtype=torch.float64)[None]))[0]
        out.append(pts[dt[0] > 0].numpy())
    return out


def subsample(points: np.ndarray, max_points: int, seed: int) -> np.ndarray:
    """At most `max_points` rows, chosen without replacement with a fixed seed (all rows if fewer)."""
    points = np.asarray(points)
    if max_points <= 0 or len(points) <= max_points:
        return points
    idx = np.random.default_rng(seed).choice(len(points), size=max_points, replace=False)
    return points[np.sort(idx)]


@dataclass
class GeomResult:
    mse_m2: float  # E_geom in m^2 (nan when no point has two observations)
    counted: int  # output points with >= 2 observations
    queried: int  # output points examined (after subsampling)

    @property
    def mm2(self) -> float:
        return self.mse_m2 * 1e6

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(self.mse_m2) * 1000.0)


class CameraObservations:
    """KD-trees over each camera's back-projected points of one frame, reused by every method's output."""

    def __init__(self, cam_points: list[np.ndarray]):
        self.points = [np.asarray(p, dtype=np.float64) for p in cam_points]
        self.trees = [cKDTree(p) if len(p) else None for p in self.points]

    def observations(self, query: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """gamma (P,N,3) and valid (P,N): each camera's nearest point to each query within `radius`."""
        P, N = len(query), len(self.points)
        gamma = np.zeros((P, N, 3))
        valid = np.zeros((P, N), dtype=bool)
        for i, (tree, pts) in enumerate(zip(self.trees, self.points)):
            if tree is None or P == 0:
                continue
            dist, idx = tree.query(query, k=1, distance_upper_bound=radius)
            ok = np.isfinite(dist)
            gamma[ok, i] = pts[idx[ok]]
            valid[:, i] = ok
        return gamma, valid


def geometric_consistency(points: np.ndarray, obs: CameraObservations, radius: float, max_points: int = 20000, seed: int = 0) -> GeomResult:
    """E_geom of one output cloud against the cameras' observations (see module docstring)."""
    q = subsample(np.asarray(points, dtype=np.float64), max_points, seed)
    gamma, valid = obs.observations(q, radius)
    cnt = valid.sum(axis=1)
    keep = cnt >= 2
    if not keep.any():
        return GeomResult(float("nan"), 0, len(q))
    g, v, c = gamma[keep], valid[keep], cnt[keep].astype(np.float64)
    mean = (g * v[..., None]).sum(axis=1) / c[:, None]
    sq = (((g - mean[:, None]) ** 2).sum(axis=-1) * v).sum(axis=1) / c
    return GeomResult(float(sq.mean()), int(keep.sum()), len(q))
