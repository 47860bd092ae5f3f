"""SE(3) helpers on 4x4 numpy matrices. A pose is T_world_cam: it maps camera points to world points."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 from a 3x3 rotation and a translation (batched over leading axes)."""
    R = np.asarray(R, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = np.asarray(t, dtype=np.float64)
    T[..., 3, 3] = 1.0
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of rigid transforms (batched)."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def apply(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Transform (M,3) points by one 4x4."""
    return pts @ T[:3, :3].T + T[:3, 3]


def from_rotvec_t(v: np.ndarray) -> np.ndarray:
    """6-vector [rotation vector (rad), translation (m)] -> 4x4 (batched over leading axes)."""
    v = np.asarray(v, dtype=np.float64)
    R = Rotation.from_rotvec(v[..., :3].reshape(-1, 3)).as_matrix().reshape(v.shape[:-1] + (3, 3))
    return make(R, v[..., 3:])


def to_rotvec_t(T: np.ndarray) -> np.ndarray:
    """4x4 -> 6-vector [rotation vector (rad), translation (m)] (batched)."""
    T = np.asarray(T, dtype=np.float64)
    rv = Rotation.from_matrix(T[..., :3, :3].reshape(-1, 3, 3)).as_rotvec().reshape(T.shape[:-2] + (3,))
    return np.concatenate([rv, T[..., :3, 3]], axis=-1)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Geodesic angle of rotation matrices, degrees (batched)."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation error (deg) and translation error (m) between poses (batched)."""
    D = inverse(T_gt) @ T_est
    return rotation_angle_deg(D[..., :3, :3]), np.linalg.norm(T_est[..., :3, 3] - T_gt[..., :3, 3], axis=-1)


def relative_to(T: np.ndarray, ref: int) -> np.ndarray:
    """Re-express camera poses (N,4,4) in the frame of camera `ref` (gauge fix)."""
    return inverse(T[ref])[None] @ T


def perturb(T: np.ndarray, rot_deg: float, trans_m: float, rng: np.random.Generator) -> np.ndarray:
    """Disturb a pose by exactly `rot_deg` about a random axis and `trans_m` along a random direction."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    D = make(Rotation.from_rotvec(axis * np.radians(rot_deg)).as_matrix(), d * trans_m)
    # Rotate about the camera centre so the translation change is exactly trans_m.
    out = T.copy()
    out[:3, :3] = D[:3, :3] @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + D[:3, 3]
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam for an OpenCV camera at `eye` looking at `target` (z forward, y down)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make(np.stack([x, y, z], axis=1), eye)


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Nearest rigid transform (rotation part projected onto SO(3) by SVD; batched). Cleans float-rounded poses."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    return make(U @ Vt, T[..., :3, 3])
