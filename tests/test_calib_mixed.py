"""A rig of mixed sensors (cameras of different resolutions, e.g. a Kinect v2's 512x424 beside 640x480): calibrate
puts them on one image grid (rig/reader.on_one_grid; before, it stopped with a traceback). Checked against exact gt
poses. Such rigs calibrate less accurately than one sensor's (docs/calibration.md "What is not there"), and the
cameras that are off by more than the claimed accuracy are flagged uncertain."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import yaml

from spark_cli.calib.runner import calibrate
from spark_cli.config import CalibConfig, SynthConfig
from spark_cli.geometry import se3
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader, on_one_grid
from spark_cli.synth import generate


def mixed_rig(tmp_path, seed: int, hi=(2, 3), noise: str = "kinect"):
    """The same 4-camera room rendered at 320x240 and 640x480: cameras `hi` taken from the larger render."""
    lo = generate(tmp_path / "lo", SynthConfig(scene="structured", cams=4, frames=2, width=320, height=240, noise=noise, seed=seed), progress=False)
    big = generate(tmp_path / "hi", SynthConfig(scene="structured", cams=4, frames=2, width=640, height=480, noise=noise, seed=seed), progress=False)
    rig = yaml.safe_load((lo / "rig.yaml").read_text())
    spec = yaml.safe_load((big / "rig.yaml").read_text())
    for k in hi:
        cid = rig["cameras"][k]["id"]
        shutil.rmtree(lo / cid)
        shutil.copytree(big / cid, lo / cid)
        rig["cameras"][k] = spec["cameras"][k]
    (lo / "rig.yaml").write_text(yaml.safe_dump(rig, sort_keys=False))
    return lo


def test_one_grid_pads_with_no_measurement_and_keeps_the_rays(tmp_path):
    fr = RigReader(mixed_rig(tmp_path, 0, noise="none"))[0]
    g = on_one_grid(fr)
    assert {d.shape for d in g.depth} == {(480, 640)} and {c.shape for c in g.color} == {(480, 640, 3)}
    for k in (0, 1):  # the 320x240 cameras: their pixels where they were, zero depth beyond, the edge colour repeated
        np.testing.assert_array_equal(g.depth[k][:240, :320], fr.depth[k])
        assert not g.depth[k][240:].any() and not g.depth[k][:, 320:].any()
        np.testing.assert_array_equal(g.color[k][:240, 320:], np.repeat(fr.color[k][:, -1:], 320, axis=1))
    np.testing.assert_array_equal(g.K, fr.K)
    assert on_one_grid(g) is g


@pytest.mark.parametrize("seed", [0, 3])
def test_mixed_resolutions_calibrate_and_what_is_off_is_flagged(tmp_path, seed):
    root = mixed_rig(tmp_path, seed)
    ex = calibrate(RigReader(root), CalibConfig(frames=2, dense_frames=2), progress=False)
    gt = GroundTruth(root).poses(ex.cam_ids)[0]
    r, d = se3.pose_error(se3.relative_to(ex.poses, 0), se3.relative_to(gt, 0))
    assert not ex.report["failed"], ex.report["failed"]
    # Measured: 0.11-0.33 deg / 10-19 mm (one sensor at 320x240 on these rooms: within 0.06 deg / 3.3 mm).
    assert r.max() < 0.5 and d.max() < 0.03, (r, d)
    off = {c for c, a, b in zip(ex.cam_ids, r, d) if a > 0.1 or b > 0.005}
    assert off <= set(ex.report["uncertain"]), (off, ex.report["uncertain"])
