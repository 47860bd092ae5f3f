"""A rig of mixed sensors (cameras of different resolutions, e.g. a Kinect v2's 512x424 beside 640x480): calibrate
puts them on one image grid (rig/reader.on_one_grid; before, it stopped with a traceback). The dense term's patch
means sit off edges and curves by amounts that differ between the sensors; calib.dense_planar_sigmas (off by
default, docs/calibration.md) keeps only the planar patches and makes such rigs as accurate as one sensor. Checked
against exact gt poses."""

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
def test_mixed_resolutions_calibrate_and_the_planarity_test_makes_them_as_accurate_as_one_sensor(tmp_path, seed):
    root = mixed_rig(tmp_path, seed)
    for planar in (0.0, 2.0):
        ex = calibrate(RigReader(root), CalibConfig(frames=2, dense_frames=2, dense_planar_sigmas=planar), progress=False)
        gt = GroundTruth(root).poses(ex.cam_ids)[0]
        r, d = se3.pose_error(se3.relative_to(ex.poses, 0), se3.relative_to(gt, 0))
        assert not ex.report["failed"], ex.report["failed"]
        if planar == 0:
            # Measured 0.11-0.33 deg / 10-19 mm, and what is off by more than the claimed accuracy is flagged.
            assert r.max() < 0.5 and d.max() < 0.03, (r, d)
            off = {c for c, a, b in zip(ex.cam_ids, r, d) if a > 0.1 or b > 0.005}
            assert off and off <= set(ex.report["uncertain"]), (off, ex.report["uncertain"])
        else:
            # Measured 0.016-0.053 deg / 1.1-3.6 mm, as one sensor (0.06 deg / 3.3 mm).
            assert r.max() < 0.1 and d.max() < 0.005, (r, d)
