"""Bad input and faults, as a new user meets them: each case asserts exit 2, one line on stderr naming the file
or option and what is wrong, no traceback, and no partial or temporary file left behind.

Classes (issue 14): values that make no sense, wrong extrinsics files, output locations, a full disk, signals,
files that block (FIFO), broken ground truth, misc CLI values, output modes, the account of a failed run, and
fuse.compile = auto. Input kinds: rig.yaml fields, images, extrinsics files, configs, CLI values, output
locations, signals, disk full (a small tmpfs when this test may mount one, else a simulated ENOSPC).
"""

from __future__ import annotations

import errno
import json
import os
import random
import re
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from spark_cli.cli import main
from spark_cli.config import SparkConfig, SynthConfig
from spark_cli.errors import SparkError
from spark_cli.io import ply
from spark_cli.io.atomic import HOST, temp_files
from spark_cli.io.extrinsics import Extrinsics, save_extrinsics
from spark_cli.pipeline import compile_pays_off
from spark_cli.rig.format import CameraSpec, Intrinsics, load_rig
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.repeat import repeat_rig

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


# ---- fixtures and helpers ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> Path:
    """3 cameras 160x120, 4 frames, dynamic scene with full gt (~3 s)."""
    from spark_cli.synth import generate

    out = tmp_path_factory.mktemp("bad") / "rig"
    return generate(out, SynthConfig(scene="dynamic", cams=3, frames=4, width=160, height=120, noise="kinect", seed=5), progress=False)


@pytest.fixture(scope="module")
def long_rig(rig, tmp_path_factory) -> Path:
    """300 frames as hard links to the 4 rendered ones: a run that lasts long enough to be interrupted."""
    return repeat_rig(rig, tmp_path_factory.mktemp("long") / "rig", 300)


@pytest.fixture
def copy(rig, tmp_path):
    """A private copy of the rig to break."""

    def make() -> Path:
        dst = tmp_path / "rig"
        shutil.copytree(rig, dst)
        return dst

    return make


def spark(args, capsys) -> tuple[int, list[str]]:
    """Run `spark ARGS` in this process; (exit code, non-empty stderr lines)."""
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
        raise SystemExit(0)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return e.value.code, [ln for ln in re.split(r"[\r\n]", err) if ln.strip() and "%|" not in ln]  # progress bars aside


def one_line_error(args, capsys, *needles) -> str:
    code, lines = spark(args, capsys)
    assert code == 2, lines
    errors = [ln for ln in lines if ln.startswith("spark: error:")]
    assert len(errors) == 1 and len(lines) == 1, lines
    for n in needles:
        assert str(n) in errors[0], (n, errors[0])
    return errors[0]


def no_leftovers(*folders: Path) -> None:
    """No temporary file of ours anywhere under `folders`, and every PLY there complete."""
    for folder in folders:
        if not folder.exists():
            continue
        for d in [folder, *[p for p in folder.rglob("*") if p.is_dir()]]:
            assert temp_files(d) == [], temp_files(d)
        for p in folder.rglob("frame_*.ply"):
            ply.read_ply(p)


def edit_yaml(root: Path, fn) -> None:
    doc = yaml.safe_load((root / "rig.yaml").read_text())
    fn(doc)
    (root / "rig.yaml").write_text(yaml.safe_dump(doc))


def mount_tmpfs(where: Path, size: str, ro: bool = False) -> bool:
    where.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if ro else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True)
    return r.returncode == 0


@pytest.fixture
def small_disk(tmp_path):
    """A 4 MB tmpfs; None where mounting is not allowed."""
    mnt = tmp_path / "disk"
    if not mount_tmpfs(mnt, "4m"):
        yield None
        return
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill(disk: Path, room: int = 0) -> None:
    """Leave about `room` free bytes on `disk` (in 4 KiB pages, as tmpfs counts)."""
    free = lambda: os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize  # noqa: E731
    with open(disk / "filler", "wb") as f:
        try:
            while free() > room:
                f.write(b"\0" * min(1 << 20, max(4096, free() - room)))
                f.flush()
        except OSError as e:
            assert e.errno == errno.ENOSPC


@pytest.fixture(scope="module")
def frame_bytes(rig, tmp_path_factory) -> int:
    """Size of one fused frame of `rig` (the disk-full case leaves room for two and a half)."""
    from spark_cli.pipeline import FusePipeline

    out = tmp_path_factory.mktemp("ref") / "o"
    FusePipeline(rig, SparkConfig(), frames=slice(0, 3), out_dir=out).run(progress=False)
    return max(p.stat().st_size for p in out.glob("frame_*.ply"))


# ---- 1. values that make no sense ---------------------------------------------------------------------------
@pytest.mark.parametrize("flag,value,words", [
    ("--voxel", "-1", ["--voxel", "fuse.voxel", "non-negative"]),
    ("--voxel", "nan", ["--voxel", "fuse.voxel", "finite"]),
    ("--voxel", "inf", ["--voxel", "fuse.voxel", "finite"]),
])
def test_cli_numbers_out_of_range(rig, tmp_path, capsys, flag, value, words):
    one_line_error(["fuse", rig, flag, value, "--out", tmp_path / "o"], capsys, *words)
    assert not (tmp_path / "o").exists()


def test_info_sample_frames_negative(rig, capsys):
    one_line_error(["info", rig, "--sample-frames", "-1"], capsys, "--sample-frames", "reader.summary_frames", "positive")


def test_synth_nan_fps_is_refused_before_rendering(tmp_path, capsys):
    one_line_error(["synth", tmp_path / "s", "--fps", "nan", "--cams", "2", "--frames", "1"], capsys, "--fps", "synth.fps")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text,words", [
    ("fuse:\n  tau: .nan\n", ["fuse.tau", "nan"]),
    ("fuse:\n  tau: 1.5\n", ["fuse.tau", "between 0 and 1"]),
    ("fuse:\n  voxel: -0.01\n", ["fuse.voxel", "non-negative"]),
    ("fuse:\n  compile: sometimes\n", ["fuse.compile", "on, off, auto"]),
    ("fuse:\n  alpha: 0\n  gamma: 0\n", ["alpha + fuse.gamma"]),
    ("eval:\n  outlier_dist: 0\n", ["eval.outlier_dist", "positive"]),
    ("calib:\n  ratio: .inf\n", ["calib.ratio"]),
    ("fuse:\n  tile: 12\n", ["fuse.tile", "power of two"]),
])
def test_config_values_out_of_range(rig, tmp_path, capsys, text, words):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text)
    line = one_line_error(["fuse", rig, "--config", cfg, "--out", tmp_path / "o"], capsys, *words)
    assert str(cfg) in line
    assert not (tmp_path / "o").exists()


def test_every_default_passes_its_rule():
    """A knob added with a default its rule refuses fails here, not at a user's first --config."""
    from spark_cli.config import check_value, config_to_dict

    for section, values in config_to_dict(SparkConfig()).items():
        for key, value in values.items():
            check_value(f"{section}.{key}", value, "defaults")


@pytest.mark.parametrize("edit,words", [
    (lambda d: d["cameras"][0]["intrinsics"].update(distortion=[float("nan"), 0, 0, 0]), ["distortion", "finite"]),
    (lambda d: d["cameras"][0]["intrinsics"].update(distortion=[0.1, 0.0, 0.0]), ["distortion", "list of 4, 5, 8"]),
    (lambda d: d["cameras"][1]["intrinsics"].update(fx=0), ["cameras[1].intrinsics.fx", "positive"]),
    (lambda d: d["cameras"][1]["intrinsics"].update(cy=float("inf")), ["cameras[1].intrinsics.cy", "finite"]),
    (lambda d: d["cameras"][2].update(width=-160), ["cameras[2].width", "positive"]),
    (lambda d: d.update(fps=float("nan")), ["fps", "finite"]),
    (lambda d: d.update(depth_scale=0), ["depth_scale", "positive"]),
    (lambda d: d["cameras"][0].update(T_world_cam=(np.diag([1.2, 1.0, 1.0, 1.0])).tolist()), ["T_world_cam", "not a rigid transform"]),
])
def test_rig_yaml_fields(copy, tmp_path, capsys, edit, words):
    root = copy()
    edit_yaml(root, edit)
    one_line_error(["fuse", root, "--out", tmp_path / "o"], capsys, root / "rig.yaml", *words)
    assert not (tmp_path / "o").exists()


# ---- 2. extrinsics files that are wrong --------------------------------------------------------------------
def _extrinsics(rig: Path, path: Path, series_len: int | None = None, scale_cam: int | None = None, shear_frame: int | None = None, frames=None):
    ids = load_rig(rig).ids
    gt = GroundTruth(rig).poses(ids)
    final = gt[-1].copy()
    if scale_cam is not None:
        final[scale_cam, :3, :3] *= 1.05  # a 5 % scale: not a rigid motion
    series = None
    if series_len is not None or shear_frame is not None:
        series = gt[: series_len or len(gt)].copy()
        if shear_frame is not None:
            series[shear_frame, 1, 0, 1] += 0.2  # shear
        frames = frames or list(range(len(gt)))
    save_extrinsics(Extrinsics(ids, final, frames, series), path)
    return path


@pytest.mark.parametrize("kind,words", [
    ("scale", ["T_world_cam.cam01", "not a rigid transform"]),
    ("shear_series", ["per_frame.T_world_cam.cam01[2] (frame 2)", "not a rigid transform"]),
    ("short_series", ["per_frame.T_world_cam.cam00 has 3 matrices for 4 frames"]),
    ("unsorted", ["strictly increasing"]),
])
def test_extrinsics_checked_before_any_frame(rig, tmp_path, capsys, kind, words):
    ex = tmp_path / "ex.json"
    if kind == "scale":
        _extrinsics(rig, ex, scale_cam=1)
    elif kind == "shear_series":
        _extrinsics(rig, ex, shear_frame=2)
    elif kind == "short_series":  # the series is cut after 3 frames but its frame list says 4
        _extrinsics(rig, ex, series_len=4)
        doc = json.loads(ex.read_text())
        for c in doc["per_frame"]["T_world_cam"]:
            doc["per_frame"]["T_world_cam"][c] = doc["per_frame"]["T_world_cam"][c][:3]
        ex.write_text(json.dumps(doc))
    else:
        _extrinsics(rig, ex, series_len=4, frames=[0, 2, 1, 3])
    one_line_error(["fuse", rig, "--extrinsics", ex, "--out", tmp_path / "o"], capsys, ex, *words)
    assert not (tmp_path / "o").exists()  # refused up front: not after writing frame 0


# ---- 3. output locations -----------------------------------------------------------------------------------
def test_out_under_a_regular_file_is_refused_before_work(rig, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    one_line_error(["fuse", rig, "--out", f / "sub"], capsys, "afile is a file, not a folder", "--out")
    one_line_error(["eval", rig, "--methods", "raw", "--out", f / "rep"], capsys, "afile is a file", "--out")
    one_line_error(["synth", f / "s", "--cams", "2", "--frames", "1"], capsys, "afile is a file", "OUT")
    one_line_error(["calibrate", rig, "--out", f / "x.json"], capsys, "afile is a file", "--out")
    one_line_error(["calibrate", rig, "--out", tmp_path], capsys, "is a directory", "--out")
    one_line_error(["calibrate", rig, "--prior", "rig", "--export-log", f / "t.log"], capsys, "--export-log", "afile is a file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_read_only_location(rig, tmp_path, capsys):
    ro = tmp_path / "ro"
    if not mount_tmpfs(ro, "1m", ro=True):
        pytest.skip("cannot mount a read-only tmpfs here")
    try:
        one_line_error(["fuse", rig, "--out", ro / "o"], capsys, "--out", "read-only file system")
        one_line_error(["eval", rig, "--methods", "raw", "--out", ro / "rep"], capsys, "read-only file system")
    finally:
        subprocess.run(["umount", "-l", str(ro)], capture_output=True)


def test_synth_existing_out_refused_before_rendering(tmp_path, capsys):
    (tmp_path / "s").mkdir()
    t0 = time.perf_counter()
    one_line_error(["synth", tmp_path / "s", "--cams", "2", "--frames", "50"], capsys, "already exists", "--overwrite")
    assert time.perf_counter() - t0 < 5  # 50 frames were not rendered first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


# ---- 4. a full disk ----------------------------------------------------------------------------------------
def test_disk_full_during_fuse(rig, small_disk, frame_bytes, tmp_path, capsys, monkeypatch):
    if small_disk is None:  # simulated: the third frame's write fails with ENOSPC
        out, real_open, calls = tmp_path / "o", open, [0]

        def full_open(path, mode="r", *a, **k):
            f = real_open(path, mode, *a, **k)
            if "w" in mode and ".frame_" in str(path):
                calls[0] += 1
                if calls[0] == 3:
                    f.close()
                    raise OSError(errno.ENOSPC, "No space left on device")
            return f

        monkeypatch.setattr(ply, "open", full_open, raising=False)
    else:
        out = small_disk / "o"
        fill(small_disk, room=int(2.5 * frame_bytes))
    line = one_line_error(["fuse", rig, "--out", out, "--no-progress"], capsys, "no space left on device writing", "frame_000002.ply", "2 of 4 frames complete")
    assert sorted(p.name for p in out.glob("frame_*")) == ["frame_000000.ply", "frame_000001.ply"]
    no_leftovers(out)
    s = out / "summary.json"
    if s.exists():  # room was left for it: it says the run is incomplete
        doc = json.loads(s.read_text())
        assert doc["complete"] is False and doc["frames"] == 2 and "no space" in doc["stopped_by"]
    else:
        assert "no summary.json" in line


def test_disk_full_in_synth_calibrate_eval(rig, small_disk, capsys):
    if small_disk is None:
        pytest.skip("cannot mount a tmpfs here (the fuse case simulates ENOSPC instead)")
    fill(small_disk, room=300_000)  # the rig needs ~1 MB: synth runs out part way
    one_line_error(["synth", small_disk / "s", "--cams", "3", "--frames", "4", "--width", "160", "--height", "120"], capsys, "no space left on device writing", small_disk / "s")
    assert [p.name for p in small_disk.iterdir()] == ["filler"]  # no half rig, no temporary folder
    fill(small_disk)
    one_line_error(["calibrate", rig, "--prior", "rig", "--frames", "0:2", "--out", small_disk / "ex.json", "--no-progress"], capsys, "no space left on device writing", "ex.json")
    one_line_error(["eval", rig, "--methods", "raw", "--frames", "0:1", "--out", small_disk / "rep"], capsys, "no space left on device writing", small_disk / "rep")
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler", "rep"] and list((small_disk / "rep").iterdir()) == []


# ---- 5. signals ---------------------------------------------------------------------------------------------
def start_fuse(rig: Path, out: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "spark_cli.cli", "fuse", str(rig), "--out", str(out), "--no-progress", *extra],
                            env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.time()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout
        time.sleep(0.02)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_signals_stop_cleanly(long_rig, tmp_path, sig):
    out = tmp_path / "o"
    proc = start_fuse(long_rig, out)
    wait_for(out / "frame_000003.ply", proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"spark: interrupted ({sig.name}): ") and "frames complete" in lines[0], err
    no_leftovers(out)
    doc = json.loads((out / "summary.json").read_text())
    done = sorted(out.glob("frame_*.ply"))
    assert doc["complete"] is False and doc["stopped_by"] == f"signal {sig.name}" and doc["frames"] == len(done) >= 4
    assert f"{len(done)} of 300 frames complete" in lines[0]


def test_sigint_stops_a_run_started_with_sigint_ignored(long_rig, tmp_path):
    # a background job of a shell script (or a child of a runner) inherits SIGINT ignored: Python then raises nothing
    out = tmp_path / "o"
    proc = subprocess.Popen([sys.executable, "-m", "spark_cli.cli", "fuse", str(long_rig), "--out", str(out), "--no-progress"], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    wait_for(out / "frame_000003.ply", proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "spark: interrupted (SIGINT)" in err, err
    assert json.loads((out / "summary.json").read_text())["complete"] is False


def test_rerun_removes_stale_temp_files_of_its_own_naming(rig, tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    dead = subprocess.Popen(["true"])
    dead.wait()  # a pid whose process is gone: its temporary files are stale
    stale = out / f".frame_000001.ply.{HOST}-{dead.pid}.0badc0de.tmp"
    stale.write_bytes(b"ply\n half a frame")
    live = out / f".frame_000002.ply.{HOST}-{os.getpid()}.0badc0de.tmp"  # a process that still runs: not touched
    live.write_bytes(b"ply\n")
    legacy = out / ".frame_000003.ply.k2j4_x9q.tmp"  # an earlier version's mkstemp name, two hours old
    legacy.write_bytes(b"ply\n")
    os.utime(legacy, (time.time() - 7200, time.time() - 7200))
    foreign = out / "notes.txt"
    foreign.write_text("mine")
    code, _ = spark(["fuse", rig, "--out", out, "--resume", "--no-progress"], capsys)
    assert code == 0 and not stale.exists() and not legacy.exists() and live.exists() and foreign.read_text() == "mine"
    live.unlink()
    assert len(list(out.glob("frame_*.ply"))) == 4


# ---- 6. files that block -----------------------------------------------------------------------------------
def fifo_at(path: Path) -> Path:
    path.unlink(missing_ok=True)
    os.mkfifo(path)
    return path


@pytest.mark.parametrize("where", ["depth", "color", "config", "extrinsics", "rig.yaml"])
def test_fifo_is_refused_not_read(copy, tmp_path, where):
    root = copy()
    args = ["fuse", str(root), "--out", str(tmp_path / "o"), "--no-progress"]
    if where == "depth":
        p = fifo_at(root / "cam01" / "depth" / "000002.png")
    elif where == "color":
        p = fifo_at(root / "cam00" / "color" / "000001.png")
    elif where == "config":
        p = fifo_at(tmp_path / "c.yaml")
        args += ["--config", str(p)]
    elif where == "extrinsics":
        p = fifo_at(tmp_path / "ex.json")
        args += ["--extrinsics", str(p)]
    else:
        p = fifo_at(root / "rig.yaml")
    r = subprocess.run([sys.executable, "-m", "spark_cli.cli", *args], env=ENV, capture_output=True, text=True, timeout=120)  # a hang fails here
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and str(p) in lines[0] and "named pipe (FIFO), not a regular file" in lines[0], r.stderr
    assert not (tmp_path / "o").exists()


# ---- 7. broken ground truth --------------------------------------------------------------------------------
@pytest.mark.parametrize("what", ["scene", "dynamic", "poses"])
def test_truncated_ground_truth_is_an_error(copy, tmp_path, capsys, what):
    root = copy()
    p = {"scene": root / "gt" / "scene.ply", "dynamic": root / "gt" / "dynamic" / "000000.ply", "poses": root / "gt" / "poses.npz"}[what]
    data = p.read_bytes()
    p.write_bytes(data[: len(data) * 2 // 3])
    words = {"scene": "truncated mesh", "dynamic": "truncated mesh", "poses": "cannot read ground-truth poses"}[what]
    one_line_error(["eval", root, "--methods", "raw", "--frames", "0:1", "--out", tmp_path / "rep"], capsys, p, words)
    assert not (tmp_path / "rep" / "report.json").exists()


# ---- 8. misc -----------------------------------------------------------------------------------------------
def test_binary_rig_yaml(copy, capsys):
    root = copy()
    (root / "rig.yaml").write_bytes(bytes(range(256)) * 4)
    one_line_error(["info", root], capsys, root / "rig.yaml", "not UTF-8 text")


@pytest.mark.parametrize("spec,words", [
    ("0:4:0", ["--frames 0:4:0", "step", ">= 1"]),
    ("5:2", ["--frames 5:2 selects no frames", "starts at frame 5", "4 frames (0..3)"]),
    ("3:1", ["--frames 3:1 selects no frames", "start (3) is not before its end (1"]),
    ("a:b", ["--frames", "whole numbers"]),
])
def test_frame_ranges(rig, tmp_path, capsys, spec, words):
    one_line_error(["fuse", rig, "--frames", spec, "--out", tmp_path / "o"], capsys, *words)
    one_line_error(["eval", rig, "--methods", "raw", "--frames", spec, "--out", tmp_path / "r"], capsys, *words)
    assert not (tmp_path / "o").exists()


def test_sweep_cams_beyond_the_rig_says_so(rig, tmp_path, capsys):
    cfg = tmp_path / "fast.yaml"
    cfg.write_text("eval:\n  warmup: 0\n  sweep_frames: 1\n")
    code, lines = spark(["eval", rig, "--methods", "raw", "--frames", "0:1", "--sweep-cams", "1,99", "--config", cfg, "--out", tmp_path / "r"], capsys)
    assert code == 0
    notes = [ln for ln in lines if ln.startswith("spark: note:")]
    assert notes == [f"spark: note: --sweep-cams: 99 dropped: {rig} has 3 evaluated cameras"], lines
    assert json.loads((tmp_path / "r" / "report.json").read_text())["rigs"][0]["sweep"]["skipped"] == [99]


def test_usage_errors_are_one_line(rig, capsys):
    one_line_error(["fuse", rig, "--voxel", "abc"], capsys, "--voxel", "'abc' is not a valid float", "spark fuse -h")
    one_line_error(["fuse", rig, "--workers", "2"], capsys, "--workers", "only apply to --engine ray")


# ---- 9. output modes ---------------------------------------------------------------------------------------
def test_outputs_get_umask_modes(rig, tmp_path, capsys):
    old = os.umask(0o022)
    try:
        assert spark(["fuse", rig, "--out", tmp_path / "o", "--no-progress", "--frames", "0:1"], capsys)[0] == 0
        assert spark(["synth", tmp_path / "s", "--cams", "1", "--frames", "1", "--width", "32", "--height", "24"], capsys)[0] == 0
        ex = tmp_path / "ex.json"
        save_extrinsics(Extrinsics(["a"], np.eye(4)[None]), ex)
    finally:
        os.umask(old)
    mode = lambda p: stat.S_IMODE(p.stat().st_mode)  # noqa: E731
    for p in [tmp_path / "o" / "frame_000000.ply", tmp_path / "o" / "summary.json", tmp_path / "s" / "rig.yaml", ex]:
        assert mode(p) == 0o644, (p, oct(mode(p)))
    assert mode(tmp_path / "s") == 0o755 and mode(tmp_path / "s" / "cam00" / "depth") == 0o755


# ---- 10. the account of a failed run ------------------------------------------------------------------------
def test_failed_run_writes_incomplete_summary(copy, tmp_path, capsys):
    root = copy()
    bad = root / "cam02" / "depth" / "000002.png"
    bad.write_bytes(bad.read_bytes()[:-200])  # truncated: found when frame 2 is decoded
    out = tmp_path / "o"
    one_line_error(["fuse", root, "--out", out, "--no-progress"], capsys, bad, "truncated depth image", "2 of 4 frames complete", "summary.json marked incomplete", "--resume")
    doc = json.loads((out / "summary.json").read_text())
    assert doc["complete"] is False and doc["frames"] == 2 and doc["frames_requested"] == 4 and "truncated" in doc["stopped_by"]
    no_leftovers(out)


# ---- 11. fuse.compile = auto -------------------------------------------------------------------------------
def cams(n: int, w: int, h: int) -> list[CameraSpec]:
    return [CameraSpec(f"c{i}", w, h, Intrinsics(w, w, w / 2, h / 2)) for i in range(n)]


def test_compile_auto_weighs_pixels_cameras_frames():
    # The case of the issue: 20 frames of 3 x 160x120 ran at 5 FPS compiled against ~80 eager.
    assert not compile_pays_off(cams(3, 160, 120), 20, cached=False)
    assert not compile_pays_off(cams(3, 160, 120), 20, cached=True)
    assert compile_pays_off(cams(8, 640, 480), 1000, cached=False)
    # In between, a warm inductor cache decides (compiling again costs a fraction of the first time).
    n = next(f for f in range(1, 10**6) if compile_pays_off(cams(8, 640, 480), f, cached=True))
    assert not compile_pays_off(cams(8, 640, 480), n, cached=False)


# ---- the writer under kill -9 ------------------------------------------------------------------------------
@pytest.mark.slow
def test_kill_9_never_leaves_a_truncated_ply(long_rig, tmp_path):
    """kill -9 at random moments of a fuse run, 10 times (each try resumes the last): every file under a final
    name is complete and byte-identical to an uninterrupted run's; the last resume leaves no temporary file."""
    ref = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "spark_cli.cli", "fuse", str(long_rig), "--frames", "0:40", "--out", str(ref), "--no-progress"], env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    expect = {p.name: p.read_bytes() for p in ref.glob("frame_*.ply")}
    out = tmp_path / "o"
    rng = random.Random(7)
    for i in range(10):
        proc = start_fuse(long_rig, out, "--frames", "0:40", *(["--resume"] if i else []))
        time.sleep(rng.uniform(0.5, 4.0))  # start-up, mid-frame, mid-write: wherever it lands
        proc.kill()
        proc.communicate()
        for p in out.glob("frame_*.ply"):
            assert p.read_bytes() == expect[p.name], p  # complete: never a cut file under its final name
    r = subprocess.run([sys.executable, "-m", "spark_cli.cli", "fuse", str(long_rig), "--frames", "0:40", "--out", str(out), "--no-progress", "--resume"], env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert {p.name: p.read_bytes() for p in out.glob("frame_*.ply")} == expect
    assert temp_files(out) == []
    assert json.loads((out / "summary.json").read_text())["frames"] == 40


def test_spark_error_add_keeps_the_path():
    e = SparkError("bad", "x.png").add("3 of 9 frames complete")
    assert str(e) == "x.png: bad; 3 of 9 frames complete"
