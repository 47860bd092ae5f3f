"""Baseline `open3d-tsdf`: a fresh tensor VoxelBlockGrid per frame, the N views integrated, extract_point_cloud."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from spark_cli.fusion.cloud import FusedCloud
from spark_cli.geometry import se3

TRUNC_VOXELS = 8.0  # truncation distance in voxels (Open3D default trunc_voxel_multiplier: 8 cm at 1 cm voxels)
BLOCK_RESOLUTION = 16  # voxels per block edge (Open3D default)
WEIGHT_THRESHOLD = 1.0  # keep surfaces observed by at least one view (per-frame grid: no temporal weight)


def fuse_open3d_tsdf(frame, poses: np.ndarray, voxel: float = 0.01, device: str = "CPU:0") -> FusedCloud:
    dev = o3c.Device(device)
    depth_max = float(max((float(d.max()) for d in frame.depth), default=1.0)) + 0.1
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=BLOCK_RESOLUTION,
        block_count=50000,
        device=dev,
    )
    for i, cam in enumerate(frame.cameras):
        intr = o3c.Tensor(cam.intrinsics.K, o3c.float64)
        extr = o3c.Tensor(se3.inverse(poses[i]), o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.depth[i], dtype=np.float32))).to(dev)
        if frame.color is not None and frame.color[i] is not None:
            color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frame.color[i], dtype=np.float32) / 255.0)).to(dev)
        else:
            color = o3d.t.geometry.Image(o3c.Tensor(np.zeros(frame.depth[i].shape + (3,), np.float32))).to(dev)
        blocks = vbg.compute_unique_block_coordinates(depth, intr, extr, 1.0, depth_max, TRUNC_VOXELS)
        vbg.integrate(blocks, depth, color, intr, extr, 1.0, depth_max, TRUNC_VOXELS)
    pcd = vbg.extract_point_cloud(WEIGHT_THRESHOLD).cpu()
    if "positions" not in pcd.point or len(pcd.point.positions) == 0:
        return FusedCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), np.zeros(0, np.uint8))
    pts = pcd.point.positions.numpy().astype(np.float32)
    cols = (np.clip(pcd.point.colors.numpy(), 0, 1) * 255).round().astype(np.uint8) if "colors" in pcd.point else np.zeros((len(pts), 3), np.uint8)
    return FusedCloud(pts, cols, np.ones(len(pts), np.float32), np.ones(len(pts), np.uint8))
