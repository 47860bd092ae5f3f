"""Baseline fusion methods, each `fn(frame, poses (N,4,4) T_world_cam, voxel=0.01 m) -> FusedCloud`."""

from spark_cli.baselines.open3d_naive import fuse_open3d_naive
from spark_cli.baselines.open3d_tsdf import fuse_open3d_tsdf
from spark_cli.baselines.raw import fuse_raw

METHODS = {
    "raw": fuse_raw,
    "open3d-naive": fuse_open3d_naive,
    "open3d-tsdf": fuse_open3d_tsdf,
}

__all__ = ["METHODS", "fuse_raw", "fuse_open3d_naive", "fuse_open3d_tsdf"]
