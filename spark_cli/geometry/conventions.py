"""Pose conventions of the tools SPARK talks to, converted to and from SPARK's T_world_cam.

SPARK: T_world_cam, camera-to-world 4x4, metres, OpenCV axes (x right, y down, z forward).
COLMAP: per image qvec (w, x, y, z) and tvec of cam_from_world (world-to-camera): X_cam = R(q) X_world + t.
VGGT / MapAnything / Depth-Anything-3: `extrinsic` (N,3,4) or (N,4,4) world-to-camera [R|t], OpenCV axes,
    world = first camera, translation up to an unknown scale.
Open3D / Redwood .log: camera-to-world 4x4 (= T_world_cam, no conversion; see io/trajectory.py).
Sim(3): (s, R, t) maps x -> s R x + t.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from spark_cli.geometry import se3


def pose_to_colmap(T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_world_cam (4,4) or (N,4,4) -> COLMAP qvec (.., 4) as w,x,y,z (w >= 0) and tvec (.., 3), world-to-camera."""
    T = se3.inverse(T_world_cam)
    q = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_quat()  # x y z w
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)  # COLMAP writes the hemisphere with w >= 0
    return q.reshape(T.shape[:-2] + (4,)), T[..., :3, 3].copy()


def colmap_to_pose(qvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """COLMAP qvec (w,x,y,z) + tvec (world-to-camera) -> T_world_cam (batched)."""
    q = np.asarray(qvec, dtype=np.float64)
    t = np.asarray(tvec, dtype=np.float64)
    xyzw = np.concatenate([q[..., 1:], q[..., :1]], axis=-1).reshape(-1, 4)
    R = Rotation.from_quat(xyzw).as_matrix().reshape(q.shape[:-1] + (3, 3))
    return se3.inverse(se3.make(R, t))


def w2c_to_pose(extrinsic: np.ndarray) -> np.ndarray:
    """World-to-camera (N,3,4) or (N,4,4) (VGGT `extrinsic`) -> T_world_cam (N,4,4)."""
    E = np.asarray(extrinsic, dtype=np.float64)
    return se3.inverse(se3.make(E[..., :3, :3], E[..., :3, 3]))


def pose_to_w2c(T_world_cam: np.ndarray) -> np.ndarray:
    """T_world_cam (N,4,4) -> world-to-camera (N,3,4), VGGT's `extrinsic` layout."""
    return se3.inverse(T_world_cam)[..., :3, :]


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares Sim(3) (s, R, t) with dst ~ s R src + t (Umeyama 1991). src, dst: (M,3), M >= 3."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    var = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var) if with_scale and var > 0 else 1.0
    return s, R, md - s * R @ ms


def sim3_apply_to_poses(s: float, R: np.ndarray, t: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """Move camera poses by the similarity x -> s R x + t: rotations turn by R, centres map, scale enters t only."""
    T = np.array(T_world_cam, dtype=np.float64, copy=True)
    T[..., :3, :3] = R @ T[..., :3, :3]
    T[..., :3, 3] = s * T[..., :3, 3] @ R.T + t
    return T


def scale_poses(T_world_cam: np.ndarray, s: float) -> np.ndarray:
    """Scale the translations (camera centres) of a pose set by s about the world origin."""
    T = np.array(T_world_cam, dtype=np.float64, copy=True)
    T[..., :3, 3] *= s
    return T
