"""`spark run`: the live loop on small synthetic rigs (6 cameras 320x240, camera 2 bumped at frame 5).

Checked against: `spark calibrate --online` + `spark fuse --extrinsics` (identical poses and clouds), the gt
surface (points after the bump), the batch run (the --follow run on a rig being written), rerun's own reader.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fusion_synth import gt_distance
from spark_cli.cli import main
from spark_cli.config import SynthConfig
from spark_cli.geometry import se3
from spark_cli.io.extrinsics import Extrinsics, load_extrinsics, save_extrinsics
from spark_cli.io.ply import read_ply
from spark_cli.rig.format import RIG_FILE, frame_name
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.synth import generate

REPO = Path(__file__).resolve().parents[1]
FRAMES, BUMP_CAM, BUMP_FRAME = 9, 2, 5
# live.overlap on: the runs below take the overlapped path (tracking / temporal stage on their own thread) whatever
# the load; test_overlap_off_gives_the_same_run checks the serial path against it.
CONFIG = "calib:\n  frames: 1\n  dense_frames: 1\n  prior: features\nfuse:\n  compile: 'off'\nlive:\n  overlap: 'on'\n"


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    out = tmp_path_factory.mktemp("live") / "rig"
    cfg = SynthConfig(scene="structured", cams=6, frames=FRAMES, width=320, height=240, noise="kinect", seed=0, perturb="5deg,10cm",
                      bump=f"{BUMP_CAM}@{BUMP_FRAME}:3deg,6cm")
    return generate(out, cfg, progress=False)


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "live.yaml"
    p.write_text(CONFIG)
    return p


@pytest.fixture(scope="module")
def batch(rig, config, tmp_path_factory):
    """One batch `spark run` with a rerun recording (shared by the tests below)."""
    out = tmp_path_factory.mktemp("batch") / "out"
    main(["run", str(rig), "--out", str(out), "--rerun", str(out / "run.rrd"), "--config", str(config), "--no-progress"])
    return out


def clouds(out: Path) -> dict[int, object]:
    return {int(p.stem.split("_")[1]): read_ply(p) for p in sorted(out.glob("frame_*.ply"))}


def assert_same_clouds(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for t in a:
        assert np.array_equal(a[t].points, b[t].points) and np.array_equal(a[t].colors, b[t].colors), t


def test_same_as_calibrate_online_then_fuse(rig, config, batch, tmp_path):
    ex_file = tmp_path / "ex.json"
    main(["calibrate", str(rig), "--online", "--config", str(config), "--out", str(ex_file), "--no-progress"])
    main(["fuse", str(rig), "--extrinsics", str(ex_file), "--config", str(config), "--out", str(tmp_path / "fused"), "--no-progress"])
    mine, theirs = load_extrinsics(batch / "extrinsics.json"), load_extrinsics(ex_file)
    assert mine.cam_ids == theirs.cam_ids and mine.frames == theirs.frames == list(range(FRAMES))
    np.testing.assert_array_equal(mine.series, theirs.series)
    assert_same_clouds(clouds(batch), clouds(tmp_path / "fused"))
    s = json.loads((batch / "summary.json").read_text())
    assert s["frames"] == FRAMES and s["ended"] == "end of the rig" and s["cameras"] == 6
    assert set(s["stage_seconds"]) == {"decode", "gmac", "filter", "fuse", "write", "rerun", "idle"}


def test_overlap_off_gives_the_same_run(rig, config, batch, tmp_path):
    serial = tmp_path / "serial.yaml"
    serial.write_text(CONFIG.replace("overlap: 'on'", "overlap: 'off'"))
    main(["run", str(rig), "--out", str(tmp_path / "run"), "--config", str(serial), "--no-progress"])
    main(["fuse", str(rig), "--extrinsics", str(batch / "extrinsics.json"), "--config", str(serial), "--out", str(tmp_path / "fuse"), "--no-progress"])
    main(["fuse", str(rig), "--extrinsics", str(batch / "extrinsics.json"), "--config", str(config), "--out", str(tmp_path / "fuse-on"), "--no-progress"])
    assert json.loads((batch / "summary.json").read_text())["overlap"] and not json.loads((tmp_path / "run" / "summary.json").read_text())["overlap"]
    assert json.loads((tmp_path / "fuse-on" / "summary.json").read_text())["overlap"]
    np.testing.assert_array_equal(load_extrinsics(tmp_path / "run" / "extrinsics.json").series, load_extrinsics(batch / "extrinsics.json").series)
    assert_same_clouds(clouds(tmp_path / "run"), clouds(batch))
    assert_same_clouds(clouds(tmp_path / "fuse"), clouds(batch))
    assert_same_clouds(clouds(tmp_path / "fuse-on"), clouds(batch))


def test_bump_event_and_points_on_gt_after_it(rig, batch):
    s = json.loads((batch / "summary.json").read_text())
    moved = [e for e in s["events"] if "moved" in e]
    assert len(moved) == 1 and moved[0].startswith(f"camera cam{BUMP_CAM:02d} moved at frame {BUMP_FRAME}"), s["events"]
    ex = load_extrinsics(batch / "extrinsics.json")
    gt = GroundTruth(rig).poses(ex.cam_ids)
    for t in range(BUMP_FRAME, FRAMES):  # the bumped camera's pose follows the gt (relative to the reference)
        r, d = se3.pose_error(se3.relative_to(ex.series[t], 0), se3.relative_to(gt[t], 0))
        assert r[BUMP_CAM] < 0.2 and d[BUMP_CAM] < 0.01, (t, r[BUMP_CAM], d[BUMP_CAM])
    # The fused points after the bump lie on the gt surface (in the gt world: through the reference camera).
    # Control: the same frame fused with the pre-bump pose of the bumped camera puts many more points off it.
    from spark_cli.fusion.fuseflow import FuseFlow
    from spark_cli.config import FuseConfig
    from spark_cli.rig.reader import RigReader

    reader = RigReader(rig)
    to_gt = gt[0, 0] @ se3.inverse(ex.series[0, 0])
    t = FRAMES - 1
    dist = gt_distance(rig, t)
    fused = read_ply(batch / f"frame_{frame_name(t)}.ply")
    off = float(np.mean(dist(se3.apply(to_gt, fused.points)) > 0.02))
    stale = ex.series[t].copy()
    stale[BUMP_CAM] = ex.series[BUMP_FRAME - 1, BUMP_CAM]
    bad = FuseFlow(FuseConfig(compile="off"), reader.cameras, "cpu").fuse_frame(reader[t], stale)
    off_bad = float(np.mean(dist(se3.apply(to_gt, bad.points)) > 0.02))
    assert off < 0.05 and off_bad > 2 * off, (off, off_bad)  # measured 2.6 % vs 10.2 %


def test_rerun_recording_loads_back(batch):
    from spark_cli.io.rerun_log import read_recording

    rec = read_recording(batch / "run.rrd")
    ply = clouds(batch)
    assert sorted(rec["points"]) == sorted(ply) == list(range(FRAMES))  # one point cloud per frame
    for t, c in ply.items():
        np.testing.assert_array_equal(rec["points"][t], c.points)
        np.testing.assert_array_equal(rec["colors"][t], c.colors)
    ex = load_extrinsics(batch / "extrinsics.json")
    assert sorted(rec["poses"]) == ex.cam_ids and sorted(rec["intrinsics"]) == ex.cam_ids
    for i, cam in enumerate(ex.cam_ids):  # camera poses per frame (float32 in the recording)
        got = np.stack([rec["poses"][cam][t] for t in range(FRAMES)])
        np.testing.assert_allclose(got, ex.series[:, i], atol=1e-6)
    assert rec["scalars"]["points"] == {t: float(len(c)) for t, c in ply.items()}
    assert any(t == BUMP_FRAME and "moved" in text for t, text in rec["events"])


def test_view_logs_an_existing_stream(batch, tmp_path, capsys):
    from spark_cli.io.rerun_log import read_recording

    main(["view", str(batch), "--rerun", str(tmp_path / "v.rrd"), "--no-progress"])
    rec = read_recording(tmp_path / "v.rrd")
    assert sorted(rec["points"]) == list(range(FRAMES)) and len(rec["poses"]) == 6
    assert f"logged {FRAMES} frames" in capsys.readouterr().out


def copy_frames(src: Path, dst: Path, frames, period: float, late: dict | None = None, in_place: set | None = None) -> None:
    """A capture program: rig.yaml first, then frame after frame every `period` s. Files are written under a
    temporary name and renamed into place; those in `late` ({(cam, kind, t): seconds}) are renamed that much
    later (after later frames appeared), those in `in_place` are written in place in two halves (growing)."""
    late, in_place = late or {}, in_place or set()
    if not (dst / RIG_FILE).exists():
        dst.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / RIG_FILE, dst / RIG_FILE)
    timers = []
    for t in frames:
        for cam_dir in sorted(p for p in src.iterdir() if p.is_dir() and p.name != "gt"):
            for kind in ("depth", "color"):
                f = next((cam_dir / kind).glob(f"{frame_name(t)}.*"))
                target = dst / cam_dir.name / kind / f.name
                target.parent.mkdir(parents=True, exist_ok=True)
                key = (cam_dir.name, kind, t)
                if key in in_place:
                    data = f.read_bytes()
                    target.write_bytes(data[: len(data) // 2])
                    timers.append(threading.Timer(0.03, lambda d=data, p=target: p.write_bytes(d)))
                else:
                    tmp = target.with_name("." + target.name + ".part")
                    shutil.copy(f, tmp)
                    if key in late:
                        timers.append(threading.Timer(late[key], os.replace, (tmp, target)))
                    else:
                        os.replace(tmp, target)
        for tm in timers:
            if not tm.is_alive() and not tm.finished.is_set():
                tm.start()
        time.sleep(period)
    for tm in timers:
        tm.join()


def test_follow_a_rig_being_written_matches_batch(rig, config, batch, tmp_path):
    live = tmp_path / "capture"
    writer = threading.Thread(target=copy_frames, args=(rig, live, range(FRAMES), 0.05),
                              kwargs={"late": {("cam01", "depth", 3): 0.2, ("cam04", "color", 6): 0.12}, "in_place": {("cam03", "depth", 2)}})
    writer.start()
    out = tmp_path / "out"
    main(["run", str(live), "--follow", "--idle-timeout", "3", "--out", str(out), "--config", str(config), "--no-progress"])
    writer.join()
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == FRAMES and s["follow"] and "no new frame for 3 s" in s["ended"]
    assert sorted(clouds(out)) == list(range(FRAMES))  # every frame exactly once
    assert_same_clouds(clouds(out), clouds(batch))
    np.testing.assert_array_equal(load_extrinsics(out / "extrinsics.json").series, load_extrinsics(batch / "extrinsics.json").series)
    assert s["latency_ms"]["p50"] > 0 and s["latency_ms"]["p95"] >= s["latency_ms"]["p50"] and s["lag_frames"]["max"] >= 0


def _spark(*args) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-m", "spark_cli.cli", *map(str, args)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_ends_the_run_cleanly(rig, config, tmp_path, sig):
    """A capture that stops after 4 of its frames: the signal ends the follow run with complete files and a summary."""
    gt = GroundTruth(rig)
    ex = tmp_path / "gt.json"
    save_extrinsics(Extrinsics(gt.cam_ids, gt.poses(gt.cam_ids)[0]), ex)  # a calibrated start: no calibration from nothing
    live, out = tmp_path / "capture", tmp_path / "out"
    copy_frames(rig, live, range(4), 0.0)
    proc = _spark("run", live, "--follow", "--idle-timeout", "60", "--extrinsics", ex, "--out", out, "--config", config, "--no-progress")
    deadline = time.time() + 120
    while not (out / "frame_000003.ply").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert (out / "frame_000003.ply").exists(), proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["ended"] == f"stopped by {sig.name}" and s["frames"] == 4
    files = sorted(out.glob("frame_*.ply"))
    assert [p.name for p in files] == [f"frame_{frame_name(t)}.ply" for t in range(4)]
    assert all(len(read_ply(p)) > 1000 for p in files)  # whole files
    assert load_extrinsics(out / "extrinsics.json").frames == [0, 1, 2, 3]
    assert not list(out.glob(".*tmp"))  # no temporary left over


# -- pieces of the loop, without calibration: the raw container, the follow source, the thread governor --------


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """2 cameras 160x120, 4 frames (no GMAC needed)."""
    out = tmp_path_factory.mktemp("tiny") / "rig"
    return generate(out, SynthConfig(scene="structured", cams=2, frames=4, width=160, height=120, noise="kinect", seed=1), progress=False)


def test_npy_container_reads_the_same_pixels_and_reports_truncation(tiny, tmp_path):
    from spark_cli.rig.container import convert_rig
    from spark_cli.rig.reader import RigReader, image_complete
    from spark_cli.errors import SparkError

    npy = convert_rig(tiny, tmp_path / "npy")
    a, b = RigReader(tiny), RigReader(npy)
    assert len(b) == 4 and not list((npy / "cam00" / "depth").glob("*.png"))
    for p in range(4):
        fa, fb = a[p], b[p]
        for x, y in zip(fa.depth + fa.color, fb.depth + fb.color):
            assert x.dtype == y.dtype and np.array_equal(x, y)
    f = npy / "cam01" / "depth" / "000002.npy"
    data = f.read_bytes()
    assert image_complete(f)
    f.write_bytes(data[:-10])  # a writer still appending
    assert not image_complete(f)
    with pytest.raises(SparkError, match=r"truncated depth image \(.npy has"):
        b[2]
    png = tiny / "cam00" / "color" / "000001.png"
    cut = tmp_path / "cut.png"
    cut.write_bytes(png.read_bytes()[:-100])
    assert image_complete(png) and not image_complete(cut)


def test_synth_writes_the_npy_container_with_the_same_pixels(tiny, tmp_path):
    from spark_cli.rig.reader import RigReader

    cfg = SynthConfig(scene="structured", cams=2, frames=4, width=160, height=120, noise="kinect", seed=1, color_format="npy", depth_format="npy")
    npy = generate(tmp_path / "npy", cfg, progress=False)
    assert (npy / "cam01" / "depth" / "000003.npy").is_file() and (npy / "cam00" / "color" / "000000.npy").is_file()
    a, b = RigReader(tiny), RigReader(npy)
    for p in range(4):
        for x, y in zip(a[p].depth + a[p].color, b[p].depth + b[p].color):
            assert np.array_equal(x, y)


def test_follow_source_skips_a_frame_a_camera_never_completes(tiny, tmp_path):
    from spark_cli.config import LiveConfig
    from spark_cli.live.source import FrameSource

    live = tmp_path / "capture"
    copy_frames(tiny, live, range(4), 0.02)
    (live / "cam01" / "depth" / "000001.png").unlink()  # a dropped frame
    src = FrameSource(live, follow=True, cfg=LiveConfig(idle_timeout=0.6, skip_after=0.3, poll_interval=0.005))
    got = [a.frame.index for a in src]
    assert got == [0, 2, 3] and "no new frame for 0.6 s" in src.end_reason
    assert [e["frame"] for e in src.events] == [1] and "cam01/depth/000001" in src.events[0]["detail"]


def test_follow_source_names_an_image_that_stays_incomplete(tiny, tmp_path):
    from spark_cli.config import LiveConfig
    from spark_cli.errors import SparkError
    from spark_cli.live.source import FrameSource

    live = tmp_path / "capture"
    copy_frames(tiny, live, range(2), 0.0)
    f = live / "cam00" / "color" / "000001.png"
    f.write_bytes(f.read_bytes()[:500])
    src = FrameSource(live, follow=True, cfg=LiveConfig(idle_timeout=2, incomplete_timeout=0.3))
    with pytest.raises(SparkError, match="000001.png: image still incomplete after 0.3 s"):
        list(src)


def test_thread_governor_follows_the_measured_times():
    from spark_cli.live.loop import ThreadGovernor

    g = ThreadGovernor([1, 2], explore=4)
    cost = {1: 0.14, 2: 0.08}  # a quiet machine: 2 threads faster
    picks = []
    for i in range(40):
        if i == 20:
            cost = {1: 0.15, 2: 1.1}  # another process takes a core: a 2-thread region stalls
        c = g.pick()
        picks.append(c)
        g.record(c, cost[c])
    assert picks[:4] == [2, 2, 1, 1] and picks[4:20].count(2) >= 12  # each count's first frame: a warm-up, not timed
    after = picks[22:]
    assert after.count(1) >= 15 and after.count(2) <= 2  # back off: re-tried rarely while it stays slower


def test_viewer_without_display_says_so(tiny, tmp_path, monkeypatch):
    from spark_cli.io.rerun_log import RerunLog, read_recording
    from spark_cli.rig.format import load_rig

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    said = []
    log = RerunLog(load_rig(tiny).cameras, tmp_path / "x.rrd", viewer=True, echo=said.append)
    log.close()
    assert not log.viewer and "no display" in said[0] and "rerun " in said[0]
    assert read_recording(tmp_path / "x.rrd")["intrinsics"].keys() == {"cam00", "cam01"}


def test_extrinsics_without_a_selected_camera_is_a_one_line_error(tiny, tmp_path, capsys):
    save_extrinsics(Extrinsics(["cam00"], np.eye(4)[None]), tmp_path / "one.json")
    with pytest.raises(SystemExit) as e:
        main(["run", str(tiny), "--extrinsics", str(tmp_path / "one.json"), "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "one.json" in err[0] and "no camera 'cam01'" in err[0]
    assert not (tmp_path / "o" / "summary.json").exists()


def test_a_second_run_into_the_same_out_needs_overwrite(tiny, tmp_path, capsys):
    out = tmp_path / "o"
    main(["run", str(tiny), "--out", str(out), "--no-progress"])
    first = sorted(p.name for p in out.glob("frame_*"))
    (out / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit) as e:
        main(["run", str(tiny), "--frames", "0:1", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "--overwrite" in err[0] and "--resume" not in err[0]
    assert sorted(p.name for p in out.glob("frame_*")) == first  # nothing touched
    main(["run", str(tiny), "--frames", "0:1", "--out", str(out), "--overwrite", "--no-progress"])
    assert [p.name for p in out.glob("frame_*")] == [first[0]] and len(first) > 1  # the earlier run's other frames are gone
    assert (out / "notes.txt").read_text() == "mine" and json.loads((out / "summary.json").read_text())["frames"] == 1


def test_thread_governor_does_not_time_the_first_frame_at_a_thread_count():
    from spark_cli.live.threads import ThreadGovernor

    g = ThreadGovernor([1, 2], explore=4, first=1)
    seen: set[int] = set()
    picks = []
    for _ in range(30):
        c = g.pick()
        picks.append(c)
        g.record(c, (4.6 if c not in seen else {1: 0.18, 2: 0.14}[c]))  # the first frame per count builds its kernels
        seen.add(c)
    assert picks[-20:].count(2) >= 16  # the faster count wins although its first frame took 30x longer
    assert g.mean[2] == 0.14


def test_thread_governor_tries_a_new_thread_count_only_where_the_frames_left_pay_its_warm_up():
    from spark_cli.live.threads import WARM_S, ThreadGovernor

    def run(frames):
        g = ThreadGovernor([1, 2], explore=4, first=1, frames=frames)
        seen, picks, spent = set(), [], 0.0
        for _ in range(frames):
            c = g.pick()
            dt = WARM_S + 0.2 if c not in seen else {1: 0.2, 2: 0.1}[c]  # 2 threads twice as fast, after a 4.7 s warm-up
            seen.add(c)
            picks.append(c)
            spent += dt
            g.record(c, dt)
        return picks, spent

    short, spent_short = run(20)  # at most 20 x 0.1 s to save: less than the warm-up
    assert set(short) == {1} and abs(spent_short - (WARM_S + 0.2 + 19 * 0.2)) < 1e-9
    long, _ = run(300)  # 30 s to save: worth it, and 2 threads win
    assert long[:2] == [1, 1] and long[2] == 2 and long[-50:].count(2) >= 45
    # the rule: a first try at count 2 after k frames at 0.2 s needs (frames - k) * 0.2 * (1 - 1/2) >= WARM_S
    g = ThreadGovernor([1, 2], first=1, frames=46)
    g.record(1, 9.9), g.record(1, 0.2)
    g.picks = 2
    assert not g.pays(2)  # 44 frames left: 4.4 s at most, not enough ...
    g.frames = 48
    assert g.pays(2)  # ... 46 left: 4.6 s


def test_thread_governor_never_tries_more_threads_than_the_free_cores():
    from spark_cli.live.threads import ThreadGovernor

    free = [2.0]
    g = ThreadGovernor([1, 2], explore=2, first=1, free=lambda: free[0])
    cost = {1: 0.2, 2: 0.1}
    picks = []
    for i in range(30):
        if i == 10:
            free[0] = 0.4  # another process takes the second core: a 2-thread frame would stall (seconds)
        c = g.pick()
        picks.append(c)
        g.record(c, cost[c])
    assert picks[:4] == [1, 1, 2, 2] and picks[4:10].count(2) >= 5  # both free: the faster 2 threads
    assert set(picks[10:]) == {1}  # not even explored while a core is taken, although 2 was measured faster


def test_free_cores_discounts_this_process_own_load(monkeypatch):
    import os

    from spark_cli.live import threads

    monkeypatch.setattr(threads, "cores", lambda: 2)
    monkeypatch.setattr(os, "getloadavg", lambda: (1.9, 1.9, 1.9))
    import resource
    import time

    f = threads.FreeCores()
    r = resource.getrusage(resource.RUSAGE_SELF)
    # 100 s ago at this process's CPU now: it has used ~no CPU since (whatever it used before: a long test session)
    f.samples = [(time.monotonic() - 100.0, r.ru_utime + r.ru_stime)]
    assert abs(f() - 0.1) < 0.01  # the load is someone else's: 0.1 cores free
    r = resource.getrusage(resource.RUSAGE_SELF)
    f.samples = [(time.monotonic() - 10.0, r.ru_utime + r.ru_stime - 18.0)]  # 1.8 cores of our own over 10 s
    assert abs(f() - 1.9) < 0.05  # our own threads make most of the load: 1.9 free


def test_ahead_keeps_order_raises_in_the_consumer_and_stops_early():
    import threading

    from spark_cli.live.threads import ahead

    names = []

    def items(n, fail_at=None):
        for i in range(n):
            names.append(threading.current_thread().name)
            if i == fail_at:
                raise ValueError(f"item {i}")
            yield i

    assert list(ahead(items(20), depth=2, torch_threads=None)) == list(range(20))
    assert set(names) == {"spark-ahead"}  # produced on the background thread
    with pytest.raises(ValueError, match="item 3"):
        list(ahead(items(10, fail_at=3), torch_threads=None))
    names.clear()
    it = ahead(items(1000), depth=1, torch_threads=None)
    assert next(it) == 0
    it.close()  # the consumer leaves: the producer stops within its queue depth
    assert len(names) <= 4


def test_overlap_auto_follows_the_idle_cores(monkeypatch):
    from spark_cli.live import threads

    monkeypatch.setattr(threads, "cores", lambda: 2)
    monkeypatch.setattr(threads.os, "cpu_count", lambda: 2)
    seen = iter([(1000.0, 4000.0), (1036.0, 4040.0)])  # 36 of 40 jiffies idle on 2 CPUs: 1.8 cores idle
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(seen))
    assert abs(threads.idle_cores(0.0) - 1.8) < 1e-9
    seen = iter([(1000.0, 4000.0), (1036.0, 4040.0)])
    assert threads.overlap_on("auto") and threads.overlap_on("on") and not threads.overlap_on("off")
    seen = iter([(1000.0, 4000.0), (1002.0, 4040.0)])  # others keep both CPUs busy: 0.1 idle
    monkeypatch.setattr(threads, "_cpu_times", lambda: next(seen))
    assert not threads.overlap_on("auto")


@pytest.mark.parametrize("user, seen", [(None, "PASSIVE"), ("active", "ACTIVE")])
def test_cli_sets_omp_wait_policy_before_torch_loads_unless_the_user_did(user, seen):
    """libgomp reads OMP_WAIT_POLICY once, when torch loads it: what it read is what OMP_DISPLAY_ENV prints."""
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env.update(OMP_DISPLAY_ENV="TRUE", PYTHONPATH=str(REPO), **({"OMP_WAIT_POLICY": user} if user else {}))
    p = subprocess.run([sys.executable, "-c", "import spark_cli.cli, torch"], env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"OMP_WAIT_POLICY = '{seen}'" in p.stderr
