"""Pinhole back-projection and projection in torch (same code on CPU and CUDA), OpenCV axes."""

from __future__ import annotations

import numpy as np
import torch


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-centre coordinates u (column) and v (row), each (H, W)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    return u, v


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Depth (B,H,W) metres + intrinsics (B,3,3) -> camera-frame points (B,H,W,3). Zero depth gives z=0."""
    B, H, W = depth.shape
    u, v = pixel_grid(H, W, depth.device, depth.dtype)
    fx, fy = K[:, 0, 0].view(B, 1, 1), K[:, 1, 1].view(B, 1, 1)
    cx, cy = K[:, 0, 2].view(B, 1, 1), K[:, 1, 2].view(B, 1, 1)
    x = (u - cx) / fx * depth
    y = (v - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def transform(T: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Apply (B,4,4) transforms to (B,...,3) points."""
    B = pts.shape[0]
    flat = pts.reshape(B, -1, 3)
    out = flat @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    return out.reshape(pts.shape)


def project(pts_cam: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Camera-frame points (B,M,3) -> pixel u, v (B,M) and depth z (B,M)."""
    z = pts_cam[..., 2]
    zs = torch.where(z > 1e-9, z, torch.ones_like(z))
    u = K[:, 0, 0, None] * pts_cam[..., 0] / zs + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * pts_cam[..., 1] / zs + K[:, 1, 2, None]
    return u, v, z


def unproject_points(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Sparse numpy twin of `backproject`: pixels (u column, v row; sub-pixel allowed) at depth z -> (M,3)."""
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
