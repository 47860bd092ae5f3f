"""COLMAP text model export (cameras.txt, images.txt, points3D.txt) of calibrated rig poses.

COLMAP stores world-to-camera poses: images.txt has `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` with
X_cam = R(q) X_world + t, followed by one (here empty) line of 2D points. We write T_world_cam inverted
(geometry/conventions.pose_to_colmap), one PINHOLE (or OPENCV with distortion) camera per rig camera, and an
empty points3D.txt, which COLMAP accepts as a model with known poses (e.g. for point_triangulator).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spark_cli.errors import SparkError
from spark_cli.geometry.conventions import colmap_to_pose, pose_to_colmap
from spark_cli.io.atomic import atomic_dir
from spark_cli.rig.format import CameraSpec


def _camera_line(cid: int, cam: CameraSpec) -> str:
    k = cam.intrinsics
    if k.distortion and any(abs(d) > 0 for d in k.distortion):
        d = (list(k.distortion) + [0.0] * 4)[:4]  # OPENCV model: k1 k2 p1 p2
        params = [k.fx, k.fy, k.cx, k.cy, *d]
        model = "OPENCV"
    else:
        params, model = [k.fx, k.fy, k.cx, k.cy], "PINHOLE"
    return f"{cid} {model} {cam.width} {cam.height} " + " ".join(repr(float(p)) for p in params)


def write_colmap_text(out_dir: str | Path, cameras: list[CameraSpec], poses: np.ndarray, names: list[str] | None = None, overwrite: bool = True) -> Path:
    """Write a COLMAP text model for cameras (N) with T_world_cam poses (N,4,4); image names default to `<id>.png`."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (len(cameras), 4, 4) or not np.all(np.isfinite(poses)):
        raise ValueError(f"poses must be finite ({len(cameras)},4,4), got {poses.shape}")
    names = names or [f"{c.id}.png" for c in cameras]
    q, t = pose_to_colmap(poses)
    cam_lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    img_lines = ["# Image list with two lines of data per image:", "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME (world-to-camera)", "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for i, (cam, name) in enumerate(zip(cameras, names), start=1):
        cam_lines.append(_camera_line(i, cam))
        img_lines.append(f"{i} " + " ".join(repr(float(v)) for v in [*q[i - 1], *t[i - 1]]) + f" {i} {name}")
        img_lines.append("")
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        (tmp / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
        (tmp / "images.txt").write_text("\n".join(img_lines) + "\n")
        (tmp / "points3D.txt").write_text("# 3D point list (empty: poses only)\n")
    return out_dir


def read_colmap_images(path: str | Path) -> dict[str, np.ndarray]:
    """images.txt -> {NAME: T_world_cam}. Lines after each pose line (2D points) are skipped."""
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    except FileNotFoundError:
        raise SparkError("COLMAP images.txt not found", path) from None
    out = {}
    for k in range(0, len(lines), 2):
        parts = lines[k].split()
        if not parts:
            continue
        if len(parts) < 10:
            raise SparkError(f"malformed image line {lines[k]!r}", path)
        v = np.array([float(x) for x in parts[1:8]])
        out[parts[9]] = colmap_to_pose(v[:4], v[4:7])
    return out
