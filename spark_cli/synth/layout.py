"""Camera rigs around the scene: a ring of inward-looking cameras at varied heights and tilts, and intrinsics.

Camera i sits at angle 2*pi*i/N on an ellipse inside the room (so ring neighbours overlap), at one of a few
heights, and looks at a point jittered around the scene centre (which varies pitch and yaw); a small roll is
added. Works for N = 1 .. hundreds (neighbours get closer as N grows).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from spark_cli.geometry import se3
from spark_cli.rig.format import Intrinsics

RING = (1.9, 1.6)  # ellipse semi-axes (x, y), metres: 0.6 m inside the 5 x 4.4 m room walls
HEIGHTS = (1.5, 1.85, 1.3, 1.7)  # camera heights cycled around the ring, metres
TARGET_JITTER = 0.25  # look-at point spread around the centre, metres
ROLL_DEG = 3.0  # max |roll|, degrees


def kinect_intrinsics(width: int, height: int) -> Intrinsics:
    """Kinect-like pinhole: fx = fy = 525 * W/640, principal point at the image centre."""
    f = 525.0 * width / 640.0
    return Intrinsics(f, f, width / 2 - 0.5, height / 2 - 0.5)


def ring_layout(n: int, seed: int, center=(0.0, 0.0, 0.75)) -> np.ndarray:
    """(n,4,4) T_world_cam of n cameras around `center`, deterministic for a seed."""
    rng = np.random.default_rng([seed, 10])
    center = np.asarray(center, float)
    poses = np.zeros((n, 4, 4))
    phase = rng.uniform(0, 2 * np.pi)
    for i in range(n):
        a = phase + 2 * np.pi * i / n + rng.uniform(-0.05, 0.05) * (2 * np.pi / max(n, 4))
        eye = np.array([RING[0] * np.cos(a), RING[1] * np.sin(a), HEIGHTS[i % len(HEIGHTS)] + rng.uniform(-0.1, 0.1)])
        target = center + np.append(rng.uniform(-TARGET_JITTER, TARGET_JITTER, 2), rng.uniform(-0.15, 0.15))
        T = se3.look_at(eye, target)
        roll = Rotation.from_euler("z", rng.uniform(-ROLL_DEG, ROLL_DEG), degrees=True).as_matrix()
        T[:3, :3] = T[:3, :3] @ roll  # about the optical axis
        poses[i] = T
    return poses
