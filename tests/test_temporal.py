"""The temporal stage in front of fusion (issue 16): a static noisy plane stops boiling, a moved box leaves no
ghost and uncovers the wall at once, a bumped camera (synth --bump, GMAC's `moved` event) is reset, and
`--stateless` is today's per-frame fusion byte for byte; chunked and resumed runs equal an uninterrupted one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from spark_cli.config import SparkConfig, SynthConfig, TemporalConfig
from spark_cli.fusion.fuseflow import FuseFlow
from spark_cli.fusion.temporal import FrameTemporal, TemporalStage
from spark_cli.io.extrinsics import Extrinsics, save_extrinsics
from spark_cli.io.ply import read_cloud
from spark_cli.metrics.lag import moving_lag
from spark_cli.metrics.temporal import temporal_stability
from spark_cli.pipeline import FusePipeline, FuseSpec, fuse_chunk
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import Frame, RigReader
from spark_cli.synth.noise import apply_noise
from tests.fusion_synth import camera, gt_distance, plane_depth, two_cameras_on_wall

SEEDS = (1, 2, 3)


def fuse_series(depths_per_frame, cams, poses, temporal: bool, cfg=None):
    """Fused clouds of a list of per-frame depth lists, with or without the temporal stage."""
    cfg = cfg or SparkConfig()
    ff = FuseFlow(cfg.fuse, cams, "cpu")
    stage = FrameTemporal(cfg.temporal, cfg.fuse) if temporal else None
    out = []
    for t, depths in enumerate(depths_per_frame):
        f = Frame(t, t / 30.0, cams, [np.full(d.shape + (3,), 128, np.uint8) for d in depths], [np.asarray(d, np.float32) for d in depths])
        out.append(ff.fuse_frame(stage(f, poses) if stage else f, poses))
    return out


def noisy(depth, seed: int, K):
    return apply_noise(depth, "kinect", torch.Generator().manual_seed(seed), K=K)


# ---- the estimator ---------------------------------------------------------------------------------------
def test_estimator_hand_derived():
    """The first reading is taken as is, the second (+-1 sigma in a checkerboard: no patch moves) averaged with
    the Kalman gain s0^2 / (s0^2 + s1^2) of the two readings' sensor variances; a whole patch 2 sigma off is
    motion (reset to the reading), so is a reading 10 sigma off; a missing reading gives 0 and keeps the state."""
    cfg = SparkConfig()
    st = TemporalStage(cfg.temporal, cfg.fuse)
    z = np.full((8, 8), 2.0, np.float32)
    s = lambda x: cfg.fuse.noise_a + cfg.fuse.noise_b * (x - cfg.fuse.noise_z0) ** 2  # noqa: E731
    sig = s(2.0)
    sign = np.where(np.add.outer(np.arange(8), np.arange(8)) % 2 == 0, 1.0, -1.0)
    z1 = 2.0 + sign * sig
    expect = 2.0 + sign * sig * sig**2 / (sig**2 + s(z1) ** 2)
    assert np.array_equal(st.step(0, [z])[0], z)
    np.testing.assert_allclose(st.step(1, [z1.astype(np.float32)])[0], expect, rtol=0, atol=1e-6)
    shifted = np.full((8, 8), 2.0 + 2 * sig, np.float32)
    assert np.array_equal(st.step(2, [shifted])[0], shifted)
    z = shifted
    far = z + np.float32(10 * sig)
    assert np.array_equal(st.step(3, [far])[0], far)
    hole = far.copy()
    hole[3, 3] = 0.0
    out = st.step(4, [hole])[0]
    assert out[3, 3] == 0.0 and abs(out[0, 0] - far[0, 0]) < 1e-6
    with pytest.raises(RuntimeError, match="consecutive"):
        st.step(6, [z])


def reference_stage(frames, cfg, resets):
    """The stage as docs/fusion.md states it, one estimator at a time, float64, per camera: a 4 x 4 block's mean
    innovation over its consistent pixels n, reset beyond k_motion / sqrt(n); two estimators emptied in turn
    every `restart` positions, the older one's output."""
    tc, fc = cfg.temporal, cfg.fuse
    b, h = tc.motion_block, tc.restart
    out, state = [], None
    for p, (zs, reset) in enumerate(zip(frames, resets)):
        if state is None:
            state = [[[np.zeros_like(z, np.float64) for _ in range(2)] for z in zs] for _ in range(2)]
        if p % h == 0:
            state[(p // h) % 2] = [[np.zeros_like(z, np.float64) for _ in range(2)] for z in zs]
        use = 0 if p < h else (p // h - 1) % 2
        res = []
        for k, z0 in enumerate(zs):
            H, W = -(-z0.shape[0] // b) * b, -(-z0.shape[1] // b) * b
            z = np.zeros((H, W))
            z[: z0.shape[0], : z0.shape[1]] = z0
            for e in range(2):
                m, v = state[e][k]
                if m.shape != z.shape:
                    m, v = np.zeros_like(z), np.zeros_like(z)
                if k in reset:
                    v = np.zeros_like(v)
                valid = z > 0
                r = (fc.noise_a + fc.noise_b * (z - fc.noise_z0) ** 2) ** 2
                u = (z - m) / np.sqrt(r + v + 1e-12)
                ok = valid & (v > 0) & (np.abs(u) <= tc.k_sigma)
                blocks = lambda x: x.reshape(H // b, b, W // b, b).sum((1, 3))  # noqa: E731
                s, n = blocks(u * ok), blocks(ok.astype(np.float64))
                still = np.abs(s) / np.maximum(n, 1) * np.sqrt(n) <= tc.k_motion
                ok &= np.kron(still, np.ones((b, b), bool))
                g = np.maximum(v / (v + r), 1 / tc.max_history)
                m2 = np.where(ok, m + g * (z - m), np.where(valid, z, m))
                v2 = np.where(ok, (1 - g) ** 2 * v + g * g * r, np.where(valid, r, np.minimum(v * 1.25, 1.0)))
                state[e][k] = [m2, v2]
                if e == use:
                    res.append(np.where(valid, m2, 0.0)[: z0.shape[0], : z0.shape[1]])
        out.append(res)
    return out


@pytest.mark.parametrize("seed", SEEDS)
def test_both_estimators_in_one_pass_are_the_reference(seed):
    """TemporalStage runs both estimators of all cameras in two passes (block sums, then the update in place);
    its output is the one-estimator-at-a-time reference's over 40 frames (two restarts), cameras of two sizes (one
    not in whole blocks), holes, a patch that drifts slowly (the block test), jumps and a camera reset."""
    cfg = SparkConfig()
    cfg.temporal.restart = 16
    rng = np.random.default_rng(seed)
    shapes = [(24, 32), (18, 30)]
    base = [2.0 + 0.3 * rng.random(s) for s in shapes]
    frames, resets = [], []
    for t in range(40):
        zs = []
        for k, s in enumerate(shapes):
            sig = cfg.fuse.noise_a + cfg.fuse.noise_b * (base[k] - cfg.fuse.noise_z0) ** 2
            z = base[k] + sig * rng.standard_normal(s)
            z[4:12, 8:16] += 0.4 * sig[4:12, 8:16] * t  # slow drift: < 1 sigma a frame, seen by whole blocks
            z[rng.random(s) < 0.05] = 0.0  # holes
            jump = rng.random(s) < 0.02
            z[jump] += 0.3
            zs.append(z.astype(np.float32))
        frames.append(zs)
        resets.append({1} if t == 25 else set())
    ref = reference_stage(frames, cfg, resets)
    st = TemporalStage(cfg.temporal, cfg.fuse)
    close = total = 0
    for p, (zs, reset) in enumerate(zip(frames, resets)):
        got = st.step(p, zs, sorted(reset))
        for a, e in zip(got, ref[p]):
            assert a.shape == e.shape and np.array_equal(a == 0, e == 0)
            close += int((np.abs(a - e) <= 1e-5).sum())
            total += a.size
    assert close >= 0.999 * total, (close, total)  # float32 vs float64: a block exactly at the threshold may flip


def test_by_columns_repeats_each_entry():
    from spark_cli.fusion.temporal import by_columns

    s = torch.from_numpy(np.random.default_rng(0).random((2, 3, 5)) > 0.5)
    for b in (1, 2, 3, 4, 8):
        assert torch.equal(by_columns(s, b), torch.from_numpy(np.repeat(s.numpy(), b, axis=-1))), b


def test_reset_camera_returns_the_raw_reading():
    cfg = SparkConfig()
    cams = [camera("a"), camera("b")]
    poses = two_cameras_on_wall(30, 2.5)
    ft = FrameTemporal(cfg.temporal, cfg.fuse)
    depth = [plane_depth(poses[k], np.array([1.0, 0, 0]), 0.0, cams[k].intrinsics.K) for k in range(2)]
    for t in range(5):
        d = [noisy(depth[k], 10 * t + k, cams[k].intrinsics.K) for k in range(2)]
        out = ft(Frame(t, 0.0, cams, [None, None], d), poses, moved=["b"] if t == 4 else [])
    assert not np.array_equal(out.depth[0], d[0]) and np.array_equal(out.depth[1], d[1])


# ---- static plane ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", SEEDS)
def test_static_plane_stops_boiling(seed):
    """20 frames of a noisy wall 2.5 m away: E_temp falls >= 4x against stateless fusion, the median distance
    to the plane >= 1.5x."""
    cams = [camera("a"), camera("b")]
    poses = two_cameras_on_wall(30, 2.5)
    exact = [plane_depth(poses[k], np.array([1.0, 0, 0]), 0.0, cams[k].intrinsics.K) for k in range(2)]
    frames = [[noisy(exact[k], seed * 1000 + 10 * t + k, cams[k].intrinsics.K) for k in range(2)] for t in range(20)]
    res = {}
    for temporal in (False, True):
        clouds = fuse_series(frames, cams, poses, temporal)
        et = [temporal_stability(a.points, b.points, 0.02, 20000, t).mse_m2 for t, (a, b) in enumerate(zip(clouds, clouds[1:]))]
        err = [np.median(np.abs(c.points[:, 0])) for c in clouds]
        res[temporal] = (np.mean(et), np.mean(err))
    (et0, e0), (et1, e1) = res[False], res[True]
    assert et0 / et1 >= 4.0, (et0, et1)
    assert e0 / e1 >= 1.5, (e0, e1)


# ---- a box that moves --------------------------------------------------------------------------------------
PANEL_X, OLD_Y, NEW_Y, PZ = 0.3, (-0.8, -0.2), (0.2, 0.8), (0.7, 1.3)


def panel_scene(T, K, y_range):
    """Exact depth of the wall x = 0 with a square panel (the box's face towards the cameras) at x = PANEL_X."""
    wall = plane_depth(T, np.array([1.0, 0, 0]), 0.0, K)
    panel = plane_depth(T, np.array([1.0, 0, 0]), PANEL_X, K)
    h, w = wall.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    P = (rays * panel[..., None]) @ T[:3, :3].T + T[:3, 3]
    inside = (panel > 0) & (P[..., 1] > y_range[0]) & (P[..., 1] < y_range[1]) & (P[..., 2] > PZ[0]) & (P[..., 2] < PZ[1])
    return np.where(inside, panel, wall).astype(np.float32)


def in_box(pts, x, y_range, tol):
    m = 0.1  # inside the face, away from its edges (and the wall behind it, hidden from both cameras)
    return (np.abs(pts[:, 0] - x) < tol) & (pts[:, 1] > y_range[0] + m) & (pts[:, 1] < y_range[1] - m) & (pts[:, 2] > PZ[0] + m) & (pts[:, 2] < PZ[1] - m)


@pytest.mark.parametrize("seed", SEEDS)
def test_moved_box_no_ghost_and_wall_back(seed):
    """The box moves between frames 5 and 6: at frame 6 its points are at the new position and none at the old
    one; the wall behind the old position is back by frame 7 (as many points as stateless fusion has there;
    at frame 6 most of them: its newly seen pixels are single readings beside filtered ones)."""
    cams = [camera("a"), camera("b")]
    poses = two_cameras_on_wall(30, 3.0)
    frames = []
    for t in range(9):
        y = OLD_Y if t <= 5 else NEW_Y
        frames.append([noisy(panel_scene(poses[k], cams[k].intrinsics.K, y), seed * 1000 + 10 * t + k, cams[k].intrinsics.K) for k in range(2)])
    plain = fuse_series(frames, cams, poses, False)
    filt = fuse_series(frames, cams, poses, True)
    for t in (6, 7, 8):
        p, q = filt[t].points, plain[t].points
        assert in_box(p, PANEL_X, OLD_Y, 0.1).sum() == 0 == in_box(q, PANEL_X, OLD_Y, 0.1).sum()  # no ghost of the box at its old place
        new_p, new_q = in_box(p, PANEL_X, NEW_Y, 0.03), in_box(q, PANEL_X, NEW_Y, 0.03)
        assert new_q.sum() > 200 and new_p.sum() >= 0.95 * new_q.sum()
        assert np.median(np.abs(p[new_p, 0] - PANEL_X)) <= 1.1 * np.median(np.abs(q[new_q, 0] - PANEL_X))
        wall_p, wall_q = in_box(p, 0.0, OLD_Y, 0.03).sum(), in_box(q, 0.0, OLD_Y, 0.03).sum()
        assert wall_q > 100 and wall_p >= (0.8 if t == 6 else 0.95) * wall_q, (t, wall_p, wall_q)  # back by frame 7
    hidden = in_box(plain[5].points, 0.0, OLD_Y, 0.03).sum()  # before the move most of that wall was hidden: the check can fail
    assert hidden < 0.2 * in_box(plain[7].points, 0.0, OLD_Y, 0.03).sum()


# ---- a bumped camera ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bumped(tmp_path_factory):
    from spark_cli.synth import generate

    root = tmp_path_factory.mktemp("bump") / "rig"
    return generate(root, SynthConfig(scene="structured", cams=3, frames=6, width=160, height=120, noise="kinect", seed=5, bump="1@3:3deg,5cm"), progress=False)


def gmac_extrinsics(root, path, events: bool):
    """A per-frame extrinsics series as `spark calibrate --online` writes it (here: the gt poses), with GMAC's
    `moved` event for the bumped camera."""
    gt = GroundTruth(root)
    ids = gt.cam_ids
    series = gt.poses(ids)
    report = {"events": [{"frame": 3, "camera": ids[1], "event": "moved"}]} if events else {}
    save_extrinsics(Extrinsics(ids, series[-1], list(range(len(series))), series, report), path)
    return path


def test_bumped_camera_no_smeared_layer(bumped, tmp_path):
    """Camera 1 moves at frame 3 and GMAC reports it: the stage resets it there (its depth goes into fusion
    unfiltered), and the fused frames 3..5 lie on the gt surface as well as stateless fusion's do (no layer of
    points averaged over the two poses). Without the report and with pose jumps ignored, the camera's depth at
    frame 3 is averaged with the old pose's (the reset is what removes it)."""
    ex = gmac_extrinsics(bumped, tmp_path / "ex.json", events=True)
    cfg = SparkConfig()
    cfg.temporal.reset_rot_deg, cfg.temporal.reset_t = 180.0, 10.0  # only the event resets
    pipe = FusePipeline(bumped, cfg, extrinsics_path=ex)
    stale = dataclasses.replace(cfg, temporal=dataclasses.replace(cfg.temporal))
    blind = FusePipeline(bumped, stale, extrinsics_path=gmac_extrinsics(bumped, tmp_path / "ex0.json", events=False))
    plain = FusePipeline(bumped, dataclasses.replace(cfg, temporal=TemporalConfig(stateless=True)), extrinsics_path=ex)
    reader = RigReader(bumped)
    for p in range(6):
        raw = reader[p]
        f, g = pipe.denoise(p, raw), blind.denoise(p, reader[p])
        if p == 3:
            assert np.array_equal(f.depth[1], raw.depth[1]) and not np.array_equal(g.depth[1], raw.depth[1])
        if p >= 3:
            dist = gt_distance(bumped, p)
            a, _ = pipe.fuse_one(f)
            b, _ = plain.fuse_one(reader[p])
            out_a, out_b = np.mean(dist(a.points) > 0.02), np.mean(dist(b.points) > 0.02)
            assert out_a <= out_b + 0.002, (p, out_a, out_b)
            assert np.median(dist(a.points)) <= np.median(dist(b.points)) * 1.05


def test_pose_jump_in_a_series_resets_the_camera(bumped, tmp_path):
    """Without GMAC's event, the pose jump in the per-frame series (3 deg, 5 cm) resets the camera too."""
    pipe = FusePipeline(bumped, SparkConfig(), extrinsics_path=gmac_extrinsics(bumped, tmp_path / "ex.json", events=False))
    assert pipe.resets(3) == [1] and pipe.resets(2) == [] and pipe.resets(4) == []


# ---- exactness: --stateless, chunks, --resume ----------------------------------------------------------------
@pytest.fixture(scope="module")
def small_rig(tmp_path_factory):
    from spark_cli.synth import generate

    root = tmp_path_factory.mktemp("small") / "rig"
    return generate(root, SynthConfig(scene="dynamic", cams=3, frames=11, width=160, height=120, noise="kinect", seed=9), progress=False)


def short_cfg(stateless=False) -> SparkConfig:
    cfg = SparkConfig()
    cfg.temporal.stateless = stateless
    cfg.temporal.restart = 3  # restarts every 3 frames: chunk boundaries inside 11 frames need the warm-up
    cfg.fuse.compile = "off"
    return cfg


def test_stateless_flag_is_todays_output(small_rig, tmp_path):
    """`spark fuse --stateless` writes exactly what per-frame FuseFlow gives; the default (temporal) does not."""
    from spark_cli.cli import main

    main(["fuse", str(small_rig), "--out", str(tmp_path / "s"), "--stateless", "--no-compile", "--no-progress"])
    main(["fuse", str(small_rig), "--out", str(tmp_path / "t"), "--no-compile", "--no-progress", "--frames", "0:4"])
    reader = RigReader(small_rig)
    ff = FuseFlow(SparkConfig().fuse, reader.cameras, "cpu")
    poses = np.stack([c.T_world_cam for c in reader.cameras])
    for p in range(len(reader)):
        ref = ff.fuse_frame(reader[p], poses)
        got = read_cloud(tmp_path / "s" / f"frame_{p:06d}.ply")
        for x in ("points", "colors", "confidence", "views"):
            assert np.array_equal(getattr(got, x), getattr(ref, x)), (p, x)
        if p in (2, 3):
            assert not np.array_equal(read_cloud(tmp_path / "t" / f"frame_{p:06d}.ply").points, ref.points)


def test_chunks_and_resume_equal_an_uninterrupted_run(small_rig, tmp_path):
    """What a Ray worker runs (fuse_chunk) on chunks out of order, and a --resume after a partial run, write the
    bytes of an uninterrupted in-process run: the stage steps over the frames each output depends on."""
    cfg = short_cfg()
    full = tmp_path / "full"
    FusePipeline(small_rig, cfg, out_dir=full).run(progress=False)
    ref = {p.name: p.read_bytes() for p in full.glob("frame_*.ply")}
    assert len(ref) == 11
    out = tmp_path / "chunks"
    out.mkdir()
    spec = FuseSpec(str(small_rig), None, None, None, str(out), cfg, False)
    for chunk in ([7, 8, 9, 10], [0, 1, 2], [3, 4, 5, 6]):  # 7 first: a fresh stage warms up from position 3
        fuse_chunk(spec, chunk)
    assert {p.name: p.read_bytes() for p in out.glob("frame_*.ply")} == ref
    part = tmp_path / "part"
    FusePipeline(small_rig, cfg, frames=slice(0, 5), out_dir=part).run(progress=False)
    (part / "frame_000004.ply").unlink()
    FusePipeline(small_rig, cfg, out_dir=part).run(progress=False, resume=True)
    assert {p.name: p.read_bytes() for p in part.glob("frame_*.ply")} == ref


def test_eval_rows_and_lag(small_rig, tmp_path):
    """spark eval has a `spark` (temporal) and a `spark-stateless` row; the moving objects' median error of the
    temporal one is within 5 % of stateless (+0.1 mm) on this rig, its E_temp is lower."""
    from spark_cli.metrics.evaluate import evaluate

    cfg = short_cfg()
    cfg.eval.warmup = 0
    rep = evaluate([small_rig], cfg, tmp_path / "ev", methods="spark,spark-stateless", frames="0:6", progress=False)
    m = rep["rigs"][0]["methods"]
    a, b = m["spark"], m["spark-stateless"]
    assert a["lag_mm"] is not None and b["lag_mm"] is not None and len(a["per_frame"]["lag_mm"]) == 6
    assert a["lag_mm"] <= 1.05 * b["lag_mm"] + 0.1, (a["lag_mm"], b["lag_mm"])
    assert a["e_temp_mm2"] < b["e_temp_mm2"]


class _Surf:
    """A FrameSurface stand-in: the dynamic object is the plane y = c, the whole scene adds the floor z = 0."""

    def __init__(self, c):
        self.c = c

    def dynamic_distance(self, p):
        return np.abs(p[:, 1] - self.c)

    def distance(self, p):
        return np.minimum(self.dynamic_distance(p), np.abs(p[:, 2]))


def test_lag_metric_hand_derived():
    """Object at y = 0.1 now, y = 0 before. Points: 3 on the object now (errors 1, 2, 3 mm), 2 ghosts at the old
    place (100 mm off), one floor point beside it (on the floor: error 0), one static point far away."""
    pts = np.array([[0, 0.101, 1], [0, 0.102, 1], [0, 0.097, 1], [0, 0.0, 1], [0, 0.0, 2], [0, 0.12, 0.0], [0, 5.0, 1.0]])
    r = moving_lag(pts, _Surf(0.1), _Surf(0.0), 0.03)
    assert r.points == 6 and r.mm == pytest.approx(np.median([1, 2, 3, 100, 100, 0]))
    assert r.static_median_m == pytest.approx(1.0)
    assert moving_lag(pts, _Surf(0.1), None, 0.03).points == 4
