"""Partner sums carried between kernel calls (fuseflow.PARTNERS): the clouds must not depend on how many partners
one call sums, bit for bit (the same floats added in the same order), on random multi-camera rigs whose tiles
have more partners than one call takes."""

from __future__ import annotations

import numpy as np
import pytest

from fusion_synth import camera, frame_of, plane_depth
from spark_cli.config import FuseConfig
from spark_cli.fusion import fuseflow
from spark_cli.geometry import se3
from spark_cli.synth.noise import apply_noise


def random_wall_rig(seed: int, n: int):
    """n cameras at random angles (+-50 deg), distances and heights, all looking at the wall x = 0 near z = 1: most
    wall tiles are seen by every camera (n - 1 partners). Kinect noise and flying pixels."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        a, d = np.radians(rng.uniform(-50, 50)), rng.uniform(1.2, 2.2)
        eye = np.array([d * np.cos(a), d * np.sin(a), rng.uniform(0.7, 1.3)])
        poses.append(se3.look_at(eye, np.array([0.0, rng.uniform(-0.2, 0.2), rng.uniform(0.8, 1.2)])))
    poses = np.stack(poses)
    cams = [camera(f"c{i}", T) for i, T in enumerate(poses)]
    n_wall = np.array([1.0, 0.0, 0.0])
    depths = [apply_noise(plane_depth(T, n_wall, 0.0, c.intrinsics.K), "kinect", 100 * seed + i) for i, (T, c) in enumerate(zip(poses, cams))]
    return cams, poses, frame_of(cams, depths)


@pytest.mark.parametrize("seed", range(4))
def test_carried_partner_sums_give_the_same_cloud_bit_for_bit(seed):
    cams, poses, frame = random_wall_rig(seed, 5 + seed % 2)
    clouds, steps = {}, {}
    for partners in (1, 2, 3, 0):  # 0: eager's default, every tile in one call, nothing carried
        fuser = fuseflow.FuseFlow(FuseConfig(compile="off", neighbors=5), cams, "cpu")
        fuser.partners = partners  # the compiled kernels' bookkeeping (fuseflow.PARTNERS), run eager
        groups = fuser._groups

        def spy(*a, _groups=groups, _p=partners):
            calls, rows, m = _groups(*a)
            steps[_p] = max(c[0] for c in calls)  # the last call's step: how often a tile's sums were carried
            return calls, rows, m

        fuser._groups = spy
        clouds[partners] = fuser.fuse_frame(frame, poses)
    assert steps[0] == 0 and steps[1] >= 3  # ... and with one partner per call, sums carried over 3 or more calls
    ref = clouds[0]
    for partners, c in clouds.items():
        for k in ("points", "colors", "confidence", "views"):
            assert np.array_equal(getattr(c, k), getattr(ref, k)), (partners, k)
    # the points are on the wall (gt: x = 0) and most were seen by several cameras
    assert len(ref) > 5000 and np.median(np.abs(ref.points[:, 0])) < 0.005 and np.mean(ref.views >= 3) > 0.5
