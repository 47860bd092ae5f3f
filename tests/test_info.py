"""`spark info`: the summary's numbers against a rig with hand-known depth, extrinsics and ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from spark_cli.cli import cli
from spark_cli.rig.format import CameraSpec, Intrinsics, RigSpec, save_rig
from spark_cli.rig.groundtruth import save_poses
from spark_cli.rig.summary import sample_positions, summarize_rig

W, H, T = 20, 10, 5


def make_rig(root: Path, extrinsics=(True, False)) -> Path:
    """Camera c, frame t: depth (1 + c + t/10) m on the right half, 0 on the left half (valid share 0.5)."""
    cams = [CameraSpec(f"c{c}", W, H, Intrinsics(30.0, 31.0, 9.5, 4.5), np.eye(4) if e else None) for c, e in enumerate(extrinsics)]
    save_rig(RigSpec("info-test", 5.0, cams, 1000.0, root, False), root)
    for c in range(len(cams)):
        (root / f"c{c}/color").mkdir(parents=True)
        (root / f"c{c}/depth").mkdir()
        for t in range(T):
            d = np.zeros((H, W), np.uint16)
            d[:, W // 2 :] = 1000 + 1000 * c + 100 * t
            cv2.imwrite(str(root / f"c{c}/depth/{t:06d}.png"), d)
            cv2.imwrite(str(root / f"c{c}/color/{t:06d}.jpg"), np.zeros((H, W, 3), np.uint8))
    return root


def test_sample_positions():
    assert sample_positions(5, 3) == [0, 2, 4]
    assert sample_positions(1, 3) == [0]
    assert sample_positions(100, 2) == [0, 99]


def test_summary_numbers(tmp_path):
    root = make_rig(tmp_path / "r")
    s = summarize_rig(root, sample_frames=3)
    assert s["frames"] == T and s["fps"] == 5.0 and s["duration_s"] == pytest.approx(1.0)
    assert s["depth_scale"] == 1000.0 and s["color_registered"] is False
    assert s["sampled_frames"] == [0, 2, 4]
    assert s["extrinsics"] == "1 of 2"
    c0, c1 = s["cameras"]
    assert (c0["id"], c0["width"], c0["height"]) == ("c0", W, H)
    assert c0["intrinsics"] == {"fx": 30.0, "fy": 31.0, "cx": 9.5, "cy": 4.5, "distortion": None}
    assert c0["T_world_cam"] == np.eye(4).tolist() and c1["T_world_cam"] is None
    # camera 0 over frames 0, 2, 4: depths 1.0, 1.2, 1.4 m in equal amounts
    assert c0["depth"]["valid_share"] == 0.5
    assert c0["depth"]["p50"] == pytest.approx(1.2) and c0["depth"]["min"] == pytest.approx(1.0) and c0["depth"]["max"] == pytest.approx(1.4)
    assert c1["depth"]["p50"] == pytest.approx(2.2)
    # all cameras: 1.0 .. 2.4 m; the 1 % / 99 % points are the extremes
    assert s["depth"]["p1"] == pytest.approx(1.0) and s["depth"]["p99"] == pytest.approx(2.4)
    assert s["depth"]["p50"] == pytest.approx((1.4 + 2.0) / 2, abs=1e-6)
    assert s["ground_truth"] == {"poses": None, "masks": False, "scene_mesh": False, "dynamic_meshes": 0}


def test_summary_sees_ground_truth(tmp_path):
    root = make_rig(tmp_path / "r", extrinsics=(True, True))
    save_poses(root / "gt", np.tile(np.eye(4), (T, 2, 1, 1)), ["c0", "c1"])
    (root / "gt/masks/c1").mkdir(parents=True)
    cv2.imwrite(str(root / "gt/masks/c1/000000.png"), np.zeros((H, W), np.uint8))
    (root / "gt/scene.ply").write_text("ply\n")
    (root / "gt/dynamic").mkdir()
    for t in (0, 1, 2):
        (root / f"gt/dynamic/{t:06d}.ply").write_text("ply\n")
    s = summarize_rig(root)
    assert s["extrinsics"] == "all"
    gt = s["ground_truth"]
    assert gt["poses"] == {"frames": T, "cameras": ["c0", "c1"], "matches_rig": True}
    assert gt["masks"] and gt["mask_cameras"] == ["c1"] and gt["scene_mesh"] and gt["dynamic_meshes"] == 3
    save_poses(root / "gt", np.tile(np.eye(4), (3, 2, 1, 1)), ["c0", "c1"])  # 3 frames of poses for 5 frames
    assert summarize_rig(root)["ground_truth"]["poses"]["matches_rig"] is False


def test_cli_json_and_text(tmp_path):
    root = make_rig(tmp_path / "r", extrinsics=(False, False))
    res = CliRunner().invoke(cli, ["info", str(root), "--json", "--sample-frames", "5"])
    assert res.exit_code == 0, res.output
    s = json.loads(res.output)
    assert s["sampled_frames"] == [0, 1, 2, 3, 4] and s["extrinsics"] == "none"
    assert s["cameras"][1]["depth"]["p50"] == pytest.approx(2.2)
    res = CliRunner().invoke(cli, ["info", str(root)])
    assert res.exit_code == 0
    text = res.output
    assert "5 at 5 fps = 1.00 s" in text and "NOT registered" in text and "extrinsics none in rig.yaml" in text
    assert "c1       20x10  fx 30.0 fy 31.0 cx 9.5 cy 4.5" in text and "valid 50%" in text and "no poses" in text


def test_check_decodes_every_frame(tmp_path):
    from spark_cli.errors import SparkError

    root = make_rig(tmp_path / "r")
    bad = root / "c1/depth/000001.png"  # not among the sampled frames 0, 2, 4
    bad.write_bytes(bad.read_bytes()[:-20])
    assert CliRunner().invoke(cli, ["info", str(root)]).exit_code == 0
    res = CliRunner().invoke(cli, ["info", str(root), "--check"])
    assert isinstance(res.exception, SparkError) and res.exception.path == str(bad) and "truncated" in res.exception.message
