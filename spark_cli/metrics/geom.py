"""Multi-view geometric consistency E_geom (paper Eq. 17), computed the same way for every method.

gamma_i(p), "the reconstructed 3D position of point p in the i-th view", is taken along camera i's line of
sight: project the output point p into camera i (with the extrinsics the method fused with), read camera i's
measured depth z_i at that pixel, and place the point on the ray through p at that depth,
gamma_i(p) = C_i + (z_i / z_p) (p - C_i), where z_p is p's depth in camera i. It counts as an observation when p
is in front of camera i, inside its image, the pixel has a measurement, and |z_i - z_p| <= radius (beyond it,
camera i sees another surface: occlusion, not disagreement). Points with >= 2 observations count;
E_geom = mean over p of mean_i ||gamma_i(p) - mean_i gamma_i(p)||^2 (m^2; reported mm^2).

Why along the ray and not "nearest back-projected point": a nearest-neighbour search finds the closest of
camera i's points, which for a misaligned camera is a point that happens to agree, so a 1.4 deg / 6 cm
calibration error barely moves it; the ray keeps the correspondence pinned to what camera i measured there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from spark_cli.geometry import se3
from spark_cli.geometry.projection import project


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
    """One frame's depth maps, intrinsics and the poses a method fused with; reused by every method's output."""

    def __init__(self, depth: list[np.ndarray], K: np.ndarray, poses: np.ndarray):
        self.depth = [torch.as_tensor(np.asarray(d, dtype=np.float64)) for d in depth]
        self.K = torch.as_tensor(np.asarray(K, dtype=np.float64))
        self.poses = np.asarray(poses, dtype=np.float64)
        self.world_to_cam = torch.as_tensor(se3.inverse(self.poses))

    def observations(self, query: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """gamma (P,N,3) and valid (P,N): each camera's reconstruction of each query point (module doc)."""
        q = torch.as_tensor(np.asarray(query, dtype=np.float64))
        P, N = len(q), len(self.depth)
        gamma = torch.zeros((P, N, 3), dtype=torch.float64)
        valid = torch.zeros((P, N), dtype=torch.bool)
        for i, D in enumerate(self.depth):
            W2C = self.world_to_cam[i]
            pc = q @ W2C[:3, :3].T + W2C[:3, 3]
            u, v, z = (x[0] for x in project(pc[None], self.K[i : i + 1]))
            H, W = D.shape
            ui, vi = torch.round(u).long(), torch.round(v).long()  # pixel centres are integer coordinates
            ok = (z > 1e-9) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
            zi = torch.zeros_like(z)
            zi[ok] = D[vi[ok], ui[ok]]
            ok &= (zi > 0) & ((zi - z).abs() <= radius)
            C = torch.as_tensor(self.poses[i, :3, 3])
            g = C + (zi / torch.where(ok, z, torch.ones_like(z)))[:, None] * (q - C)
            gamma[ok, i] = g[ok]
            valid[:, i] = ok
        return gamma.numpy(), valid.numpy()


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
