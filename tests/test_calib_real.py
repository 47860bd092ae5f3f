"""GMAC on virtual rigs from real recordings (../shared/data; skipped without it).

The data sets' poses are references, not truth, so our extrinsics are checked by how well the cameras'
surfaces agree with them, by where an independent point-to-plane ICP started from the *reference* ends, and
by the refinement ending at the same poses whether it starts from nothing or from the reference.
"""

from __future__ import annotations

import numpy as np

from spark_cli.calib.agreement import pair_icp, surface_gap
from spark_cli.calib.runner import calibrate
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.importers import import_recording
from spark_cli.rig.reader import RigReader


def _virtual_rig(fmt, src, out):
    """6 well-spread overlapping frames as cameras; rig.yaml carries the reference poses (used only by --prior rig)."""
    import_recording(fmt, src, out, cams=6, extrinsics=True)
    ref = se3.relative_to(GroundTruth(out).poses()[0], 0)
    return RigReader(out, color=False)[0], ref


def _calibrated(fmt, src, out, cfg):
    """The virtual rig's frame and reference poses, our poses (relative to camera 0), and both surface gaps."""
    fr, G = _virtual_rig(fmt, src, out)
    ex = calibrate(RigReader(out), cfg, progress=False)
    assert not ex.report["failed"] and len(ex.cam_ids) == 6
    P = se3.relative_to(ex.poses, 0)
    return fr, G, P, surface_gap(fr, P, list(range(6))), surface_gap(fr, G, list(range(6)))


def test_livingroom_features_poses_are_what_the_depth_says(livingroom, tmp_path):
    fr, G, P, ours, ref = _calibrated("redwood", livingroom, tmp_path / "lr", CalibConfig(prior="features"))
    assert ours < ref - 0.5, (ours, ref)  # measured 4.10 vs 5.10 mm
    rr, dd = se3.pose_error(P, G)
    # Measured: mean 0.39 deg / 10.7 mm; cam05 0.67 deg / 21.9 mm (the 0.5 deg / 2 cm target holds for cam01-04).
    assert rr.max() < 0.75 and dd.max() < 0.025 and (rr[1:5] < 0.5).all() and (dd[1:5] < 0.02).all(), (rr, dd)
    # The difference is the reference's: ICP from the reference relative pose of every pair with cam05 moves it
    # by 0.45-0.7 deg / 17-22 mm, onto our relative pose (measured within 0.02 deg / 0.4 mm).
    for i in (0, 2, 4):
        T_ref = np.linalg.inv(G[i]) @ G[5]
        T, fit = pair_icp(fr, i, 5, T_ref)
        moved = se3.pose_error(T, T_ref)
        r, t = se3.pose_error(T, np.linalg.inv(P[i]) @ P[5])
        assert fit > 0.3 and moved[0] > 0.3 and moved[1] > 0.01, (i, fit, moved)
        assert r < 0.05 and t < 0.001, (i, r, t)


def test_sevenscenes_geometric_agrees_better_and_does_not_depend_on_the_start(sevenscenes, tmp_path):
    out = tmp_path / "7s"
    # One RANSAC restart: this room has no look-alike solution (3 restarts gave the identical poses, 6 s slower).
    fr, G, P, ours, ref = _calibrated("7scenes", sevenscenes, out, CalibConfig(prior="geometric", geo_hypotheses=1))
    assert ours < ref - 1.0, (ours, ref)  # measured 11.46 vs 13.27 mm
    rr, dd = se3.pose_error(P, G)
    # Measured: rotation <= 2.07 deg (target 3); translation mean 56 mm, cam04 106 mm (target 8 cm not met there:
    # pairwise ICP on this Kinect depth leaves loops open by 18-69 mm, see docs/calibration.md).
    assert rr.max() < 2.5 and dd[1:].mean() < 0.065 and dd.max() < 0.12, (rr, dd)
    assert np.sort(dd)[-2] < 0.08, dd  # every camera but cam04 within 8 cm
    # Started from the reference poses (rig.yaml) instead of from nothing, the refinement ends at the same poses
    # (measured <= 0.55 deg / 13 mm apart; 0.9 deg / 38 mm before it iterated to convergence at a 2 cm gate).
    exr = calibrate(RigReader(out), CalibConfig(prior="rig"), progress=False)
    R = se3.relative_to(exr.poses, 0)
    r, t = se3.pose_error(R, P)
    assert r.max() < 0.8 and t.max() < 0.02, (r, t)
