"""GMAC calibration on small synthetic rigs (6 cameras, 320x240, Kinect noise), checked against exact gt poses."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from click.testing import CliRunner

from spark_cli.calib.runner import calibrate
from spark_cli.cli import cli
from spark_cli.io.colmap import read_colmap_images
from spark_cli.io.extrinsics import load_extrinsics
from spark_cli.io.trajectory import read_log
from spark_cli.config import CalibConfig, SynthConfig
from spark_cli.geometry import se3
from spark_cli.geometry.conventions import pose_to_w2c, scale_poses, sim3_apply_to_poses
from spark_cli.rig.format import depth_path, color_path
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader
from spark_cli.synth import generate

BUMP_CAM, BUMP_FRAME = 2, 6


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    """6-camera ring, 12 frames; camera 2 is bumped by 3 deg / 6 cm at frame 6."""
    out = tmp_path_factory.mktemp("calib") / "rig"
    cfg = SynthConfig(scene="structured", cams=6, frames=12, width=320, height=240, noise="kinect", seed=0, bump=f"{BUMP_CAM}@{BUMP_FRAME}:3deg,6cm")
    return generate(out, cfg, progress=False)


def fast_cfg(**kw) -> CalibConfig:
    return CalibConfig(**{"prior": "features", "frames": 1, "dense_frames": 1, **kw})


def errors(ex, root, t: int):
    """Mean rotation (deg) / translation (m) error of the non-reference cameras, relative to the reference."""
    gt = GroundTruth(root).poses(ex.cam_ids)[t]
    poses = ex.poses if ex.series is None else ex.series[ex.frames.index(t)]
    r, d = se3.pose_error(se3.relative_to(poses, 0), se3.relative_to(gt, 0))
    return float(r[1:].mean()), float(d[1:].mean())


def test_static_from_nothing_and_ablation(rig, tmp_path):
    # Frames before the bump: a static rig. No initial extrinsics are used (features prior). Through the CLI,
    # with both exports: they must hold the same poses as the extrinsics file.
    cfg = tmp_path / "c.yaml"
    cfg.write_text("calib:\n  frames: 1\n  dense_frames: 1\n")
    out, col, log = tmp_path / "ex.json", tmp_path / "colmap", tmp_path / "rig.log"
    res = CliRunner().invoke(cli, ["calibrate", str(rig), "--frames", f"0:{BUMP_FRAME}", "--prior", "features", "--config", str(cfg),
                                   "--out", str(out), "--export-colmap", str(col), "--export-log", str(log), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "residual mm" in res.output and str(out) in res.output
    full = load_extrinsics(out)
    np.testing.assert_allclose(read_log(log), full.poses, atol=1e-12)
    back = read_colmap_images(col / "images.txt")
    for i, c in enumerate(full.cam_ids):
        np.testing.assert_allclose(back[f"{c}.png"], full.poses[i], atol=1e-9)
    assert full.cam_ids == [f"cam{i:02d}" for i in range(6)] and not full.report["failed"]
    r, t = errors(full, rig, 0)
    assert r < 0.15 and t < 0.008, (r, t)  # looser than the 8-camera VGA target (0.1 deg / 5 mm)
    # Without L_geo only the prior is left: measurably worse (paper Table II).
    no_geo = calibrate(RigReader(rig, frames=slice(0, BUMP_FRAME)), fast_cfg(), variant="no_geo", progress=False)
    r0, t0 = errors(no_geo, rig, 0)
    assert r0 > 3 * r and t0 > 3 * t, (r0, t0, r, t)
    # Report: per-camera residual, inliers and an uncertainty estimate.
    row = full.report["cameras"]["cam03"]
    assert row["inliers"] > 300 and 0 < row["sigma_rot_deg"] < 0.2 and np.isfinite(row["residual_mm"])


def test_online_bump_detected_and_corrected(rig):
    ex = calibrate(RigReader(rig), fast_cfg(), online=True, progress=False)
    moved = [e for e in ex.report["events"] if e["event"] == "moved"]
    assert [(e["camera"], e["frame"]) for e in moved] == [(f"cam{BUMP_CAM:02d}", BUMP_FRAME)]
    # Back under the (test-size) targets within 10 frames: here already at the last frame of the sequence.
    gt = GroundTruth(rig).poses(ex.cam_ids)
    for t in range(BUMP_FRAME + 1, 12):
        r, d = se3.pose_error(se3.relative_to(ex.series[t], 0), se3.relative_to(gt[t], 0))
        assert r[BUMP_CAM] < 0.1 and d[BUMP_CAM] < 0.005, (t, r[BUMP_CAM], d[BUMP_CAM])  # the targets: 0.1 deg / 5 mm
    # Static cameras stay put: frame-to-frame jitter of the non-bumped cameras.
    others = [k for k in range(1, 6) if k != BUMP_CAM]
    jr, jt = se3.pose_error(ex.series[1:, others], ex.series[:-1, others])
    assert jr.mean() < 0.01 and jt.mean() < 0.0005, (jr.mean(), jt.mean())  # the targets: 0.01 deg / 0.5 mm


def test_file_prior_scaled_world_to_camera(rig, tmp_path):
    """A network's poses: world-to-camera, arbitrary world frame, scale 0.37 -> metric poses recovered."""
    gt = GroundTruth(rig).poses()[0]
    rng = np.random.default_rng(3)
    W = se3.perturb(np.eye(4), 40.0, 1.0, rng)
    net = sim3_apply_to_poses(1.0, W[:3, :3], W[:3, 3], scale_poses(gt, 0.37))
    np.savez(tmp_path / "vggt.npz", extrinsic=pose_to_w2c(net), convention="w2c", cams=np.array([f"cam{i:02d}" for i in range(6)]))
    ex = calibrate(RigReader(rig, frames=slice(0, BUMP_FRAME)), fast_cfg(prior="file"), variant="prior", progress=False,
                   prior_file=str(tmp_path / "vggt.npz"))
    r, t = errors(ex, rig, 0)
    assert r < 1e-4 and t < 0.01, (r, t)  # rotations exact, scale from depth-lifted keypoints
    assert "scale" in " ".join(ex.report["notes"])


def test_camera_without_overlap_is_reported(rig, tmp_path):
    """Camera 5 looks at a wall nobody else sees, camera 4 has no depth: both reported failed, never placed."""
    bad = tmp_path / "rig"
    shutil.copytree(rig, bad)
    rng = np.random.default_rng(0)
    for t in range(3):
        tex = cv2.resize(rng.integers(0, 255, (30, 40, 3)).astype(np.uint8), (320, 240), interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(color_path(bad, "cam05", t)), tex)
        wall = (1500 + rng.normal(0, 2, (240, 320))).astype(np.uint16)
        cv2.imwrite(str(depth_path(bad, "cam05", t)), wall)
        cv2.imwrite(str(depth_path(bad, "cam04", t)), np.zeros((240, 320), np.uint16))
    ex = calibrate(RigReader(bad, frames=slice(0, 3)), fast_cfg(), progress=False)
    assert "cam05" in ex.report["failed"] and "cam05" not in ex.cam_ids
    assert "no valid depth" in ex.report["failed"]["cam04"] and "cam04" not in ex.cam_ids
    assert len(ex.cam_ids) == 4 and np.all(np.isfinite(ex.poses))
    assert any(e["event"] == "failed" and e["camera"] == "cam05" for e in ex.report["events"])
    r, t = errors(ex, bad, 0)
    assert r < 0.15 and t < 0.008


def test_uncertain_flag_follows_the_claimed_accuracy(rig):
    """Right poses (within 0.1 deg / 5 mm of gt) are not flagged; claim 10x tighter accuracy than the geometry
    supports and every placed camera is reported uncertain (still placed), with the reason."""
    reader = RigReader(rig, frames=slice(0, BUMP_FRAME))
    ex = calibrate(reader, fast_cfg(frames=2, dense_frames=2), progress=False)  # one 320x240 frame: 1.6 mm 1-sigma
    gt = GroundTruth(rig).poses(ex.cam_ids)[0]
    r, d = se3.pose_error(se3.relative_to(ex.poses, 0), se3.relative_to(gt, 0))
    assert r.max() < 0.1 and d.max() < 0.005, (r, d)
    assert ex.report["uncertain"] == {} and not ex.report["failed"]
    sig = max(row["sigma_t_mm"] for row in ex.report["cameras"].values())
    tight = calibrate(reader, fast_cfg(frames=2, dense_frames=2, accuracy_t=sig / 1000 / 10), progress=False)
    assert tight.cam_ids == ex.cam_ids  # placed, only flagged
    assert set(tight.report["uncertain"]) == set(ex.cam_ids[1:])
    assert all("poorly constrained" in why for why in tight.report["uncertain"].values())
    assert any(e["event"] == "uncertain" for e in tight.report["events"])


def test_wrong_keypoint_edge_does_not_freeze_the_refinement(rig):
    """Matches of a wrong pair fit (points that land behind the partner at the true poses) are gated out each round:
    the refinement from a 0.5 deg / 1 cm start still reaches the truth (ungated, their ~1e8 px residuals stopped
    every LM step: 0.3 deg / 11 mm left on an 8-camera room)."""
    from spark_cli.calib import priors as P
    from spark_cli.calib.features import PairMatches
    from spark_cli.calib.refine import refine_static

    frames = [RigReader(rig)[0]]
    n = len(frames[0].cameras)
    cfg = fast_cfg()
    _, inl = P.feature_edges(P.feature_matches(frames, list(range(n)), cfg), cfg)
    gt = se3.relative_to(GroundTruth(rig).poses()[0], 0)
    rng = np.random.default_rng(5)
    # A bogus edge 0-3: camera 0's points paired with points of camera 3 mirrored behind it.
    p0 = rng.uniform([-1, -1, 1.5], [1, 1, 3.5], (200, 3))
    p3 = se3.apply(np.linalg.inv(gt[3]) @ gt[0], p0) * np.array([1.0, 1.0, -1.0])
    bogus = PairMatches(0, 3, rng.uniform(0, 320, (200, 2)), rng.uniform(0, 240, (200, 2)), p0, p3)
    start = gt.copy()
    start[1:] = np.stack([se3.perturb(g, 0.5, 0.01, rng) for g in gt[1:]])
    T, _, bad, _ = refine_static(frames, start, list(range(n)), 0, start.copy(), [np.zeros((6, 6))] * n, inl + [bogus], cfg, "full")
    r, d = se3.pose_error(T, gt)
    assert not bad and r.max() < 0.1 and d.max() < 0.005, (r, d)


def test_close_tie_refined_from_both_candidates(rig):
    """An 'ambiguous' camera whose two passing candidates are ~2 deg / 15-20 cm apart (the verification's blind spot)
    is refined from each against the other cameras: both end at the truth, so it is placed (within 0.1 deg /
    5 mm of gt); candidates 180 deg apart are not refined (stays failed without color), but with registered color
    the one whose colors agree wins and is placed within 0.1 deg / 5 mm -- for a camera with keypoint edges only."""
    from spark_cli.calib import priors as P
    from spark_cli.calib import verify
    from spark_cli.calib.runner import resolve_ties

    frames = [RigReader(rig)[0]]
    n = len(frames[0].cameras)
    cfg = fast_cfg()
    gt = se3.relative_to(GroundTruth(rig).poses()[0], 0)
    ok = verify.Score(0.9, 0.95, 0.001, 0.9, 5000, 2, True)
    k = 3
    from scipy.spatial.transform import Rotation

    local = lambda deg, t: gt[k] @ se3.make(Rotation.from_euler("x", deg, degrees=True).as_matrix(), np.array(t))
    near = [verify.Candidate(local(1.0, [0.09, 0.0, 0.0]), "features", ok), verify.Candidate(local(-1.0, [-0.09, 0.0, 0.0]), "features", ok)]
    assert verify.distinct(near[0].T, near[1].T, cfg)
    turned = [near[0], verify.Candidate(gt[k] @ se3.make(np.diag([-1.0, 1.0, -1.0]), np.zeros(3)), "turned", ok)]
    active = [j for j in range(n) if j != k]
    failed = {k: "ambiguous: two registrations 2 deg / 0.08 m apart explain the depth equally well"}
    # turned tie: depth alone does not try it; the colors (registered) settle it for the textured room
    colored = [verify.Candidate(gt[k].copy(), "features", ok), turned[1]]
    from spark_cli.calib.posegraph import Edge

    for cands, placed, color in ((near, True, False), (turned, False, False), (colored, True, True), (colored, False, None)):
        # a camera with keypoint edges (a textured room); color=None: the same tie without any (a plain camera,
        # whose smooth colours correlate under a turn too) is not settled by the colours
        edges = [] if color is None else [Edge(0, k, gt[k], 50.0, np.eye(6))]
        pr = P.Prior([None] * n, [None] * n, [None] * n, edges=edges)
        pr.decisions = {k: verify.Decision(cands[0].T, False, "features", 0.0, ok, failed[k], cands)}
        out = resolve_ties(frames, gt.copy(), active, 0, dict(failed), pr, cfg, "full", registered=color is not False)
        assert (k in out) == placed
        if placed:
            r, d = se3.pose_error(out[k][0], gt[k])
            assert r < 0.1 and d < 0.005, (r, d)
