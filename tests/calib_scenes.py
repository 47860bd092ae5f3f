"""Test rigs for the calibration's verification, rendered with the synth primitives (spark_cli.synth):
a bare symmetric room, and plain (textureless) colors over any synth rig. Exact gt poses in gt/poses.npz."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from spark_cli.rig.format import CameraSpec, RigSpec, color_path, depth_path, save_rig
from spark_cli.rig.groundtruth import save_poses
from spark_cli.synth.layout import kinect_intrinsics, ring_layout
from spark_cli.synth.mesh import box, concat
from spark_cli.synth.noise import apply_noise, to_uint16
from spark_cli.synth.render import MeshRaycaster, make_rays


def bare_room(X: float = 2.5, Y: float = 2.2, Z: float = 2.8, w: float = 0.1):
    """Floor, ceiling, four walls: the same depth under a 180-degree turn about the room's vertical axis."""
    return concat([box((-X - w, -Y - w, -w), (X + w, Y + w, 0.0), 1), box((-X - w, -Y - w, Z), (X + w, Y + w, Z + w), 2),
                   box((-X - w, -Y - w, 0), (X + w, -Y, Z), 3), box((-X - w, Y, 0), (X + w, Y + w, Z), 4),
                   box((-X - w, -Y, 0), (-X, Y, Z), 5), box((X, -Y, 0), (X + w, Y, Z), 6)])


def render_rig(out: Path, mesh, poses: np.ndarray, width: int = 320, height: int = 240, seed: int = 0, frames: int = 1) -> Path:
    """A static rig of `mesh` seen from `poses` (N,4,4), Kinect noise, plain gray color, no rig.yaml poses."""
    intr = kinect_intrinsics(width, height)
    ids = [f"cam{i:02d}" for i in range(len(poses))]
    save_rig(RigSpec("test-bare", 30.0, [CameraSpec(c, width, height, intr) for c in ids], 1000.0, out), out)
    save_poses(out / "gt", np.repeat(poses[None], frames, 0), ids)
    hits = MeshRaycaster(mesh, seed, intr.fx).cast(make_rays(poses, intr.K, height, width))
    for t in range(frames):
        gen = torch.Generator().manual_seed(seed * 100 + t)
        d16 = to_uint16(apply_noise(hits.depth, "kinect", gen, hits.cos, intr.K), 1000.0)
        for i, c in enumerate(ids):
            for p, img in ((depth_path(out, c, t), d16[i]), (color_path(out, c, t), np.full((height, width, 3), 128, np.uint8))):
                p.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(p), np.asarray(img))
    return out


def ring(n: int, seed: int) -> np.ndarray:
    return ring_layout(n, seed, (0.0, 0.0, 0.75))


def make_plain(root: Path) -> Path:
    """Replace every color image of a rig by flat gray: no texture at all (keypoints find nothing)."""
    for p in root.glob("cam*/color/*"):
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), np.full_like(img, 128))
    return root
