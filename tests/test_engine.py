"""Beyond one machine and one sitting: `--resume` after kill -9, the OUT policy, and `--engine ray` (a local Ray
cluster of 2 CPUs, loopback only) for fuse and eval: byte-identical to in-process, and a worker killed with -9
mid-run costs nothing but time. The byte comparisons against `reference` run --stateless: frame t of the long rig
fuses to reference[t % 4] only without the temporal stage's history (tests/test_temporal.py checks that chunked
and resumed temporal runs equal an uninterrupted one); the eval comparison runs SPARK with its temporal stage."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from spark_cli.cli import main
from spark_cli.config import SparkConfig, SynthConfig
from spark_cli.io.atomic import temp_files
from spark_cli.io.manifest import MANIFEST
from spark_cli.io.ply import read_ply
from spark_cli.pipeline import FusePipeline
from spark_cli.rig.repeat import repeat_rig

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
RENDERED = 4  # frames rendered; longer rigs repeat them (frame t fuses statelessly to the same bytes as frame t % 4)


def stateless() -> SparkConfig:
    cfg = SparkConfig()
    cfg.temporal.stateless = True
    return cfg


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> Path:
    from spark_cli.synth import generate

    out = tmp_path_factory.mktemp("engine") / "rig"
    return generate(out, SynthConfig(scene="dynamic", cams=3, frames=RENDERED, width=160, height=120, noise="kinect", seed=9), progress=False)


@pytest.fixture(scope="module")
def long_rig(rig, tmp_path_factory) -> Path:
    return repeat_rig(rig, tmp_path_factory.mktemp("long") / "rig", 200)


@pytest.fixture(scope="module")
def reference(rig, tmp_path_factory) -> dict[int, bytes]:
    """The in-process bytes of each rendered frame."""
    out = tmp_path_factory.mktemp("ref") / "o"
    FusePipeline(rig, stateless(), out_dir=out).run(progress=False)
    return {t: (out / f"frame_{t:06d}.ply").read_bytes() for t in range(RENDERED)}


def frames_once(out: Path, n: int, reference: dict[int, bytes]) -> None:
    """Frames 0..n-1 each present once, complete and identical to the in-process bytes; the manifest records
    each exactly once; no temporary file."""
    files = sorted(out.glob("frame_*.ply"))
    assert [p.name for p in files] == [f"frame_{t:06d}.ply" for t in range(n)]
    for t, p in enumerate(files):
        assert p.read_bytes() == reference[t % RENDERED], p
        read_ply(p)
    recorded = []
    for line in (out / MANIFEST).read_text().splitlines()[1:]:
        try:
            recorded.append(json.loads(line)["frame"])
        except json.JSONDecodeError:  # a line torn by kill -9: the manifest reader skips it too
            continue
    assert sorted(recorded) == list(range(n))
    assert temp_files(out) == []


# ---- the OUT policy ----------------------------------------------------------------------------------------
def test_existing_out_needs_resume_or_overwrite(rig, tmp_path, capsys):
    out = tmp_path / "o"
    main(["fuse", str(rig), "--out", str(out), "--frames", "0:2", "--no-progress"])
    capsys.readouterr()
    (out / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit) as e:
        main(["fuse", str(rig), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and str(out) in err[0] and "--resume" in err[0] and "--overwrite" in err[0]
    with pytest.raises(SystemExit) as e:  # other settings: resuming would mix two kinds of frames
        main(["fuse", str(rig), "--out", str(out), "--voxel", "0.01", "--resume", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and "other settings" in err[0] and "fuse.voxel 0.0 -> 0.01" in err[0]
    with pytest.raises(SystemExit) as e:
        main(["fuse", str(rig), "--out", str(out), "--resume", "--overwrite"])
    assert e.value.code == 2 and "exclude each other" in capsys.readouterr().err
    main(["fuse", str(rig), "--out", str(out), "--voxel", "0.01", "--overwrite", "--no-progress"])
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == RENDERED and s["resumed_frames"] == 0 and s["config"]["fuse"]["voxel"] == 0.01
    assert (out / "notes.txt").read_text() == "keep me"  # --overwrite removes only what fuse wrote


def test_resume_after_kill_9_is_identical_to_an_uninterrupted_run(long_rig, reference, tmp_path):
    out = tmp_path / "o"
    args = [sys.executable, "-m", "spark_cli.cli", "fuse", str(long_rig), "--out", str(out), "--frames", "0:60", "--no-progress", "--stateless"]
    proc = subprocess.Popen(args, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.time()
    while not (out / "frame_000009.ply").exists():
        assert proc.poll() is None and time.time() - t0 < 120
        time.sleep(0.01)
    proc.kill()
    proc.communicate()
    done = len(list(out.glob("frame_*.ply")))
    assert 10 <= done < 60
    r = subprocess.run([*args, "--resume"], env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    frames_once(out, 60, reference)
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] and s["frames"] == 60 and s["resumed_frames"] >= done and s["first_frame"] == 0 and s["last_frame"] == 59


# ---- Ray -----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray instance with 2 CPUs for this module (start-up is slow on a shared 2-core machine: once)."""
    from spark_cli.engine.ray_engine import LOOPBACK_SWITCH

    os.environ.setdefault(LOOPBACK_SWITCH, "0")  # before ray is imported: the cluster stays on 127.0.0.1
    ray = pytest.importorskip("ray")
    import logging

    os.environ["PYTHONPATH"] = ENV["PYTHONPATH"]  # the workers import this checkout
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
    assert ray.nodes()[0]["NodeManagerAddress"] == "127.0.0.1"
    yield ray
    ray.shutdown()


def test_ray_fuse_is_byte_identical_and_collect_too(ray_cluster, long_rig, reference, tmp_path):
    from spark_cli.engine.ray_engine import RayEngine

    for collect in (False, True):
        out = tmp_path / f"o{int(collect)}"
        with RayEngine(workers=2, chunk=3, collect=collect) as eng:
            s = FusePipeline(long_rig, stateless(), frames=slice(0, 12), out_dir=out).run(progress=False, engine=eng)
        frames_once(out, 12, reference)
        assert s["engine"] == "ray" and s["workers"] == 2 and s["collect"] is collect and s["complete"]
        assert sum(w["frames"] for w in s["per_worker"].values()) == 12 and all(w["fps"] > 0 for w in s["per_worker"].values())


def test_ray_worker_killed_mid_run(ray_cluster, long_rig, reference, tmp_path):
    """kill -9 of a worker process while it fuses: Ray retries its chunk, the run completes, every frame once."""
    from spark_cli.engine.ray_engine import RayEngine

    out = tmp_path / "o"
    killed: list[int] = []

    def killer():
        t0 = time.time()
        while not (out / "frame_000004.ply").exists() and time.time() - t0 < 120:
            time.sleep(0.02)
        for pid in os.listdir("/proc"):
            if pid.isdigit():
                try:
                    title = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0]
                except OSError:
                    continue
                if title.startswith(b"ray::fuse_chunk"):  # a worker while it runs a chunk
                    os.kill(int(pid), signal.SIGKILL)
                    killed.append(int(pid))
                    return

    th = threading.Thread(target=killer)
    th.start()
    with RayEngine(workers=2, chunk=4) as eng:
        s = FusePipeline(long_rig, stateless(), frames=slice(0, 60), out_dir=out).run(progress=False, engine=eng)
    th.join()
    assert killed, "no worker was running a chunk to kill"
    frames_once(out, 60, reference)
    assert s["complete"] and s["frames"] == 60 and sum(w["frames"] for w in s["per_worker"].values()) == 60


def test_ray_eval_matches_in_process(ray_cluster, rig, tmp_path):
    from spark_cli.engine.ray_engine import RayEngine
    from spark_cli.metrics.evaluate import evaluate

    cfg = SparkConfig()
    cfg.eval.warmup = 0
    local = evaluate([rig], cfg, tmp_path / "a", methods="spark,raw", progress=False)
    with RayEngine(workers=2, chunk=1) as eng:  # 4 chunks: 3 of them start one frame early for E_temp
        dist = evaluate([rig], cfg, tmp_path / "b", methods="spark,raw", progress=False, engine=eng)
    a, b = local["rigs"][0]["methods"], dist["rigs"][0]["methods"]
    for m in ("spark", "raw"):
        timing = {"compute_s", "read_s"}
        assert {k: v for k, v in a[m]["per_frame"].items() if k not in timing} == {k: v for k, v in b[m]["per_frame"].items() if k not in timing}
        for k in ("e_geom_mm2", "e_temp_mm2", "acc_median_mm", "completeness", "outlier_rate", "frames"):
            assert a[m][k] == b[m][k], (m, k)
        assert len(b[m]["per_frame"]["e_temp_mm2"]) == RENDERED - 1
    assert dist["engine"]["engine"] == "ray" and dist["engine"]["workers"] == 2


def test_resume_after_a_torn_manifest_line_and_an_unrecorded_frame(rig, reference, tmp_path):
    """kill -9 can cut the manifest's last line, or land between a frame's rename and its line."""
    out = tmp_path / "o"
    FusePipeline(rig, stateless(), out_dir=out).run(progress=False)
    lines = (out / MANIFEST).read_text().splitlines(keepends=True)
    (out / MANIFEST).write_text("".join(lines[:-2]) + lines[-2][: len(lines[-2]) // 2])  # frame 2's line torn, frame 3's gone
    (out / "frame_000002.ply").unlink()  # frame 2 was never renamed; frame 3 was, but not recorded
    s = FusePipeline(rig, stateless(), out_dir=out).run(progress=False, resume=True)
    frames_once(out, RENDERED, reference)
    assert s["frames"] == RENDERED and s["resumed_frames"] == 3 and s["per_worker"]["in-process"]["frames"] == 1


def test_cli_ray_resumes_an_in_process_run(ray_cluster, long_rig, reference, tmp_path, capsys):
    """`--resume` works across engines: frames 0..5 in process, then `--engine ray` fuses only 6..11."""
    out = tmp_path / "o"
    main(["fuse", str(long_rig), "--frames", "0:6", "--out", str(out), "--no-progress", "--stateless"])
    main(["fuse", str(long_rig), "--frames", "0:12", "--out", str(out), "--resume", "--engine", "ray", "--workers", "2", "--chunk", "2", "--no-progress", "--stateless"])
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "fused 12 frames (6 kept from the earlier run)" in line and "(ray, 2 worker(s))" in line
    frames_once(out, 12, reference)
    s = json.loads((out / "summary.json").read_text())
    assert s["resumed_frames"] == 6 and sum(w["frames"] for w in s["per_worker"].values()) == 6 and s["chunk"] == 2
