"""spark synth: determinism, rig/gt layout, exact geometry, perturb/bump, dynamic objects, CLI errors."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import yaml

from spark_cli.cli import main
from spark_cli.config import SynthConfig
from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.rig.format import load_rig
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader
from spark_cli.synth import build_scene, generate, parse_bumps, parse_motion


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


def _small(**kw) -> SynthConfig:
    base = dict(scene="structured", cams=3, frames=2, width=160, height=120, noise="kinect", seed=0)
    base.update(kw)
    return SynthConfig(**base)


@pytest.fixture(scope="module")
def dyn_rig(tmp_path_factory) -> Path:
    """Noise-free dynamic rig with a perturbation and a bump: the geometry tests read it."""
    out = tmp_path_factory.mktemp("synth") / "dyn"
    cfg = _small(scene="dynamic", cams=4, frames=6, width=200, height=150, noise="none", perturb="5deg,10cm", bump="2@3:2deg,5cm")
    return generate(out, cfg, progress=False)


def _points(depth: np.ndarray, K: np.ndarray, T: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    return se3.apply(T, pc), v, u


def _points_at(depth: np.ndarray, K: np.ndarray, T: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    z = depth[v, u].astype(np.float64)
    return se3.apply(T, np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1))


def _distance(mesh_path: Path, pts: np.ndarray) -> np.ndarray:
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(mesh_path)))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


def test_same_seed_same_bytes_other_seed_other_scene(tmp_path):
    cfg = _small(scene="dynamic", perturb="3deg,2cm", bump="1@1:1deg,1cm")
    a = _digest(generate(tmp_path / "a", cfg, progress=False))
    b = _digest(generate(tmp_path / "b", cfg, progress=False))
    assert a == b and len(a) > 20
    c = _digest(generate(tmp_path / "c", _small(scene="dynamic", seed=1, perturb="3deg,2cm", bump="1@1:1deg,1cm"), progress=False))
    assert a["gt/scene.ply"] != c["gt/scene.ply"]
    assert a["cam00/depth/000000.png"] != c["cam00/depth/000000.png"]
    s0, _ = build_scene("complex", 0)
    s1, _ = build_scene("complex", 1)
    assert s0.vertices.shape != s1.vertices.shape or not np.allclose(s0.vertices, s1.vertices)


def test_layout_readable_and_complete(dyn_rig):
    reader = RigReader(dyn_rig)
    assert len(reader) == 6 and reader.rig.ids == ["cam00", "cam01", "cam02", "cam03"]
    f = reader[0]
    assert f.color[0].shape == (150, 200, 3) and f.depth[0].dtype == np.float32
    K = f.K[0]
    assert K[0, 0] == pytest.approx(525 * 200 / 640) and K[0, 2] == pytest.approx(99.5) and K[1, 2] == pytest.approx(74.5)
    gt = GroundTruth(dyn_rig)
    assert gt.poses().shape == (6, 4, 4, 4) and gt.cam_ids == reader.rig.ids
    for t in range(6):
        assert gt.dynamic_mesh_path(t) is not None
        for cam in reader.rig.ids:
            assert gt.mask(cam, t).shape == (150, 200)
    assert gt.scene_mesh_path is not None


def test_static_scene_masks_all_zero(tmp_path):
    root = generate(tmp_path / "s", _small(), progress=False)
    gt = GroundTruth(root)
    assert all(not gt.mask(c, t).any() for c in ("cam00", "cam01", "cam02") for t in (0, 1))
    assert not (root / "gt" / "dynamic").exists()


def test_depth_lies_on_gt_mesh(dyn_rig):
    """Noise-free depth, back-projected with the gt poses, is on the gt meshes within 1 mm (PNG rounding: 0.5 mm)."""
    reader, gt = RigReader(dyn_rig), GroundTruth(dyn_rig)
    poses = gt.poses()
    for t in (0, 4):
        f = reader[t]
        dyn_pts = []
        for i, cam in enumerate(reader.rig.ids):
            pts, v, u = _points(f.depth[i], f.K[i], poses[t, i])
            mask = gt.mask(cam, t)[v, u]
            d = _distance(gt.scene_mesh_path, pts[~mask])
            assert len(d) > 5000 and d.max() < 1e-3
            dyn_pts.append(pts[mask])
        dyn_pts = np.concatenate(dyn_pts)
        assert len(dyn_pts) > 200
        assert np.percentile(_distance(gt.dynamic_mesh_path(t), dyn_pts), 99) < 1e-3


def test_two_cameras_agree_on_shared_surface(dyn_rig):
    """Camera 0's points lie on camera 1's surface: distance to the plane through camera 1's back-projected pixel
    neighbours (both depths are PNG-rounded to 1 mm, so a few tenths of a mm are expected)."""
    reader, gt = RigReader(dyn_rig), GroundTruth(dyn_rig)
    f, P = reader[0], gt.poses()[0]
    K = f.K[1]
    pts, _, _ = _points(f.depth[0], f.K[0], P[0])
    pc = se3.apply(se3.inverse(P[1]), pts)
    front = pc[:, 2] > 0.1
    pc = pc[front]
    x, y = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    d = f.depth[1]
    H, W = d.shape
    ok = (x >= 0) & (y >= 0) & (x < W - 1) & (y < H - 1)
    pc, x0, y0 = pc[ok], np.floor(x[ok]).astype(int), np.floor(y[ok]).astype(int)

    def lift(u, v):
        z = d[v, u].astype(np.float64)
        return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)

    a, b, c, e = lift(x0, y0), lift(x0 + 1, y0), lift(x0, y0 + 1), lift(x0 + 1, y0 + 1)
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    # Camera 0's own surface normal at the point (world frame), to reject pixels where camera 1 sees an occluder.
    d0 = f.depth[0]
    vv, uu = np.nonzero(d0 > 0)
    sel = (uu < W - 1) & (vv < H - 1)
    n0 = np.zeros_like(pts)
    q0 = [_points_at(d0, f.K[0], P[0], uu[sel] + du, vv[sel] + dv) for du, dv in ((0, 0), (1, 0), (0, 1))]
    n0[sel] = np.cross(q0[1] - q0[0], q0[2] - q0[0])
    n0 /= np.linalg.norm(n0, axis=1, keepdims=True) + 1e-12
    n0 = (n0 @ P[1][:3, :3])[front][ok]  # into camera 1's frame
    # Seen by both cameras on one plane: the 4 neighbours are valid, compact (one surface), coplanar, facing the
    # camera (1 mm rounding tilts grazing planes), and both cameras see the same surface orientation there.
    valid = (a[:, 2] > 0) & (b[:, 2] > 0) & (c[:, 2] > 0) & (e[:, 2] > 0)
    compact = np.maximum.reduce([np.linalg.norm(q - a, axis=1) for q in (b, c, e)]) < 0.03
    planar = np.abs(((e - a) * n).sum(1)) < 1e-3
    facing = np.abs((n * a).sum(1)) / np.linalg.norm(a, axis=1) > 0.3
    same = (np.abs((n * n0).sum(1)) > 0.98) & (np.abs(a[:, 2] - pc[:, 2]) < 0.02)
    keep = valid & compact & planar & facing & same
    dist = np.abs(((pc - a) * n).sum(1))[keep]
    assert keep.sum() > 1000
    assert np.median(dist) < 0.3e-3 and np.percentile(dist, 99) < 1e-3


def test_perturb_and_bump_are_exact(dyn_rig):
    rig, gt = load_rig(dyn_rig), GroundTruth(dyn_rig)
    poses = gt.poses()
    for i, cam in enumerate(rig.cameras):
        rot, trans = se3.pose_error(cam.T_world_cam, poses[0, i])
        assert rot == pytest.approx(5.0, abs=1e-4) and trans == pytest.approx(0.10, abs=1e-6)
    rot, trans = se3.pose_error(poses[3, 2], poses[2, 2])
    assert rot == pytest.approx(2.0, abs=1e-6) and trans == pytest.approx(0.05, abs=1e-9)
    assert np.array_equal(poses[3:, 2], np.repeat(poses[3:4, 2], 3, axis=0))  # stays moved
    assert np.array_equal(poses[:3, 2], np.repeat(poses[:1, 2], 3, axis=0))
    others = [0, 1, 3]
    assert np.array_equal(poses[:, others], np.repeat(poses[:1, others], 6, axis=0))


def test_rig_yaml_exact_without_perturb(tmp_path):
    root = generate(tmp_path / "x", _small(frames=3, bump="0@2:1deg,1cm"), progress=False)
    gt = GroundTruth(root).poses()
    rig = load_rig(root)
    assert all(np.allclose(c.T_world_cam, gt[0, i], atol=1e-12) for i, c in enumerate(rig.cameras))
    assert not np.allclose(gt[2, 0], gt[0, 0])


def test_dynamic_objects_move_and_are_masked(dyn_rig):
    gt = GroundTruth(dyn_rig)
    a = o3d.io.read_triangle_mesh(str(gt.dynamic_mesh_path(0)))
    b = o3d.io.read_triangle_mesh(str(gt.dynamic_mesh_path(5)))
    va, vb = np.asarray(a.vertices), np.asarray(b.vertices)
    assert va.shape == vb.shape
    move = np.linalg.norm(va - vb, axis=1)
    assert move.max() > 0.05  # the person walks 0.6 m/s * 5/30 s = 10 cm
    # The person's torso centre projects into a masked pixel (the person walks along y ~ -0.95 m, the other
    # dynamic objects are at y > 0.5).
    masks = [gt.mask(c, 0) for c in gt.cam_ids]
    assert sum(m.sum() for m in masks) > 500
    rig, P = load_rig(dyn_rig), gt.poses()[0]
    person = va[(va[:, 2] > 1.05) & (va[:, 2] < 1.3) & (va[:, 1] < -0.4)]
    torso = (person.min(0) + person.max(0)) / 2
    hits = 0
    for i, cam in enumerate(rig.cameras):
        p = se3.apply(se3.inverse(P[i]), torso[None])[0]
        u, v = cam.intrinsics.fx * p[0] / p[2] + cam.intrinsics.cx, cam.intrinsics.fy * p[1] / p[2] + cam.intrinsics.cy
        if p[2] > 0 and 0 <= u < cam.width and 0 <= v < cam.height:
            hits += int(masks[i][int(round(v)), int(round(u))])
    assert hits >= 1


def test_parse_motion_and_bumps():
    assert parse_motion("5deg,10cm", "--perturb") == pytest.approx((5.0, 0.10))
    assert parse_motion("20mm,0.1rad", "--perturb") == pytest.approx((np.degrees(0.1), 0.02))
    for bad in ("5cm", "5deg", "5deg,10", "x,y", "5deg,10cm,1m", "5cm,10cm"):
        with pytest.raises(SparkError):
            parse_motion(bad, "--perturb")
    b = parse_bumps("3@40:2deg,5cm;1@10:1deg,1m", cams=4, frames=50)
    assert [(x.cam, x.frame) for x in b] == [(1, 10), (3, 40)] and b[1].trans_m == pytest.approx(0.05)
    for bad in ("x@y", "4@10:1deg,1cm", "1@50:1deg,1cm", "1@0:1deg,1cm", "1@10"):
        with pytest.raises(SparkError):
            parse_bumps(bad, cams=4, frames=50)


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--perturb", "5cm"], "--perturb"),
        (["--bump", "x@y"], "--bump"),
        (["--scene", "forest"], "--scene"),
        (["--noise", "lidar"], "--noise"),
    ],
)
def test_cli_bad_values_exit_2_one_line(tmp_path, capsys, args, needle):
    with pytest.raises(SystemExit) as e:
        main(["synth", str(tmp_path / "out"), "--cams", "2", "--frames", "2", "--width", "64", "--height", "48", *args])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("spark: error: ") and needle in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_cli_writes_rig_and_refuses_overwrite(tmp_path, capsys):
    out = tmp_path / "r"
    argv = ["synth", str(out), "--cams", "2", "--frames", "2", "--width", "64", "--height", "48", "--noise", "none", "--bump", "1@1:1deg,2cm", "--seed", "3"]
    main(argv)
    doc = yaml.safe_load((out / "rig.yaml").read_text())
    assert [c["id"] for c in doc["cameras"]] == ["cam00", "cam01"] and doc["depth_scale"] == 1000.0
    rot, trans = se3.pose_error(GroundTruth(out).poses()[1, 1], GroundTruth(out).poses()[0, 1])
    assert rot == pytest.approx(1.0) and trans == pytest.approx(0.02)
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and "--overwrite" in capsys.readouterr().err
    main(argv + ["--overwrite"])
    assert cv2.imread(str(out / "cam01" / "depth" / "000001.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16


def test_config_file_with_several_bumps(tmp_path):
    cfg_file = tmp_path / "synth.yaml"
    cfg_file.write_text("synth:\n  cams: 3\n  frames: 3\n  width: 64\n  height: 48\n  noise: none\n  bump: '1@1:1deg,1cm; 0@2:2deg,3cm'\n")
    out = tmp_path / "r"
    main(["synth", str(out), "--config", str(cfg_file)])
    P = GroundTruth(out).poses()
    assert P.shape == (3, 3, 4, 4)
    assert se3.pose_error(P[1, 1], P[0, 1])[0] == pytest.approx(1.0) and se3.pose_error(P[2, 0], P[1, 0])[1] == pytest.approx(0.03)
    assert np.array_equal(P[:, 2], np.repeat(P[:1, 2], 3, axis=0))
