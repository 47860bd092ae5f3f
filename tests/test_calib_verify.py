"""Every placement is verified against the depth (calib/verify.py): right, or reported failed -- never silently wrong.

Small rigs (4 cameras, 320x240, Kinect noise) from the synth primitives; numbers against the exact gt poses."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from calib_scenes import bare_room, make_plain, render_rig, ring
from spark_cli.calib import verify
from spark_cli.calib.runner import calibrate
from spark_cli.cli import cli
from spark_cli.config import CalibConfig, SynthConfig
from spark_cli.geometry import se3
from spark_cli.io.extrinsics import Extrinsics, load_extrinsics, save_extrinsics
from spark_cli.rig.format import load_rig, save_rig
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader
from spark_cli.synth import generate

SEEDS = (0, 3)


@pytest.fixture(autouse=True)
def one_thread():
    """As calibrate does: the per-pair tensors are small, intra-op threads cost more than they save."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module", params=SEEDS)
def rig(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"verify{request.param}") / "rig"
    return generate(out, SynthConfig(scene="structured", cams=4, frames=1, width=320, height=240, seed=request.param), progress=False)


def gt_rel(root, ids=None) -> np.ndarray:
    G = GroundTruth(root).poses(ids)[0]
    return se3.inverse(G[0])[None] @ G


def turn(T: np.ndarray, deg: float, axis=(0, 0, 1), move=(0, 0, 0)) -> np.ndarray:
    D = se3.make(Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix(), np.asarray(move, float))
    return T @ D


def errors(ex, root) -> dict[str, tuple[float, float]]:
    gt = GroundTruth(root).poses(ex.cam_ids)[0]
    r, d = se3.pose_error(se3.relative_to(ex.poses, 0), se3.relative_to(gt, 0))
    return {c: (float(r[k]), float(d[k])) for k, c in enumerate(ex.cam_ids)}


def test_true_poses_pass_perturbed_fail(rig):
    fr = RigReader(rig)[0]
    T = gt_rel(rig)
    V = verify.prepare([fr.depth], fr.K)
    cfg = CalibConfig()
    for k in (1, 2, 3):
        others = [j for j in range(4) if j != k]
        ok = verify.score(V, T, k, others, cfg)
        assert ok.passed and ok.front < 0.03 and ok.agree > 0.4, (k, ok)
        for bad in (turn(T[k], 180), turn(T[k], 180, (0, 1, 0)), turn(T[k], 0, move=(1.0, 0, 0)), turn(T[k], 3, (0, 1, 0)),
                    turn(T[k], 0, move=(0, 0.1, 0))):
            W = T.copy()
            W[k] = bad
            s = verify.score(V, W, k, others, cfg)
            assert not s.passed and s.score < ok.score - 0.1 and s.reason, (k, s)


def test_choose_needs_a_margin(rig):
    """Two distinct candidates scoring the same: ambiguous (not placed); a clear winner: placed, margin reported."""
    fr = RigReader(rig)[0]
    T = gt_rel(rig)
    V = verify.prepare([fr.depth], fr.K)
    cfg = CalibConfig()
    d = verify.choose(V, T, 1, [0, 2, 3], [verify.Candidate(T[1], "a"), verify.Candidate(turn(T[1], 180), "b")], cfg)
    assert d.accepted and d.source == "a" and d.margin > 0.3
    d = verify.choose(V, T, 1, [0, 2, 3], [verify.Candidate(T[1], "a"), verify.Candidate(T[1].copy(), "b")], cfg)
    assert d.accepted and not np.isfinite(d.margin)  # the same pose twice is one candidate, not a rival
    tie = dict(verify_margin=1.0)  # any runner-up within 1.0 of score: ambiguous
    d = verify.choose(V, T, 1, [0, 2, 3], [verify.Candidate(T[1], "a"), verify.Candidate(turn(T[1], 0.5, move=(0.2, 0, 0)), "b")],
                      CalibConfig(**tie, verify_tol=0.5, verify_max_front=1.0))
    assert not d.accepted and d.reason.startswith("ambiguous: two registrations")


@pytest.mark.parametrize("seed", [0, 1])
def test_symmetric_room_is_reported_ambiguous_not_placed(tmp_path, seed):
    root = render_rig(tmp_path / "bare", bare_room(), ring(4, seed), seed=seed)
    ex = calibrate(RigReader(root), CalibConfig(frames=1, dense_frames=1), progress=False)
    for c, (r, t) in errors(ex, root).items():  # whatever is placed is right
        assert r < 0.5 and t < 0.02, (c, r, t)
    assert ex.report["failed"], "a bare room cannot be calibrated from depth alone"
    assert any(w.startswith("ambiguous") for w in ex.report["failed"].values()), ex.report["failed"]
    assert set(ex.failed) == set(ex.report["failed"])  # reported, with the reason, in the extrinsics too


@pytest.mark.parametrize("prior", ["rig", "file"])
def test_wrong_prior_pose_is_rejected_and_reported(rig, tmp_path, prior):
    """rig.yaml with cam02 turned 180 deg and cam03 moved 1 m (a prior file: cam02 turned only, so that the file's
    metric scale can still be found from the keypoints): rejected by the verification, reported, and not refined
    into a confident wrong pose (placed only where keypoints give a verified pose instead)."""
    G = GroundTruth(rig).poses()[0].copy()
    G[2] = turn(G[2], 180, (0, 1, 0))
    wrong = ["cam02"]
    root, kw = rig, {}
    if prior == "rig":
        G[3] = turn(G[3], 0, move=(1.0, 0, 0))
        wrong.append("cam03")
        root = tmp_path / "rig"
        shutil.copytree(rig, root)
        spec = load_rig(root)
        for c, T in zip(spec.cameras, G):
            c.T_world_cam = T
        save_rig(spec, root)
    else:
        kw["prior_file"] = str(tmp_path / "prior.npz")
        np.savez(kw["prior_file"], extrinsic=G, convention="c2w")
    ex = calibrate(RigReader(root), CalibConfig(prior=prior, frames=1, dense_frames=1), progress=False, **kw)
    notes = " ".join(ex.report["notes"])
    for c in wrong:
        assert f"{prior} pose of {c} was rejected by the verification" in notes, notes
        assert c in ex.report["failed"] or ex.report["cameras"][c]["candidate"] != prior
    for c, (r, t) in errors(ex, root).items():
        # Measured 0.03-0.45 deg / 1-19 mm, but 1.0 deg / 36 mm for cam03 of seed 3 (file): refined from its exact
        # pose with two partners and 19 keypoint inliers, and still passing the verification (known weakness,
        # docs/calibration.md "What is not there").
        assert r < 1.5 and t < 0.05, (c, r, t)


def test_rig_yaml_a_bit_off_converges(tmp_path):
    out = tmp_path / "rig"
    generate(out, SynthConfig(scene="structured", cams=4, frames=1, width=320, height=240, seed=5, perturb="5deg,10cm"), progress=False)
    make_plain(out)  # only rig.yaml and the depth: no keypoints to fall back on
    ex = calibrate(RigReader(out), CalibConfig(prior="rig", frames=1, dense_frames=1), progress=False)
    assert sorted(ex.cam_ids + list(ex.report["failed"])) == [f"cam{i:02d}" for i in range(4)]
    for c, (r, t) in errors(ex, out).items():
        assert r < 0.3 and t < 0.01, (c, r, t)


def test_plain_walls_walking_person_from_nothing(tmp_path):
    out = tmp_path / "rig"
    generate(out, SynthConfig(scene="dynamic", cams=6, frames=4, width=320, height=240, seed=2), progress=False)
    make_plain(out)
    spec = load_rig(out)
    for c in spec.cameras:
        c.T_world_cam = None
    save_rig(spec, out)
    ex = calibrate(RigReader(out), CalibConfig(), progress=False)
    assert sorted(ex.cam_ids + list(ex.report["failed"])) == [f"cam{i:02d}" for i in range(6)]
    for c, (r, t) in errors(ex, out).items():  # never silently wrong
        assert r < 0.2 and t < 0.01, (c, r, t, ex.report["cameras"][c])


def test_fuse_leaves_failed_cameras_out(rig, tmp_path):
    ids = [f"cam{i:02d}" for i in range(4)]
    G = GroundTruth(rig).poses(ids)[0]
    ex = Extrinsics(["cam00", "cam01", "cam03"], G[[0, 1, 3]], report={"failed": {"cam02": "ambiguous: test"}, "uncertain": {"cam03": "poorly constrained: test"}},
                    failed={"cam02": ("ambiguous: test", G[2])})
    f = tmp_path / "ex.json"
    save_extrinsics(ex, f)
    back = load_extrinsics(f)
    assert back.cam_ids == ["cam00", "cam01", "cam03"] and back.failed["cam02"][0] == "ambiguous: test"
    np.testing.assert_allclose(back.failed["cam02"][1], G[2])
    res = CliRunner().invoke(cli, ["fuse", str(rig), "--extrinsics", str(f), "--out", str(tmp_path / "o"), "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "left out: cam02 (calibration failed: ambiguous: test)" in res.output
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["cameras"] == 3 and s["left_out"] == {"cam02": "ambiguous: test"} and s["camera_ids"] == ["cam00", "cam01", "cam03"]
    # an uncertain camera is fused, and said so (never silently)
    assert "warning: cam03 is fused but its calibration is uncertain: poorly constrained: test" in res.output
    assert s["uncertain"] == {"cam03": "poorly constrained: test"}
    res = CliRunner().invoke(cli, ["fuse", str(rig), "--extrinsics", str(f), "--out", str(tmp_path / "o2"), "--include-failed", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "included although calibration failed" in res.output
    s = json.loads((tmp_path / "o2" / "summary.json").read_text())
    assert s["cameras"] == 4 and s["included_failed"] == {"cam02": "ambiguous: test"}
    # An older file without 'failed' still loads, with no failed cameras.
    doc = json.loads(f.read_text())
    del doc["failed"]
    f.write_text(json.dumps(doc))
    assert load_extrinsics(f).failed == {}


def _project(K, p, H: int, W: int):
    """The plain projection (integer pixels, in-image test on them, compacted): what verify._pixels must equal."""
    z = p[:, 2]
    zc = z.clamp(min=1e-6)
    u = (K[0, 0] * p[:, 0] / zc + K[0, 2]).round().long()
    v = (K[1, 1] * p[:, 1] / zc + K[1, 2]).round().long()
    inside = (z > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    return u[inside], v[inside], z[inside], inside


def test_pixels_are_the_projected_pixels():
    """verify._pixels (the counts' projection, no compaction) lands the same points on the same pixels as the plain
    projection, including points on the rounding edges of the image, behind the camera and at NaN."""
    import torch

    rng = np.random.default_rng(0)
    H, W = 12, 16
    K = torch.tensor([[10.0, 0, 7.5], [0, 10.0, 5.5], [0, 0, 1]])
    z = torch.as_tensor(rng.uniform(-0.5, 3, 4000), dtype=torch.float32)
    u = torch.as_tensor(rng.uniform(-2, W + 2, 4000), dtype=torch.float32)
    v = torch.as_tensor(rng.uniform(-2, H + 2, 4000), dtype=torch.float32)
    u[:8] = torch.tensor([-0.5, -0.51, W - 0.5, W - 0.51, 0.5, 1.5, -1.5, float("nan")])
    v[:8] = torch.tensor([-0.5, H - 0.5, H - 0.51, -0.49, 2.5, 3.5, 4.0, 4.0])
    z[:8] = 2.0
    p = torch.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    uu, vv, zz, inside = _project(K, p, H, W)
    pix, ins = verify._pixels(K, p[:, 0], p[:, 1], p[:, 2], H, W)
    assert torch.equal(ins, inside) and torch.equal(pix[ins], vv * W + uu) and bool((pix[~ins] == 0).all())
    assert 0 < int(inside.sum()) < len(z)


def test_a_group_wrong_together_contradicts_the_others_pair_by_pair(rig):
    """Cameras 2 and 3 moved as one (a group turned together): they agree with each other, and their depth
    contradicts cameras 0 and 1 pair by pair; at the true poses no pair contradicts."""
    fr = RigReader(rig)[0]
    T = gt_rel(rig)
    V = verify.prepare([fr.depth], fr.K)
    cfg = CalibConfig()
    assert verify.contradictions(V, T, [0, 1, 2, 3], cfg) == []
    W = T.copy()
    D = se3.make(Rotation.from_rotvec(np.radians(8.0) * np.array([0.0, 1.0, 0.0])).as_matrix(), np.array([0.15, 0.0, 0.0]))
    W[2], W[3] = D @ T[2], D @ T[3]
    found = verify.contradictions(V, W, [0, 1, 2, 3], cfg)
    pairs = {(k, j) for k, j, _, _ in found}
    assert pairs and pairs <= {(0, 2), (0, 3), (1, 2), (1, 3)}, found
    for k, j, share, land in found:
        assert share > cfg.verify_max_front and land >= cfg.verify_min_points


def test_contradictions_fail_cameras_against_the_reference_and_flag_the_rest():
    from spark_cli.calib.runner import _contradicted

    ids = ["cam00", "cam01", "cam02", "cam03", "cam04"]
    wrong, out = _contradicted([(0, 2, 0.14, 9000), (1, 3, 0.12, 5000), (2, 3, 0.08, 700)], 0, ids, CalibConfig())
    assert set(wrong) == {2} and set(out) == {1, 3, 4}  # failed: against the reference; flagged: every other camera
    assert wrong[2].startswith("its depth contradicts the reference camera cam00") and "14% of the 9000 points" in wrong[2]
    assert out[3].startswith("its depth contradicts other cameras' at the refined poses (12% of the 5000 points it and cam01")
    assert "8% of the 700 points it and cam02" in out[3] and "12% of the 5000 points it and cam03" in out[1]
    assert out[4].startswith("the refined poses contradict each other (cam00-cam02 14%, cam01-cam03 12%, cam02-cam03 8%")
    assert _contradicted([], 0, ids, CalibConfig()) == ({}, {})
