"""Microsoft 7-Scenes layout: `frame-NNNNNN.color.{png,jpg}`, `.depth.png`, `.pose.txt` (in SRC or SRC/frames).

Poses are 4x4 camera-to-world (the depth camera's). Depth is NOT registered to color (color_registered: false);
the intrinsics are the depth camera's, from camera-intrinsics.txt when present (a 3x3 K).
Raw depth 65535 marks missing measurements in the original release, like 0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spark_cli.errors import SparkError
from spark_cli.geometry.se3 import orthonormalize
from spark_cli.rig.importers.base import Sequence, SourceFrame, image_size, make_intrinsics, register

DEFAULT_INTRINSICS = (585.0, 585.0, 320.0, 240.0)  # 7-Scenes' published depth intrinsics
DEPTH_SCALE = 1000.0  # millimetres


def _read_pose(path: Path) -> np.ndarray:
    try:
        T = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except (OSError, ValueError) as e:
        raise SparkError(f"bad pose file ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})", path) from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SparkError(f"bad pose file: expected a finite 4x4 matrix, got shape {T.shape}", path)
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise SparkError("bad pose file: not a rigid transform", path)
    return orthonormalize(T)  # the published rotations are orthonormal only to ~2e-4


def _read_K(src: Path):
    for p in (src / "camera-intrinsics.txt", src.parent / "camera-intrinsics.txt"):
        if p.is_file():
            try:
                K = np.loadtxt(p, dtype=np.float64)
            except ValueError:
                raise SparkError("camera-intrinsics.txt must hold a 3x3 matrix of numbers", p) from None
            if K.shape != (3, 3):
                raise SparkError(f"camera-intrinsics.txt must hold a 3x3 matrix, got shape {K.shape}", p)
            return (K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    return DEFAULT_INTRINSICS


@register("7scenes")
def open_sevenscenes(src: Path, fx=None, fy=None, cx=None, cy=None) -> Sequence:
    folder = src / "frames" if (src / "frames").is_dir() else src
    poses = sorted(folder.glob("frame-*.pose.txt"))
    if not poses:
        raise SparkError("no frame-NNNNNN.pose.txt files (7-Scenes layout)", folder)
    frames = []
    for p in poses:
        stem = p.name[: -len(".pose.txt")]
        color = next((folder / f"{stem}.color{e}" for e in (".png", ".jpg") if (folder / f"{stem}.color{e}").is_file()), None)
        depth = folder / f"{stem}.depth.png"
        if color is None:
            raise SparkError(f"missing color image {stem}.color.png/.jpg", folder)
        if not depth.is_file():
            raise SparkError("missing depth image", depth)
        num = stem.split("-", 1)[1]
        frames.append(SourceFrame(stem, color, depth, _read_pose(p), int(num) / 30.0 if num.isdigit() else 0.0))
    w, h = image_size(frames[0].color)
    return Sequence("7scenes", src, frames, make_intrinsics(_read_K(src), fx, fy, cx, cy), w, h, DEPTH_SCALE, False, invalid_depth=(0, 65535))
