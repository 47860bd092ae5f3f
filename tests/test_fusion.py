"""FUSE-Flow end to end: accuracy against the gt surface, no duplicate layers, robustness to wrong extrinsics."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from fusion_synth import F, H, W, camera, frame_of, gt_distance, plane_depth, synth_rig, two_cameras_on_wall  # noqa: F401
from spark_cli.baselines import METHODS
from spark_cli.config import FuseConfig
from spark_cli.errors import SparkError
from spark_cli.fusion.fuseflow import KEY_Q, FuseFlow
from spark_cli.geometry import se3
from spark_cli.rig.format import CameraSpec, Intrinsics
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader
from spark_cli.synth.noise import apply_noise


def _frame_and_poses(root, i=0):
    reader = RigReader(root)
    frame = reader[i]
    return reader, frame, GroundTruth(root).poses(reader.rig.ids)[frame.index]


@pytest.fixture(scope="module")
def full_range(synth_rig):
    """Raw merge and SPARK (default config) of frame 0 at the sensor's full range, with gt distances."""
    reader, frame, poses = _frame_and_poses(synth_rig)
    dist = gt_distance(synth_rig, frame.index)
    raw = METHODS["raw"](frame, poses)
    fused = FuseFlow(FuseConfig(), reader.cameras, "cpu").fuse_frame(frame, poses)
    return raw, fused, dist(raw.points), dist(fused.points), (frame, poses, dist)


def _cut(frame, z):
    """The frame with every reading farther than z metres removed: the depth cut a raw-merge user would pick."""
    return replace(frame, depth=[np.where(d <= z, d, 0).astype(np.float32) for d in frame.depth])


def test_full_range_five_times_fewer_outliers_and_closer_to_gt(full_range):
    """Outlier RATES (SPARK emits fewer points than the raw merge: counts would flatter it): >= 5x below the raw
    merge's (measured 0.65 % vs 14.4 %) and below the raw merge cut at 3 m (1.28 %), while covering more of the
    accurate surface than that cut does."""
    raw, fused, dr, df, (frame, poses, dist) = full_range
    rate_raw, rate_fused = float((dr > 0.02).mean()), float((df > 0.02).mean())
    assert rate_raw >= 5 * rate_fused, (rate_raw, rate_fused)
    cut = METHODS["raw"](_cut(frame, 3.0), poses).points
    rate_cut = float((dist(cut) > 0.02).mean())
    assert rate_fused < rate_cut, (rate_fused, rate_cut)
    assert np.median(df) < np.median(dr), (np.median(df), np.median(dr))
    assert fused.confidence.min() > FuseConfig().tau and fused.confidence.max() <= 1.0
    assert (fused.views >= 2).mean() > 0.1  # overlapping views were associated
    # Not bought by emptiness: the accurate raw surface (< 1 cm off) keeps a fused point within 1 cm, at 2.5 m or
    # nearer almost all of it, at any range more of it than the 3 m cut keeps.
    acc = raw.points[dr < 0.01]
    near = METHODS["raw"](_cut(frame, 2.5), poses).points
    near = near[dist(near) < 0.01]

    def covered(cloud, pts):
        hit, _ = cKDTree(cloud).query(pts, distance_upper_bound=0.01)
        return float(np.isfinite(hit).mean())

    assert covered(fused.points, near) > 0.9, covered(fused.points, near)
    assert covered(fused.points, acc) > covered(cut, acc) + 0.1, (covered(fused.points, acc), covered(cut, acc))


def test_higher_confidence_means_lower_error(full_range):
    _, fused, _, df, _ = full_range
    hi = fused.confidence >= 0.8
    assert 0.05 < hi.mean() < 0.95
    assert df[hi].mean() < 0.5 * df[~hi].mean(), (df[hi].mean(), df[~hi].mean())  # measured 2.3 vs 6.6 mm


def test_overlap_region_holds_one_views_worth_of_points_and_is_more_accurate():
    poses = two_cameras_on_wall(30.0, 1.5)
    cams = [camera("a", poses[0]), camera("b", poses[1])]
    n, d = np.array([1.0, 0.0, 0.0]), 0.0  # the wall x = 0
    depths = [apply_noise(plane_depth(T, n, d, c.intrinsics.K), "kinect", 10 + i, flying=0.0) for i, (T, c) in enumerate(zip(poses, cams))]
    frame = frame_of(cams, depths)
    raw_a = METHODS["raw"](frame_of(cams[:1], depths[:1]), poses[:1]).points
    raw_b = METHODS["raw"](frame_of(cams[1:], depths[1:]), poses[1:]).points
    fused = FuseFlow(FuseConfig(), cams, "cpu").fuse_frame(frame, poses)

    def region(p):  # a patch of the wall that both cameras see
        return (np.abs(p[:, 1]) < 0.25) & (np.abs(p[:, 2] - 1.0) < 0.2)

    na, nb, nf = region(raw_a).sum(), region(raw_b).sum(), region(fused.points).sum()
    assert min(na, nb) > 500
    assert 0.8 * min(na, nb) <= nf <= 1.2 * max(na, nb), (na, nb, nf)
    inside = region(fused.points)
    assert (fused.views[inside] == 2).mean() > 0.9
    # Averaging two views lowers the depth noise: fused points lie closer to the wall than either camera's.
    err_f = np.median(np.abs(fused.points[inside, 0]))
    err_a = np.median(np.abs(raw_a[region(raw_a), 0]))
    err_b = np.median(np.abs(raw_b[region(raw_b), 0]))
    assert err_f < 0.85 * min(err_a, err_b), (err_f, err_a, err_b)


def test_wrong_extrinsics_run_and_find_fewer_agreeing_views(synth_rig):
    reader, frame, poses = _frame_and_poses(synth_rig)
    fuser = FuseFlow(FuseConfig(), reader.cameras, "cpu")
    good = fuser.fuse_frame(frame, poses)
    rng = np.random.default_rng(0)
    bad_poses = np.stack([se3.perturb(T, 5.0, 0.10, rng) for T in poses])
    bad = fuser.fuse_frame(frame, bad_poses)
    assert len(bad) > 0
    assert (bad.views >= 2).sum() < 0.5 * (good.views >= 2).sum()
    garbage = np.stack([se3.from_rotvec_t(rng.normal(size=6) * [3, 3, 3, 5, 5, 5]) for _ in poses])
    assert len(fuser.fuse_frame(frame, garbage)) > 0


def test_frames_are_fused_statelessly(synth_rig):
    reader, f0, p0 = _frame_and_poses(synth_rig, 0)
    _, f1, p1 = _frame_and_poses(synth_rig, 1)
    fuser = FuseFlow(FuseConfig(), reader.cameras, "cpu")
    first = fuser.fuse_frame(f0, p0)
    fuser.fuse_frame(f1, p1)
    again = fuser.fuse_frame(f0, p0)
    assert np.array_equal(first.points, again.points) and np.array_equal(first.views, again.views)


def test_colours_are_averaged_with_the_confidence_weights():
    """Noise-free wall, both cameras at 15 degrees (equal C): a shared point's colour is the mean of the two views'
    colours, a point only one camera sees keeps that camera's colour exactly."""
    poses = two_cameras_on_wall(30.0, 1.5)
    cams = [camera("a", poses[0]), camera("b", poses[1])]
    depths = [plane_depth(T, np.array([1.0, 0.0, 0.0]), 0.0, c.intrinsics.K) for T, c in zip(poses, cams)]
    colors = [np.full((H, W, 3), rgb, np.uint8) for rgb in ((200, 10, 0), (0, 30, 100))]
    fused = FuseFlow(FuseConfig(), cams, "cpu").fuse_frame(frame_of(cams, depths, colors), poses)
    two = fused.views == 2
    assert two.mean() > 0.3
    assert np.abs(fused.colors[two].astype(float) - [100, 20, 50]).max() <= 2
    one = fused.colors[~two]
    assert ((one == [200, 10, 0]).all(1) | (one == [0, 30, 100]).all(1)).all()


def test_auto_threads_leave_busy_cores_alone(monkeypatch):
    from spark_cli.fusion import fuseflow

    monkeypatch.setattr(fuseflow.os, "cpu_count", lambda: 8)
    monkeypatch.setattr(fuseflow.os, "getloadavg", lambda: (2.6, 0.0, 0.0))
    assert fuseflow.auto_threads() == 5 and fuseflow.auto_threads(reserve=1) == 4  # 8 cores - 3 busy (- 1)
    monkeypatch.setattr(fuseflow.os, "getloadavg", lambda: (10.0, 0.0, 0.0))
    assert fuseflow.auto_threads() == 1
    assert FuseFlow(FuseConfig(threads=3), [camera("a", np.eye(4))], "cpu").threads == 3


def test_tile_must_be_a_power_of_two():
    with pytest.raises(SparkError, match="power of two"):
        FuseFlow(FuseConfig(tile=12), [camera("a", np.eye(4))], "cpu")


def test_cameras_of_different_sizes_fuse_on_the_surface():
    """A frontal 160x120 camera and a 30-degree 80x60 one on a wall: points on the wall, the shared patch once (the
    frontal camera has the higher C there, so it owns it), both views agreeing there."""
    poses = np.stack([se3.look_at(np.array([1.5, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])), two_cameras_on_wall(60.0, 1.5)[1]])
    a = camera("a", poses[0])
    b = CameraSpec("b", W // 2, H // 2, Intrinsics(F / 2, F / 2, W / 4 - 0.5, H / 4 - 0.5), poses[1])
    n = np.array([1.0, 0.0, 0.0])
    depths = [plane_depth(poses[0], n, 0.0, a.intrinsics.K), plane_depth(poses[1], n, 0.0, b.intrinsics.K, (H // 2, W // 2))]
    fused = FuseFlow(FuseConfig(), [a, b], "cpu").fuse_frame(frame_of([a, b], depths), poses)
    # Exact depths; what is left is the nearest-pixel look-up in the coarse camera (2.3 cm pixels at a 30-degree
    # slant: up to 6.6 mm in its depth, weighted about one half), well below Kinect noise at 1.5 m.
    assert np.median(np.abs(fused.points[:, 0])) < 2e-3 and np.abs(fused.points[:, 0]).max() < 5e-3
    raw_a = METHODS["raw"](frame_of([a], depths[:1]), poses[:1]).points

    def region(p):
        return (np.abs(p[:, 1]) < 0.25) & (np.abs(p[:, 2] - 1.0) < 0.2)

    na, nf = region(raw_a).sum(), region(fused.points).sum()
    assert na > 500 and 0.8 * na <= nf <= 1.2 * na, (na, nf)
    assert (fused.views[region(fused.points)] == 2).mean() > 0.9


def test_single_camera_noise_free_step_keeps_both_sides():
    """A noise-free 2 m / 2.5 m step has no mixed pixel: every reading is kept (both sides of the edge, the image
    border too), each on its own surface."""
    poses = two_cameras_on_wall(0.0, 2.0)[:1]
    cams = [camera("a", poses[0])]
    d = plane_depth(poses[0], np.array([1.0, 0.0, 0.0]), 0.0, cams[0].intrinsics.K)
    d[:, 80:] += 0.5
    out = FuseFlow(FuseConfig(), cams, "cpu").fuse_frame(frame_of(cams, [d]), poses)
    assert len(out) == d.size and (out.views == 1).all()
    x = out.points[:, 0]  # the wall x = 0 and the far side x = -0.5 (the camera looks along -x)
    assert np.minimum(np.abs(x), np.abs(x + 0.5)).max() < 1e-4


def test_equal_confidence_views_emit_each_point_once_with_the_mean_colour():
    """Three cameras at one pose see the same noise-free wall: every pixel's views agree with the same confidence, so
    the ownership key ties everywhere and its camera tie-break must leave exactly one owner per pixel (one camera's
    worth of points, 3 views each). Colours red, green and blue with equal weights fuse to (85, 85, 85)."""
    T = two_cameras_on_wall(0.0, 2.0)[0]
    cams = [camera(c, T) for c in "abc"]
    d = plane_depth(T, np.array([1.0, 0.0, 0.0]), 0.0, cams[0].intrinsics.K)
    colors = [np.zeros(d.shape + (3,), np.uint8) for _ in cams]
    for k, c in enumerate(colors):
        c[..., k] = 255
    out = FuseFlow(FuseConfig(), cams, "cpu").fuse_frame(frame_of(cams, [d] * 3, colors), np.stack([T] * 3))
    assert len(out) == d.size and (out.views == 3).all()
    assert (out.colors == 85).all() and np.abs(out.points[:, 0]).max() < 1e-4


def test_surface_one_camera_sees_is_kept_one_that_neighbours_see_through_is_dropped():
    """Single-view regions: a part of the wall only camera a sees (outside b's view) is kept with views = 1; a
    patch floating 30 cm in front of the wall that only a measured (a misaligned layer: b sees the wall through it,
    so b's neighbours disagree rather than not seeing it) is dropped."""
    poses = two_cameras_on_wall(30.0, 1.5)
    cams = [camera("a", poses[0]), camera("b", poses[1])]
    n = np.array([1.0, 0.0, 0.0])
    da, db = (apply_noise(plane_depth(T, n, 0.0, c.intrinsics.K), "kinect", 30 + i, flying=0.0) for i, (T, c) in enumerate(zip(poses, cams)))
    layer = plane_depth(poses[0], n, 0.3, cams[0].intrinsics.K)  # the plane x = 0.3 in front of the wall
    patch = np.zeros_like(da, bool)
    patch[40:70, 70:100] = True  # in a's view, and a part of the wall b sees too
    da = np.where(patch, layer, da).astype(np.float32)
    fused = FuseFlow(FuseConfig(), cams, "cpu").fuse_frame(frame_of(cams, [da, db]), poses)
    p = fused.points
    # Where the patch floats, nothing survives; b still gives the wall behind it.
    assert (np.abs(p[:, 0] - 0.3) < 0.05).sum() < 0.02 * patch.sum()
    # The wall seen by a alone: project every wall point a sees into b; those outside b's image are a's alone.
    K = cams[1].intrinsics.K
    pc = se3.apply(se3.inverse(poses[1]), p)
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    only_a = (np.abs(p[:, 0]) < 0.05) & ((u < -2) | (u > W + 1))
    v, uu = np.mgrid[0:H, 0:W]
    rays = np.stack([(uu - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(uu, float)], -1) * da[..., None]
    pw = se3.apply(poses[0], rays.reshape(-1, 3))
    pcb = se3.apply(se3.inverse(poses[1]), pw)
    ub = K[0, 0] * pcb[:, 0] / pcb[:, 2] + K[0, 2]
    a_alone = ((ub < -2) | (ub > W + 1)) & (da.reshape(-1) > 0) & ~patch.reshape(-1)
    assert a_alone.sum() > 1000
    assert only_a.sum() >= 0.95 * a_alone.sum(), (only_a.sum(), a_alone.sum())
    assert (fused.views[only_a] == 1).all() and np.median(np.abs(p[only_a, 0])) < 2e-3


def test_multi_view_error_falls_with_agreeing_views():
    """Eq. 16 on a noisy plane: the region three cameras (2.37 m away, 20 degrees apart) all see, fused from 1, 2
    and 3 of them: the median distance to the plane (pooled over 4 noise draws: one draw's windows are correlated
    over ~7 px) falls with every view that agrees: measured 0.84, 0.64, 0.53 mm (independent equal views: 1 : 0.71 :
    0.58)."""
    poses = []
    for a in np.radians([-20.0, 0.0, 20.0]):
        poses.append(se3.look_at(np.array([2.37 * np.cos(a), 2.37 * np.sin(a), 1.0]), np.array([0.0, 0.0, 1.0])))  # not on a disparity step
    poses = np.stack(poses)
    cams = [camera(str(i), T) for i, T in enumerate(poses)]
    n = np.array([1.0, 0.0, 0.0])
    exact = [plane_depth(T, n, 0.0, c.intrinsics.K) for T, c in zip(poses, cams)]
    dist = {1: [], 2: [], 3: []}
    for seed in range(4):
        depths = [apply_noise(d, "kinect", 40 + 3 * seed + i, flying=0.0) for i, d in enumerate(exact)]
        for k in (1, 2, 3):
            sel = [1, 0, 2][:k]  # the middle camera first
            out = FuseFlow(FuseConfig(), [cams[i] for i in sel], "cpu").fuse_frame(frame_of([cams[i] for i in sel], [depths[i] for i in sel]), poses[sel])
            region = (np.abs(out.points[:, 1]) < 0.3) & (np.abs(out.points[:, 2] - 1.0) < 0.3)  # seen by all three
            assert (out.views[region] == k).mean() > 0.9, (k, (out.views[region] == k).mean())
            dist[k].append(np.abs(out.points[region, 0]))
    err = [float(np.median(np.concatenate(dist[k]))) for k in (1, 2, 3)]
    assert err[1] < 0.85 * err[0] and err[2] < 0.92 * err[1], err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(synth_rig):
    reader, frame, poses = _frame_and_poses(synth_rig)
    a = FuseFlow(FuseConfig(), reader.cameras, "cpu").fuse_frame(frame, poses)
    b = FuseFlow(FuseConfig(), reader.cameras, "cuda").fuse_frame(frame, poses)
    assert abs(len(a) - len(b)) < 0.001 * len(a)


@pytest.mark.slow
def test_compiled_kernels_match_eager():
    """fuse.compile runs the same math through torch.compile (C++ codegen on CPU): same points."""
    poses = two_cameras_on_wall(30.0, 1.5)
    cams = [camera("a", poses[0]), camera("b", poses[1])]
    depths = [apply_noise(plane_depth(T, np.array([1.0, 0.0, 0.0]), 0.0, c.intrinsics.K), "kinect", 20 + i, flying=0.0) for i, (T, c) in enumerate(zip(poses, cams))]
    frame = frame_of(cams, depths)
    a = FuseFlow(FuseConfig(), cams, "cpu").fuse_frame(frame, poses)
    try:
        b = FuseFlow(FuseConfig(compile="on"), cams, "cpu").fuse_frame(frame, poses)
    except Exception as e:  # no C++ toolchain: torch.compile cannot build CPU kernels here
        pytest.skip(f"torch.compile unavailable: {type(e).__name__}")
    assert len(a) == len(b) and np.array_equal(a.views, b.views)
    # C is quantized to 1 / KEY_Q in the ownership key: an ulp of C (vectorized vs scalar rounding) can move a
    # point's confidence by one step, never more
    assert np.abs(a.points - b.points).max() < 1e-5 and np.abs(a.confidence - b.confidence).max() <= 1.0 / KEY_Q + 1e-6
    assert np.mean(a.confidence != b.confidence) < 1e-3
    # Frames with no point and with a single one (sizes torch.compile would specialize on) still fuse.
    fuser = FuseFlow(FuseConfig(compile="on"), cams, "cpu")
    empty = np.zeros((H, W), np.float32)
    assert len(fuser.fuse_frame(frame_of(cams, [empty, empty]), poses)) == 0
    blob = empty.copy()
    blob[50, 49:52] = 2.0  # 3 readings in a row: only the middle one has 2 agreeing neighbours
    assert len(fuser.fuse_frame(frame_of(cams, [blob, empty]), poses)) == 1 and fuser.compiled
    # ... and ran as kernels that release the GIL (fusion/device.py): the binding inductor generated calls them so
    from torch._inductor.codecache import CppPythonBindingsCodeCache

    assert "spark_nogil" in CppPythonBindingsCodeCache.call_entry_function


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_association_sums_per_channel_equal_the_stacked_layout(seed):
    """The association sums live in one tensor per channel (docs/performance.md stop 22); the same association
    written the former way, stacked into one (tiles, ACC, TT) tensor by index_copy_ / index_add_, gives the same
    sums bit for bit on every associated tile (noisy frames, several seeds)."""
    from spark_cli.fusion import fuseflow

    poses = np.concatenate([two_cameras_on_wall(30.0, 1.5), two_cameras_on_wall(10.0, 1.7)[:1]])  # 3 cameras: 2 partners per tile
    cams = [camera(n, T) for n, T in zip("abc", poses)]
    depths = [apply_noise(plane_depth(T, np.array([1.0, 0.0, 0.0]), 0.0, c.intrinsics.K), "kinect", 10 * seed + i, flying=0.0) for i, (T, c) in enumerate(zip(poses, cams))]
    fuser = FuseFlow(FuseConfig(), cams, "cpu")
    calls = []

    def recording(acc, add, tab, tiles, *args):
        calls.append((add, tab, tiles, args))
        fuseflow.accumulate(acc, add, tab, tiles, *args)
        calls[-1] += ([a.clone() for a in acc],)

    fuser._accumulate = recording
    fuser.fuse_frame(frame_of(cams, depths), poses)
    assert len(calls) >= 2 and {c[0] for c in calls} == {False, True}  # first rows copied, partners' rows added
    acc = calls[-1][4]
    ref = torch.full((acc[0].shape[0], fuseflow.ACC, acc[0].shape[1]), float("nan"))
    touched = torch.zeros(len(ref), dtype=torch.bool)
    for add, tab, tiles, args, _ in calls:
        out = torch.stack(fuseflow.associate(tab, tiles, *args), 1)
        ref.index_add_(0, tiles, out) if add else ref.index_copy_(0, tiles, out)
        touched[tiles] = True
    touched[-1] = False  # the scratch row
    assert touched.sum() > 10 and torch.equal(torch.stack(acc, 1)[touched], ref[touched])


def test_compile_failure_falls_back_to_eager(monkeypatch):
    def broken_compile(fn, **kw):
        def run(*a, **k):
            raise RuntimeError("no C++ compiler")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    poses = two_cameras_on_wall(30.0, 1.5)
    cams = [camera("a", poses[0]), camera("b", poses[1])]
    depths = [plane_depth(T, np.array([1.0, 0.0, 0.0]), 0.0, c.intrinsics.K) for T, c in zip(poses, cams)]
    frame = frame_of(cams, depths)
    fuser = FuseFlow(FuseConfig(compile="on"), cams, "cpu")
    with pytest.warns(UserWarning, match="running eager"):
        a = fuser.fuse_frame(frame, poses)
    assert not fuser.compiled
    b = FuseFlow(FuseConfig(compile="off"), cams, "cpu").fuse_frame(frame, poses)
    assert np.array_equal(a.points, b.points)
