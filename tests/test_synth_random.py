"""spark synth --scene random: determinism, variety over seeds, forced choices, camera checks, texture, walkers."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from spark_cli.cli import main
from spark_cli.config import SynthConfig
from spark_cli.errors import SparkError
from spark_cli.geometry import se3
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader
from spark_cli.synth import generate
from spark_cli.synth import random_scene as R
from spark_cli.synth.textures import PLAIN


def _cfg(**kw) -> SynthConfig:
    base = dict(scene="random", frames=1, width=160, height=120, noise="none", seed=0)
    base.update(kw)
    return SynthConfig(**base)


def _decoded_digest(root: Path) -> str:
    """Hash of every decoded image and the gt poses (independent of PNG encoder details)."""
    h = hashlib.sha1()
    for p in sorted(root.rglob("*.png")):
        h.update(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).tobytes())
    h.update(np.load(root / "gt" / "poses.npz")["T_world_cam"].tobytes())
    return h.hexdigest()[:16]


# Computed on main before the random scene existed (3 cams, 3 frames, 96x72, seed 5, fps 10, kinect noise):
# refactoring the builders for the random scene must leave the existing scenes' images and poses unchanged.
MAIN_DIGESTS = {"structured": "d0ffefbf42fe1244", "complex": "99ac0f435563181a", "dynamic": "1f36732576a117ad"}


@pytest.mark.parametrize("scene", sorted(MAIN_DIGESTS))
def test_existing_scenes_unchanged(tmp_path, scene):
    out = generate(tmp_path / scene, SynthConfig(scene=scene, cams=3, frames=3, width=96, height=72, seed=5, fps=10.0), progress=False)
    assert _decoded_digest(out) == MAIN_DIGESTS[scene]


def test_same_seed_same_output_other_seed_differs(tmp_path):
    cfg = _cfg(seed=3, random_cams=4, frames=2, random_people="walking", noise="kinect")
    a = _decoded_digest(generate(tmp_path / "a", cfg, progress=False))
    R._build.cache_clear()  # the second run must draw again, not reuse the cached scene
    b = _decoded_digest(generate(tmp_path / "b", cfg, progress=False))
    assert a == b
    assert json.loads((tmp_path / "a/gt/scene.json").read_text()) == json.loads((tmp_path / "b/gt/scene.json").read_text())
    c = _decoded_digest(generate(tmp_path / "c", _cfg(seed=4, random_cams=4, frames=2, random_people="walking", noise="kinect"), progress=False))
    assert c != a


def test_seeds_draw_a_family():
    """Over 16 seeds every choice takes several values, and rooms, cameras and layouts all differ."""
    scenes = [R.build(_cfg(seed=s)) for s in range(16)]
    p = [s.params for s in scenes]
    for key, least in (("shape", 3), ("layout", 4), ("texture", 3), ("symmetric", 2)):
        assert len({q[key] for q in p}) >= least, key
    assert len({len(q["people"]) for q in p}) >= 2
    assert len({q["cams"] for q in p}) >= 5 and all(4 <= q["cams"] <= 16 for q in p)
    assert len({tuple(q["room_m"]) for q in p}) == 16
    assert min(np.abs(a.poses[0] - b.poses[0]).max() for a, b in zip(scenes, scenes[1:])) > 0.01
    sym = [q for q in p if q["symmetric"]]
    assert sym and all(q["shape"] == "box" and not q["furniture"] for q in sym)
    assert any(q["furniture"] for q in p)


def test_forced_choices_and_camera_count(tmp_path):
    for layout in R.LAYOUTS:
        sc = R.build(_cfg(seed=7, random_layout=layout, random_shape="L", random_texture="plain", random_people="walking", random_cams=6))
        q = sc.params
        assert (q["layout"], q["shape"], q["texture"], q["cams"], len(sc.poses)) == (layout, "L", "plain", 6, 6)
        assert 1 <= len(q["people"]) <= 2 and q["block_m"] is not None
        assert all(w[4] >= PLAIN for w in sc.walkers)  # plain rooms: plain clothes
    assert R.build(_cfg(seed=7, random_people="none")).walkers == []
    assert R.build(_cfg(seed=7, random_symmetric="yes")).params["furniture"] == []
    # The CLI: --cams overrides the drawn count; --no-rig-poses leaves the extrinsics out of rig.yaml only.
    out = tmp_path / "cli"
    main(["synth", str(out), "--scene", "random", "--seed", "2", "--cams", "5", "--frames", "1", "--width", "64", "--height", "48",
          "--no-rig-poses", "--layout", "arc"])
    doc = yaml.safe_load((out / "rig.yaml").read_text())
    assert len(doc["cameras"]) == 5 and all("T_world_cam" not in c for c in doc["cameras"])
    assert GroundTruth(out).poses([c["id"] for c in doc["cameras"]]).shape == (1, 5, 4, 4)
    assert json.loads((out / "gt/scene.json").read_text())["layout"] == "arc"


def test_bad_choices_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(SparkError, match="random_symmetric"):
        R.build(_cfg(random_symmetric="yes", random_shape="L"))
    with pytest.raises(SystemExit) as e:
        main(["synth", str(tmp_path / "x"), "--scene", "random", "--layout", "spiral"])
    assert e.value.code == 2
    assert "random_layout" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("seed", range(6))
def test_every_camera_sees_the_room_and_overlaps_a_neighbour(tmp_path, seed):
    """Independently of the generator's own check: from the written depth and gt poses, every camera measures
    mostly valid depth, nothing within 0.4 m fills its view, and the overlap graph connects all cameras."""
    out = generate(tmp_path / "r", _cfg(seed=seed, width=96, height=72), progress=False)
    reader = RigReader(out)
    fr = reader[0]
    poses = GroundTruth(out).poses(reader.rig.ids)[0]
    depth = np.stack([np.asarray(d, dtype=np.float64) for d in fr.depth])
    assert ((depth > 0).mean(axis=(1, 2)) >= 0.45).all()
    assert (((depth > 0) & (depth < 0.4)).mean(axis=(1, 2)) < 0.02).all()
    ov = R.overlap_matrix(depth, poses, fr.K[0])
    both = np.minimum(ov, ov.T)
    np.fill_diagonal(both, 0)
    assert (both.max(1) >= 0.15).all(), both.max(1)
    reach, frontier = {0}, [0]
    while frontier:
        for j in np.flatnonzero(both[frontier.pop()] >= 0.15):
            if int(j) not in reach:
                reach.add(int(j))
                frontier.append(int(j))
    assert len(reach) == len(poses)


def test_the_camera_check_rejects_a_camera_facing_a_wall():
    sc = R.build(_cfg(seed=1))
    assert R._check_cameras(sc.static, sc.poses)[0] is None
    bad = sc.poses.copy()
    X = sc.params["room_m"][0] / 2
    bad[0] = se3.look_at(np.array([X - 0.3, 0.0, 1.5]), np.array([X + 1.0, 0.0, 1.5]))  # 30 cm from the x+ wall, facing it
    why = R._check_cameras(sc.static, bad)[0]
    assert why is not None and "camera 0" in why
    far = sc.poses.copy()
    far[1] = se3.make(np.eye(3), np.array([0.0, 0.0, -5.0]))  # under the floor, looking down: sees nothing
    assert "camera 1 " in R._check_cameras(sc.static, far)[0]


def _gradient_energy(img: np.ndarray, mask: np.ndarray) -> float:
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64)
    gx, gy = np.diff(g, axis=1)[:-1], np.diff(g, axis=0)[:, :-1]
    return float(np.mean((gx ** 2 + gy ** 2)[mask[:-1, :-1]]))


def test_plain_texture_is_plain(tmp_path):
    """Same room (forced choices leave the rest of the draw alone), plain vs textured: image gradient energy
    on the room's surfaces (depth edges excluded) is far lower, and SIFT finds far fewer keypoints."""
    energy, keypoints = {}, {}
    for tex in ("plain", "textured"):
        out = generate(tmp_path / tex, _cfg(seed=5, random_texture=tex, random_people="none", random_cams=4, width=320, height=240), progress=False)
        assert json.loads((out / "gt/scene.json").read_text())["texture"] == tex
        e, k = [], []
        for cam in sorted(p.name for p in out.glob("cam*")):
            img = cv2.imread(str(out / cam / "color" / "000000.png"))
            d = cv2.imread(str(out / cam / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED).astype(np.float64)
            smooth = (d > 0) & (cv2.dilate((np.abs(cv2.Laplacian(d, cv2.CV_64F)) > 60).astype(np.uint8), np.ones((5, 5))) == 0)
            e.append(_gradient_energy(img, smooth))
            k.append(len(cv2.SIFT_create().detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))))
        energy[tex], keypoints[tex] = np.mean(e), np.mean(k)
    assert energy["plain"] < 0.05 * energy["textured"], energy
    assert keypoints["plain"] < 0.5 * keypoints["textured"], keypoints


def test_walkers_move_only_where_the_masks_say(tmp_path):
    """Noise-free depth changes between frames exactly where a walker is (gt masks), and nowhere without walkers."""
    for people in ("walking", "none"):
        out = generate(tmp_path / people, _cfg(seed=2, frames=3, fps=5.0, random_people=people, random_cams=4, width=128, height=96), progress=False)
        n_walkers = len(json.loads((out / "gt/scene.json").read_text())["people"])
        gt, reader = GroundTruth(out), RigReader(out)
        moved_total = 0
        for k, cam in enumerate(reader.rig.ids):
            d0, d2 = (np.asarray(reader[t].depth[k], dtype=np.float64) for t in (0, 2))
            moved = np.abs(d2 - d0) > 1e-4
            masks = gt.mask(cam, 0) | gt.mask(cam, 2)
            assert not (moved & ~masks).any()
            moved_total += int(moved.sum())
        if people == "walking":
            assert n_walkers >= 1 and moved_total > 200
        else:
            assert n_walkers == 0 and moved_total == 0


def test_config_keys_are_checked(tmp_path):
    from spark_cli.config import load_config

    f = tmp_path / "c.yaml"
    for bad in ("random_texture: wood", "random_cams: 100", "random_people: 3", "rig_poses: maybe"):
        f.write_text(f"synth:\n  {bad}\n")
        with pytest.raises(SparkError, match="c.yaml"):
            load_config(f)
    f.write_text("synth:\n  scene: random\n  random_layout: corners\n  rig_poses: false\n")
    cfg = load_config(f).synth
    assert (cfg.scene, cfg.random_layout, cfg.rig_poses) == ("random", "corners", False)
