"""Shared helpers of the fusion tests: one small noisy synthetic rig per session, gt-surface distances,
and hand-made two-camera scenes built from constructed depth maps."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from spark_cli.config import SynthConfig
from spark_cli.geometry import se3
from spark_cli.rig.format import CameraSpec, Intrinsics
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import Frame

W, H, F = 160, 120, 131.25  # small Kinect-like camera: 525 px * 160 / 640


@pytest.fixture(scope="session")
def synth_rig(tmp_path_factory):
    """4 cameras 320x240, 2 frames, dynamic scene, Kinect noise with flying pixels (~10 s)."""
    from spark_cli.synth import generate

    out = tmp_path_factory.mktemp("fusion") / "rig"
    return generate(out, SynthConfig(scene="dynamic", cams=4, frames=2, width=320, height=240, noise="kinect", seed=3), progress=False)


def gt_distance(root, t: int):
    """Function: world points (M,3) -> unsigned distance (M,) to the gt surface (static + dynamic) of frame t."""
    gt = GroundTruth(root)
    scene = o3d.t.geometry.RaycastingScene()
    for p in (gt.scene_mesh_path, gt.dynamic_mesh_path(t)):
        if p is not None:
            scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(p))))
    return lambda pts: scene.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def camera(cid: str, T: np.ndarray | None = None) -> CameraSpec:
    return CameraSpec(cid, W, H, Intrinsics(F, F, W / 2 - 0.5, H / 2 - 0.5), T)


def plane_depth(T_world_cam: np.ndarray, n: np.ndarray, d: float, K: np.ndarray, hw=(H, W)) -> np.ndarray:
    """Exact depth map (H,W) of the plane n.x = d seen by a camera (0 where the ray misses)."""
    h, w = hw
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)  # z = 1
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    rays_w = rays_c @ R.T
    denom = rays_w @ n
    z = (d - c @ n) / np.where(np.abs(denom) > 1e-9, denom, np.nan)
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    return z.astype(np.float32)


def frame_of(cams, depths, colors=None) -> Frame:
    if colors is None:
        colors = [np.full(d.shape + (3,), 128, np.uint8) for d in depths]
    return Frame(0, 0.0, cams, colors, [np.asarray(d, np.float32) for d in depths])


def two_cameras_on_wall(angle_deg: float = 30.0, dist: float = 1.5):
    """Two cameras `angle_deg` apart looking at the wall x = 0 (normal +x) from `dist` metres."""
    poses = []
    for s in (-1, 1):
        a = np.radians(s * angle_deg / 2)
        eye = np.array([dist * np.cos(a), dist * np.sin(a), 1.0])
        poses.append(se3.look_at(eye, np.array([0.0, 0.0, 1.0])))
    return np.stack(poses)
