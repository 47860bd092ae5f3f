"""SE(3) utilities and pose conventions: composition, inverse, COLMAP / Open3D .log / VGGT round trips, Sim(3)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spark_cli.geometry import se3
from spark_cli.geometry.conventions import colmap_to_pose, pose_to_colmap, pose_to_w2c, scale_poses, sim3_apply_to_poses, umeyama, w2c_to_pose
from spark_cli.io.colmap import read_colmap_images, write_colmap_text
from spark_cli.io.trajectory import read_log, write_log
from spark_cli.rig.format import CameraSpec, Intrinsics


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return se3.make(Rotation.random(n, random_state=seed).as_matrix(), rng.normal(0, 2, (n, 3)))


def test_compose_inverse_apply():
    A, B = random_poses(2)
    p = np.random.default_rng(1).normal(size=(5, 3))
    np.testing.assert_allclose(se3.apply(A @ B, p), se3.apply(A, se3.apply(B, p)), atol=1e-12)
    np.testing.assert_allclose(se3.inverse(A) @ A, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(se3.inverse(A @ B), se3.inverse(B) @ se3.inverse(A), atol=1e-12)
    # Hand-derived: 90 deg about z then +1 in x maps (1,0,0) to (1,1,0).
    T = se3.make(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1.0, 0, 0])
    np.testing.assert_allclose(se3.apply(T, np.array([[1.0, 0, 0]])), [[1.0, 1.0, 0.0]], atol=1e-12)


def test_rotvec_roundtrip_and_error():
    T = random_poses(6, seed=3)
    np.testing.assert_allclose(se3.from_rotvec_t(se3.to_rotvec_t(T)), T, atol=1e-10)
    rng = np.random.default_rng(4)
    P = se3.perturb(T[0], 2.0, 0.05, rng)
    r, t = se3.pose_error(P, T[0])
    assert r == pytest.approx(2.0, abs=1e-9) and t == pytest.approx(0.05, abs=1e-12)


def test_colmap_convention_roundtrip():
    T = random_poses(5, seed=5)
    q, t = pose_to_colmap(T)
    assert np.all(q[:, 0] >= 0) and np.allclose(np.linalg.norm(q, axis=1), 1)
    np.testing.assert_allclose(colmap_to_pose(q, t), T, atol=1e-10)
    # COLMAP is world-to-camera: X_cam = R(q) X_world + t, so the camera centre maps to the origin.
    Rq = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], 1)).as_matrix()
    np.testing.assert_allclose(np.einsum("nij,nj->ni", Rq, T[:, :3, 3]) + t, 0, atol=1e-9)


def test_colmap_text_export_roundtrip(tmp_path):
    T = random_poses(3, seed=6)
    cams = [CameraSpec(f"cam{i:02d}", 320, 240, Intrinsics(260.0, 261.0, 159.5, 119.5)) for i in range(3)]
    out = write_colmap_text(tmp_path / "model", cams, T)
    assert (out / "points3D.txt").is_file()
    lines = [ln for ln in (out / "cameras.txt").read_text().splitlines() if not ln.startswith("#")]
    assert lines[0].split()[:4] == ["1", "PINHOLE", "320", "240"]
    back = read_colmap_images(out / "images.txt")
    for i, c in enumerate(cams):
        np.testing.assert_allclose(back[f"{c.id}.png"], T[i], atol=1e-10)


def test_open3d_log_roundtrip(tmp_path):
    # .log is camera-to-world like T_world_cam: no conversion, exact round trip.
    T = random_poses(4, seed=7)
    write_log(tmp_path / "t.log", T)
    np.testing.assert_array_equal(read_log(tmp_path / "t.log"), T)


def test_vggt_w2c_roundtrip():
    T = random_poses(4, seed=8)
    E = pose_to_w2c(T)
    assert E.shape == (4, 3, 4)
    np.testing.assert_allclose(w2c_to_pose(E), T, atol=1e-10)
    # (N,4,4) world-to-camera is accepted too.
    np.testing.assert_allclose(w2c_to_pose(se3.inverse(T)), T, atol=1e-10)


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(9)
    src = rng.normal(size=(20, 3))
    R = Rotation.random(random_state=2).as_matrix()
    s, t = 0.37, np.array([1.0, -2.0, 0.5])
    dst = s * src @ R.T + t
    s2, R2, t2 = umeyama(src, dst)
    assert s2 == pytest.approx(s, rel=1e-10)
    np.testing.assert_allclose(R2, R, atol=1e-10)
    np.testing.assert_allclose(t2, t, atol=1e-10)
    # Moving poses by the similarity moves their centres the same way.
    T = random_poses(3, seed=10)
    M = sim3_apply_to_poses(s, R, t, T)
    np.testing.assert_allclose(M[:, :3, 3], s * T[:, :3, 3] @ R.T + t, atol=1e-12)
    np.testing.assert_allclose(scale_poses(T, 2.0)[:, :3, 3], 2.0 * T[:, :3, 3])
