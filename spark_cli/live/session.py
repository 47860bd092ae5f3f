"""`spark run`: one process, one pass over a rig (finished, or being written with --follow): source -> LiveLoop ->
outputs, with a clean stop on SIGINT / SIGTERM / idle timeout (every frame handed to the writer is written whole,
then OUT/extrinsics.json and OUT/summary.json). Returns the summary."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from spark_cli.config import SparkConfig, config_to_dict
from spark_cli.errors import SparkError
from spark_cli.io.atomic import atomic_file
from spark_cli.io.extrinsics import load_extrinsics, save_extrinsics
from spark_cli.io.outputs import claim_output_dir, stream_names
from spark_cli.live.loop import LiveLoop
from spark_cli.live.outputs import FORMATS, LiveOutputs
from spark_cli.live.source import FrameSource
from spark_cli.live.threads import ahead, overlap_on
from spark_cli.live.tracker import GmacTracker

STAGES = ("decode", "gmac", "filter", "fuse", "write", "rerun", "idle")
# What a run writes in OUT: --overwrite removes exactly these; anything else there is never touched.
OWNED = stream_names("extrinsics.json", "summary.json")


class Stop(threading.Event):
    """Set to end the run cleanly; `signal` names what set it (None: nothing did)."""

    signal: str | None = None


@contextlib.contextmanager
def stop_on_signals(stop: Stop, echo):
    """SIGINT / SIGTERM set `stop` (the loop ends after the frame in progress); a second one acts as usual."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum, _frame):
        stop.set()
        stop.signal = signal.Signals(signum).name
        echo(f"spark run: {stop.signal} received, finishing the frame in progress (again to abort)")
        for s, h in old.items():
            signal.signal(s, h)

    for s in old:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _start_poses(path, ids: list[str], first: int) -> np.ndarray:
    ex = load_extrinsics(path)
    try:
        return ex.at(first, ids)
    except SparkError as e:
        raise SparkError(e.message, path) from None


def run_live(rig, cfg: SparkConfig, cams=None, frames: slice | None = None, extrinsics=None, follow: bool = False,
             out_dir=None, rerun_path=None, viewer: bool = False, progress: bool = True, echo=print, frame_filter=None,
             overwrite: bool = False) -> dict:
    if cfg.fuse.format not in FORMATS:
        raise SparkError(f"fuse.format must be one of {', '.join(FORMATS)}, got {cfg.fuse.format!r}", "--format")
    rig = Path(rig)
    out_dir = Path(out_dir) if out_dir else rig / "live"
    # A live run is a stream from its first frame (the tracker's state): it does not resume, it starts again.
    claim_output_dir(out_dir, OWNED, overwrite=overwrite, can_resume=False)
    stop = Stop()
    wall0 = time.perf_counter()
    with stop_on_signals(stop, echo):
        source = FrameSource(rig, cams=cams, frames=frames, follow=follow, cfg=cfg.live, threads=cfg.reader.threads, stop=stop)
        spec = source.rig
        first = 0 if frames is None or frames.start is None else frames.start
        start_poses = None if extrinsics is None else _start_poses(extrinsics, spec.ids, first)
        tracker = GmacTracker(spec, cfg.calib, start_poses, str(extrinsics) if extrinsics else "")
        loop = LiveLoop(spec, cfg, tracker, frame_filter, expected_frames=source.total)
        source.gate = loop.quiet.wait
        rr_log = None
        if rerun_path or viewer:
            from spark_cli.io.rerun_log import RerunLog

            rr_log = RerunLog(spec.cameras, rerun_path, viewer=viewer, name=f"spark-run-{spec.name}", echo=echo, every=cfg.live.rerun_every)
        outputs = LiveOutputs(out_dir, cfg.fuse.format, rr_log, echo=lambda s: tqdm.write(s) if progress else echo(s),
                              max_pending=max(1, cfg.reader.prefetch), gate=loop.quiet.wait)
        bar = tqdm(total=source.total, desc="spark run", unit="frame", disable=not progress)
        idle = 0.0
        t_wait = time.perf_counter()
        first_out = None

        source_wait = [0.0]  # seconds spent waiting for the source (arrival, decoding)

        def prepared():
            """Tracked and filtered frames in order (on their own thread with live.overlap)."""
            frames = iter(source)
            while True:
                t0 = time.perf_counter()
                arrival = next(frames, None)
                source_wait[0] += time.perf_counter() - t0
                if arrival is None:
                    break
                loop.quiet.wait()  # like the decoding: not beside a multi-threaded fusion region
                yield from loop.prepare(arrival)
                if stop.is_set():
                    break
            yield from loop.prepare_rest()

        loop.overlapped = overlap_on(cfg.live.overlap)
        try:
            # The main thread fuses; with live.overlap the GMAC step and the filter of frame t+1 run meanwhile on
            # their own thread (the compiled kernels release the GIL), each stage still in frame order.
            for x in ahead(prepared(), depth=1, name="spark-track") if loop.overlapped else prepared():
                idle += time.perf_counter() - t_wait  # overlapped: fusion waiting for the next tracked frame
                outputs.note(source.pop_events())
                r = loop.fuse(x)
                outputs.submit(r, source.newest if follow else None)
                first_out = first_out or (time.perf_counter(), len(outputs.frames))  # after it: steady state
                bar.update(1)
                bar.set_postfix(lag=outputs.results[-1]["lag"], points=len(r.cloud), threads=r.threads)
                t_wait = time.perf_counter()
            outputs.note(source.pop_events())
            if not loop.overlapped:  # the loop above also ran the tracking: idle is the wait for the source
                idle = source_wait[0]
        finally:
            bar.close()
            outputs.close()  # every submitted frame is on disk (or the writer's error is raised)
    wall = time.perf_counter() - wall0
    if not outputs.frames:
        raise SparkError(f"no frame was processed ({source.end_reason or 'empty'})", rig)
    series = np.stack(outputs.series)
    ex = tracker.extrinsics(outputs.frames, series)
    ex_path = out_dir / "extrinsics.json"
    save_extrinsics(ex, ex_path)
    summary = _summary(rig, spec, cfg, loop, outputs, source, stop, wall, idle, first_out, ex_path, rerun_path, extrinsics)
    with atomic_file(out_dir / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1))
    return summary


def _summary(rig, spec, cfg, loop, outputs, source, stop, wall, idle, first_out, ex_path, rerun_path, extrinsics) -> dict:
    res = outputs.results
    n = len(res)
    stage = {k: float(sum(r.get(f"{k}_s", 0.0) for r in res)) for k in ("decode", "gmac", "filter", "fuse")}
    skip = first_out[1] if first_out is not None else 0  # the first batch: the tracker's start frames, compiling
    steady_stage = {k: float(sum(r.get(f"{k}_s", 0.0) for r in res[skip:])) for k in ("decode", "gmac", "filter", "fuse")}
    stage["write"] = float(outputs.writer.busy_seconds)
    stage["rerun"] = float(outputs.rr_writer.busy_seconds) if outputs.rr_writer is not None else 0.0
    stage["idle"] = float(idle)
    lat = outputs.latencies()
    last = max(outputs.written.values()) if outputs.written else None
    steady = None
    if first_out is not None and last is not None and n - first_out[1] >= 2:
        steady = float((n - first_out[1]) / max(last - first_out[0], 1e-9))
    reason = f"stopped by {stop.signal}" if stop.signal else (source.end_reason or "end of the rig")
    return {
        "frames": n,
        "first_frame": int(outputs.frames[0]),
        "last_frame": int(outputs.frames[-1]),
        "cameras": len(loop.tracker.ids),
        "camera_ids": list(loop.tracker.ids),
        "failed": loop.tracker.report.get("failed", {}),
        "events": [e["detail"] for e in outputs.events],
        "ended": reason,
        "follow": bool(source.follow),
        "mean_points_per_frame": float(np.mean([r["points"] for r in res])),
        "mean_views_per_point": float(np.mean([r["views"] for r in res])),
        "end_to_end_fps": float(n / max(wall, 1e-9)),
        "steady_fps": steady,  # frames after the first output batch / their wall time (without start-up and compiling)
        "wall_seconds": float(wall),
        "start_seconds": float(loop.start_seconds),  # the tracker's start (calibration from nothing / refinement)
        "stage_seconds": stage,  # wall seconds per stage; decode, write and rerun run on their own threads (overlapped)
        "steady_frames": n - skip,
        "steady_stage_seconds": steady_stage,  # the same over the frames that steady_fps counts (write/rerun/idle: whole run)
        "overlap": bool(loop.overlapped),  # live.overlap: tracking (GMAC + filter) on its own thread, beside fusion
        "fuse_threads": {str(k): sum(1 for r in res if r["threads"] == k) for k in sorted({r["threads"] for r in res})},
        "lag_frames": None if not source.follow else {"max": int(max(r["lag"] for r in res)), "mean": float(np.mean([r["lag"] for r in res]))},
        "latency_ms": None if not len(lat) else {"p50": float(1000 * np.percentile(lat, 50)), "p95": float(1000 * np.percentile(lat, 95)),
                                                  "max": float(1000 * lat.max())},
        "load_average_1min": float(os.getloadavg()[0]),
        "device": str(loop.fuser.device) if loop.fuser is not None else "",
        "compiled": bool(loop.fuser.compiled) if loop.fuser is not None else False,
        "format": cfg.fuse.format,
        "extrinsics": str(ex_path),
        "start_extrinsics": str(extrinsics) if extrinsics else None,
        "rerun": str(rerun_path) if rerun_path else None,
        "rig": str(rig),
        "config": config_to_dict(cfg),
    }
