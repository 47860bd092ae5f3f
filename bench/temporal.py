"""Benchmark: the temporal stage (issue 16) against stateless SPARK and the raw merge on dynamic scenes.

    PYTHONPATH=. .venv/bin/python bench/temporal.py                                   # 8 cams VGA, seeds 11,12,13 (reporting)
    PYTHONPATH=. .venv/bin/python bench/temporal.py --size 320x240 --frames 12 --seeds 1   # while developing
    PYTHONPATH=. .venv/bin/python bench/temporal.py --timing-only --compile --baseline /tmp/temporal_main.py  # speed only, vs main

Rigs: `spark synth --scene dynamic` (a walking person, a swinging arm, a sliding box; Kinect v1 noise) per seed,
with camera 3 bumped at --bump-frame (2 deg, 5 cm). Every method fuses with the exact per-frame poses, given as
the per-frame extrinsics series `spark calibrate --online` writes, with GMAC's `moved` event at the bump (what the
online calibration reports; the stage resets that camera). Scored by `spark eval`'s code (metrics/evaluate.py):

* E_temp on static points (as `spark eval`: partner within 2 cm, outside 3 cm of the gt dynamic mesh at t, t+1);
* moving objects: the median distance of their points to the current frame's gt (metrics/lag.py) - a filter
  that lags or leaves ghosts shows here; target within 5 % of stateless SPARK;
* static accuracy: the median distance of the other points to the gt surface;
* frames to recover after the bump: the first k such that from bump + k on every frame's outlier rate (> 2 cm
  from gt) is at most stateless SPARK's + 0.1 % and its static accuracy at most stateless's;
* stage time: TemporalStage.step against FuseFlow.fuse_frame on the same frames, one thread, thread CPU time,
  median per frame (eager, and with --compile both compiled, as `spark fuse` runs long sequences); --baseline
  FILE times another version of fusion/temporal.py alongside (`git show main:spark_cli/fusion/temporal.py`).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from spark_cli.config import SparkConfig, SynthConfig  # noqa: E402
from spark_cli.fusion.fuseflow import FuseFlow  # noqa: E402
from spark_cli.fusion.temporal import TemporalStage  # noqa: E402
from spark_cli.io.extrinsics import Extrinsics, save_extrinsics  # noqa: E402
from spark_cli.metrics.evaluate import evaluate  # noqa: E402
from spark_cli.rig.groundtruth import GroundTruth  # noqa: E402
from spark_cli.rig.reader import Frame, RigReader  # noqa: E402

BUMP_CAM = 3
METHODS = ("spark", "spark-stateless", "raw")


def rig_for(root: Path, seed: int, a) -> Path:
    w, h = (int(x) for x in a.size.split("x"))
    out = root / f"dynamic{a.cams}-{a.size}-f{a.frames}-s{seed}"
    if not (out / "rig.yaml").is_file():
        from spark_cli.synth import generate

        bump = f"{BUMP_CAM}@{a.bump_frame}:2deg,5cm" if a.bump_frame else ""
        generate(out, SynthConfig(scene="dynamic", cams=a.cams, frames=a.frames, width=w, height=h, noise="kinect", seed=seed, bump=bump), progress=False)
    return out


def gt_series(rig: Path, bump_frame: int) -> Path:
    """The gt poses as a per-frame extrinsics series, with GMAC's `moved` event at the bump."""
    gt = GroundTruth(rig)
    ids = gt.cam_ids
    series = gt.poses(ids)
    events = [{"frame": bump_frame, "camera": ids[BUMP_CAM], "event": "moved"}] if bump_frame else []
    path = rig / "gt_series.json"
    save_extrinsics(Extrinsics(ids, series[-1], list(range(len(series))), series, {"events": events}), path)
    return path


def recovery(spark: dict, plain: dict, bump: int) -> int | None:
    """Frames after the bump until spark stays on the surface as well as stateless SPARK (module docstring)."""
    o_s, o_p = spark["outlier_rate"], plain["outlier_rate"]
    a_s, a_p = spark["static_acc_median_mm"], plain["static_acc_median_mm"]
    n = len(o_s)
    ok = [o_s[f] <= o_p[f] + 0.001 and a_s[f] <= a_p[f] for f in range(n)]
    for k in range(n - bump):
        if all(ok[bump + k :]):
            return k
    return None


def load_baseline(path: str):
    """TemporalStage of another version of spark_cli/fusion/temporal.py (e.g. `git show main:...` into a file),
    timed side by side with this one."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("temporal_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.TemporalStage


def stage_time(rig: Path, frames: int, compiled: bool, baseline: str | None = None) -> dict:
    """Median thread CPU seconds per frame of the temporal stage and of fusion (fed the stage's output), one
    thread, interleaved frame by frame (the machine is shared: thread time, not wall time, and both under the same
    load); with `baseline`, that version's stage too, on the same frames. Positions start at temporal.restart, so
    both estimators run as in the steady state."""
    torch.set_num_threads(1)
    cfg = SparkConfig()
    cfg.fuse.compile = "on" if compiled else "off"
    cfg.fuse.threads = 1
    reader = RigReader(rig)
    poses = np.stack([c.T_world_cam for c in reader.cameras])
    ff = FuseFlow(cfg.fuse, reader.cameras, "cpu")
    stages = {"stage": TemporalStage(cfg.temporal, cfg.fuse, "cpu", compiled=compiled)}
    if baseline:
        stages["baseline"] = load_baseline(baseline)(cfg.temporal, cfg.fuse, "cpu", compiled=compiled)
    times: dict[str, list] = {k: [] for k in (*stages, "fusion")}
    h = cfg.temporal.restart
    for p in range(min(frames, len(reader))):
        f = reader[p]
        out = {}
        for k, st in stages.items() if p % 2 else reversed(stages.items()):  # alternate the order
            t0 = time.thread_time()
            out[k] = st.step(h + p, f.depth)
            times[k].append(time.thread_time() - t0)
        if "baseline" in out and not all(np.array_equal(a, b) for a, b in zip(out["stage"], out["baseline"])):
            print(f"note: frame {p}: the baseline's output differs from this version's")
        t0 = time.thread_time()
        ff.fuse_frame(Frame(f.index, f.timestamp, f.cameras, f.color, out["stage"], f.camera_times), poses)
        times["fusion"].append(time.thread_time() - t0)
    med = {k: statistics.median(v[2:]) for k, v in times.items()}  # the first frames compile / allocate
    res = {"compiled": compiled, "frames": len(times["fusion"]) - 2, "fusion_ms": 1000 * med["fusion"]}
    for k in stages:
        res[f"{k}_ms"], res["share" if k == "stage" else f"{k}_share"] = 1000 * med[k], med[k] / med["fusion"]
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(REPO / "out" / "bench" / "temporal"))
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--cams", type=int, default=8)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--seeds", default="11,12,13")
    ap.add_argument("--bump-frame", type=int, default=10)
    ap.add_argument("--timing-frames", type=int, default=8)
    ap.add_argument("--compile", action="store_true", help="also time the stage and fusion compiled")
    ap.add_argument("--baseline", help="another version's spark_cli/fusion/temporal.py, timed side by side")
    ap.add_argument("--timing-only", action="store_true", help="skip the quality runs")
    a = ap.parse_args()
    root = Path(a.root)
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in () if a.timing_only else (int(s) for s in a.seeds.split(",")):
        rig = rig_for(root, seed, a)
        cfg = SparkConfig()
        cfg.eval.warmup = 1
        t0 = time.perf_counter()
        rep = evaluate([rig], cfg, root / f"eval-s{seed}", methods=",".join(METHODS), extrinsics=gt_series(rig, a.bump_frame), progress=False)
        m = rep["rigs"][0]["methods"]
        row = {"seed": seed, "seconds": time.perf_counter() - t0}
        for k in METHODS:
            row[k] = {x: m[k][x] for x in ("e_temp_mm2", "lag_mm", "static_acc_median_mm", "acc_median_mm", "outlier_rate", "f_1cm", "fps_compute")}
        row["recover_frames"] = recovery(m["spark"]["per_frame"], m["spark-stateless"]["per_frame"], a.bump_frame) if a.bump_frame else None
        rows.append(row)
        print(json.dumps(row), flush=True)
    rig = rig_for(root, int(a.seeds.split(",")[0]), a)
    timing = [stage_time(rig, a.timing_frames, c, a.baseline) for c in ((False, True) if a.compile else (False,))]
    res = {"args": vars(a), "rows": rows, "timing": timing}
    (root / ("timing.json" if a.timing_only else "results.json")).write_text(json.dumps(res, indent=1))
    print_table(res)


def print_table(res: dict) -> None:
    if res["rows"]:
        print("\n| seed | E_temp raw / stateless / spark (mm²) | spark / raw | spark / stateless | moving: stateless / spark (mm) | ratio | static acc: raw / stateless / spark (mm) | recover (frames) |")
        print("|---|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        e = [r[k]["e_temp_mm2"] for k in ("raw", "spark-stateless", "spark")]
        lag = [r[k]["lag_mm"] for k in ("spark-stateless", "spark")]
        acc = [r[k]["static_acc_median_mm"] for k in ("raw", "spark-stateless", "spark")]
        print(f"| {r['seed']} | {e[0]:.2f} / {e[1]:.2f} / {e[2]:.2f} | {e[2] / e[0]:.3f} | {e[2] / e[1]:.3f} | {lag[0]:.3f} / {lag[1]:.3f} | {lag[1] / lag[0]:.3f} | "
              f"{acc[0]:.2f} / {acc[1]:.2f} / {acc[2]:.2f} | {r['recover_frames']} |")
    for t in res["timing"]:
        base = f"; baseline {t['baseline_ms']:.1f} ms: {100 * t['baseline_share']:.1f} %" if "baseline_ms" in t else ""
        print(f"{'compiled' if t['compiled'] else 'eager'}, thread CPU, median of {t['frames']} frames: stage {t['stage_ms']:.1f} ms per frame vs fusion {t['fusion_ms']:.1f} ms: "
              f"{100 * t['share']:.1f} %{base}")


if __name__ == "__main__":
    main()
