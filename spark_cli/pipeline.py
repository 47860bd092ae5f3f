"""FusePipeline: rig directory -> FUSE-Flow per frame -> DIR/frame_NNNNNN.ply (+ summary.json), as a stream.

In process (default): frames are decoded ahead by RigReader.stream (prefetch), denoised by the temporal stage
(fusion/temporal.py, unless temporal.stateless; on its own thread one frame ahead where a core is free, live.overlap),
fused one at a time and handed to a writer thread, so reading, compute and disk I/O overlap. With an engine from
spark_cli.engine (Ray), chunks of frames are fused by tasks that each rebuild this pipeline in their worker
(`fuse_chunk`); the temporal stage's output at a frame depends only on a bounded run of frames before it, which
a chunk (or --resume) steps over first (depth only), so every engine writes the same bytes. Either way memory stays flat for any length: the run keeps running sums, never per-frame lists.

Every frame file is written atomically and then recorded in OUT/manifest.jsonl, so `--resume` skips exactly the
frames that are complete; a run that stops (error, disk full, signal) writes summary.json marked incomplete and
says in its error line how many frames are done.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from tqdm import tqdm

from spark_cli.config import SparkConfig, config_to_dict
from spark_cli.errors import Interrupted, SparkError
from spark_cli.fusion.cloud import FusedCloud
from spark_cli.fusion.fuseflow import FuseFlow, auto_threads
from spark_cli.fusion.temporal import TemporalStage, depth_frame, moved_events, pose_jumped
from spark_cli.io.atomic import atomic_file, remove_stale_temps
from spark_cli.io.extrinsics import load_extrinsics
from spark_cli.io.manifest import MANIFEST, FrameManifest, file_size
from spark_cli.io.outputs import claim_output_dir, stream_names
from spark_cli.io.ply import cloud_parts, read_cloud, write_bytes
from spark_cli.io.writer import AsyncWriter
from spark_cli.live.threads import FreeCores, ThreadGovernor, ahead, cores, overlap_on
from spark_cli.rig.format import RIG_FILE, frame_name
from spark_cli.rig.reader import Frame, RigReader

FORMATS = ("ply", "npz")
# What a fuse run writes into OUT (and --overwrite removes; nothing else there is touched).
OWNED = stream_names("summary.json", MANIFEST)
# fuse.compile = auto (docs/performance.md "compile: auto", bench/compile_auto.py): compile when the seconds it
# saves, (eager - compiled) per megapixel-frame x pixels x cameras x frames, exceed what compiling costs.
COMPILE_SAVING_S_PER_MPX = 0.12  # seconds saved per (megapixel x camera x frame), one compute thread
COMPILE_COST_S = 30.0  # first compile of the kernels on this kind of machine (inductor's disk cache empty)
COMPILE_COST_CACHED_S = 6.0  # again in a new process with inductor's FX-graph cache warm (same torch, same shapes)


def rig_poses(reader: RigReader) -> np.ndarray:
    """(N,4,4) T_world_cam from rig.yaml; an error naming rig.yaml if a selected camera has none."""
    missing = [c.id for c in reader.cameras if c.T_world_cam is None]
    if missing:
        raise SparkError(f"no T_world_cam for camera(s) {', '.join(missing)}: pass --extrinsics FILE (from `spark calibrate`)", reader.root / RIG_FILE)
    return np.stack([np.asarray(c.T_world_cam, dtype=np.float64) for c in reader.cameras])


def compile_pays_off(cameras, frames: int, cached: bool) -> bool:
    """fuse.compile = auto: the expected work (pixels x cameras x frames) against the cost of compiling."""
    mpx = sum(c.width * c.height for c in cameras) / 1e6
    return mpx * frames * COMPILE_SAVING_S_PER_MPX > (COMPILE_COST_CACHED_S if cached else COMPILE_COST_S)


def _compile_marker(cameras, cfg) -> Path:
    """A file in inductor's cache folder saying that kernels for these shapes were compiled there before."""
    import torch
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    key = json.dumps([torch.__version__, sorted({(c.width, c.height) for c in cameras}), len(cameras), cfg.tile, cfg.chunk_tiles])
    return Path(cache_dir()) / f"spark-{hashlib.sha1(key.encode()).hexdigest()[:16]}.compiled"


def _sha1(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class RunStats:
    """Running sums over the frames of a run (memory flat for any length)."""

    def __init__(self):
        self.frames = self.resumed = 0
        self.points = self.views = self.compute = 0.0
        self.workers: dict[str, dict] = {}
        self._lock = threading.Lock()

    def add(self, e: dict, resumed: bool = False) -> None:
        with self._lock:
            self.frames += 1
            self.resumed += resumed
            self.points += e["points"]
            self.views += e["views"]
            self.compute += e["compute_s"]
            if not resumed:
                w = self.workers.setdefault(e.get("worker", "in-process"), {"frames": 0, "compute_seconds": 0.0})
                w["frames"] += 1
                w["compute_seconds"] += e["compute_s"]


class FusePipeline:
    def __init__(self, rig_root, cfg: SparkConfig, cams=None, frames: slice | None = None, extrinsics_path=None, out_dir=None,
                 include_failed: bool = False):
        self.cfg = cfg
        if cfg.fuse.format not in FORMATS:
            raise SparkError(f"fuse.format must be one of {', '.join(FORMATS)}, got {cfg.fuse.format!r}", "--format")
        self.rig_root, self.cams, self.frames = Path(rig_root), cams, frames
        self.reader = RigReader(rig_root, cams=cams, frames=frames, threads=cfg.reader.threads)
        ids = self.reader.rig.ids
        self.extrinsics_path = None if extrinsics_path is None else Path(extrinsics_path)
        self.include_failed = include_failed
        self.left_out: dict[str, str] = {}  # camera -> why it is not fused (calibration failed)
        self.included_failed: dict[str, str] = {}  # failed cameras fused anyway (include_failed), at their best guess
        self.uncertain: dict[str, str] = {}  # fused, but calibrate flagged their accuracy as not supported (report.uncertain)
        if extrinsics_path is not None:
            ex = load_extrinsics(extrinsics_path)
            ex, ids = self._failed_cameras(ex, ids, cams)
            self.uncertain = {c: str(why) for c, why in (ex.report.get("uncertain") or {}).items() if c in ids}
            try:
                ex.at(0, ids)
            except SparkError as e:
                raise SparkError(e.message, extrinsics_path) from None
            self.poses_at: Callable[[int], np.ndarray] = lambda t: ex.at(t, ids)
            self.extrinsics_source = str(extrinsics_path)
            self.moved = moved_events(ex.report, ids)  # GMAC's `moved` events: the temporal stage resets those cameras
        else:
            static = rig_poses(self.reader)
            self.poses_at = lambda t: static
            self.extrinsics_source = str(Path(rig_root) / RIG_FILE)
            self.moved = {}
        self.out_dir = None if out_dir is None else Path(out_dir)
        self._fuser: FuseFlow | None = None
        self._temporal: TemporalStage | None = None
        self.governor: ThreadGovernor | None = None  # fuse.threads = 0 on the CPU: the measured-fastest thread count
        self.overlapped = False  # the temporal stage runs on its own thread (clouds(), live.overlap)
        self.expected_frames = len(self.reader)  # what fuse.compile = auto weighs (run() sets the frames to do)

    def _failed_cameras(self, ex, ids: list[str], cams):
        """Cameras the extrinsics file marks failed: left out (the reader is reopened without them), or with
        include_failed fused at their best-guess pose (a static pose for every frame). Returns (extrinsics, ids)."""
        bad = [c for c in ids if c in ex.failed and c not in ex.cam_ids]
        if not bad:
            return ex, ids
        if self.include_failed:
            missing = [c for c in bad if ex.failed[c][1] is None]
            if missing:
                raise SparkError(f"--include-failed: no best-guess pose for {', '.join(missing)} in the extrinsics file", self.extrinsics_path)
            self.included_failed = {c: ex.failed[c][0] for c in bad}
            poses = np.concatenate([ex.poses, np.stack([ex.failed[c][1] for c in bad])])
            series = None if ex.series is None else np.concatenate(
                [ex.series, np.repeat(np.stack([ex.failed[c][1] for c in bad])[None], len(ex.series), 0)], axis=1)
            return dataclasses.replace(ex, cam_ids=list(ex.cam_ids) + bad, poses=poses, series=series), ids
        self.left_out = {c: ex.failed[c][0] for c in bad}
        keep = [c for c in ids if c not in bad]
        if not keep:
            raise SparkError(f"every selected camera failed calibration ({', '.join(bad)}); --include-failed fuses them at their best guess",
                             self.extrinsics_path)
        self.reader = RigReader(self.rig_root, cams=keep, frames=self.frames, threads=self.cfg.reader.threads)
        return ex, self.reader.rig.ids

    @property
    def fuser(self) -> FuseFlow:
        """Built at first use, when the number of frames to fuse is known (fuse.compile = auto weighs it)."""
        if self._fuser is None:
            fuse_cfg = self.cfg.fuse
            if fuse_cfg.compile == "auto":
                fuse_cfg = dataclasses.replace(fuse_cfg, compile="on" if self.should_compile(self.expected_frames) else "off")
            self._fuser = FuseFlow(fuse_cfg, self.reader.cameras, self.cfg.fuse.device)
            if self.cfg.fuse.threads <= 0:  # a contested core stalls every op: start leaving one to decoding and the
                self._fuser.threads = auto_threads(reserve=1)  # PLY writer, then keep the thread count measured fastest
                if self._fuser.device.type == "cpu":
                    self.governor = ThreadGovernor(list(range(1, cores() + 1)), first=self._fuser.threads, free=FreeCores(), frames=self.expected_frames)
        return self._fuser

    def should_compile(self, frames: int) -> bool:
        if self.cfg.fuse.compile != "auto":
            return self.cfg.fuse.compile == "on"
        cams = self.reader.cameras
        if compile_pays_off(cams, frames, cached=False) or not compile_pays_off(cams, frames, cached=True):
            return compile_pays_off(cams, frames, cached=False)
        try:  # in between, it depends on whether these kernels are in inductor's cache already
            return _compile_marker(cams, self.cfg.fuse).is_file()
        except Exception:  # noqa: BLE001 - a torch without that helper: assume a cold cache
            return False

    @property
    def device(self) -> str:
        return str(self.fuser.device)

    @property
    def temporal(self) -> TemporalStage | None:
        """The temporal stage (None with temporal.stateless), on fusion's device."""
        if self._temporal is None and not self.cfg.temporal.stateless:
            self._temporal = TemporalStage(self.cfg.temporal, self.cfg.fuse, str(self.fuser.device), compiled=self.fuser.compiled)
        return self._temporal

    def resets(self, p: int) -> list[int]:
        """Cameras the temporal stage resets at reader position p: GMAC reported them moved since the previous
        position, or their pose jumped (a per-frame extrinsics series). Depends on positions p-1 and p only."""
        if p == 0:
            return []
        a, b = self.reader.indices[p - 1], self.reader.indices[p]
        out = set(pose_jumped(self.poses_at(a), self.poses_at(b), self.cfg.temporal))
        for t in range(a + 1, b + 1):
            out |= self.moved.get(t, set())
        return sorted(out)

    def denoise(self, p: int, frame: Frame) -> Frame:
        """The frame at reader position p through the temporal stage (first stepping over the positions before p
        its output depends on, when this stage did not just do p - 1); unchanged with temporal.stateless."""
        stage = self.temporal
        if stage is None:
            return frame
        for q in stage.warm_positions(p):
            stage.step(q, depth_frame(self.reader, q).depth, self.resets(q))
        depth = stage.step(p, frame.depth, self.resets(p))
        return Frame(frame.index, frame.timestamp, frame.cameras, frame.color, depth, frame.camera_times)

    def fuse_one(self, frame: Frame, stacked=None) -> tuple[FusedCloud, float]:
        fuser = self.fuser
        if self.governor is not None:
            fuser.threads = self.governor.pick()
        t0 = time.perf_counter()
        cloud = fuser.fuse_frame(frame, self.poses_at(frame.index), stacked)  # returns host arrays: the device is synchronized
        dt = time.perf_counter() - t0
        if self.governor is not None:  # it leaves each thread count's first frame (compiling, allocation) untimed
            self.governor.record(fuser.threads, dt)
        return cloud, dt

    def clouds(self, positions=None) -> Iterator[tuple[int, FusedCloud, float]]:
        """(frame index, fused cloud, compute seconds) per frame, without writing anything. The temporal stage
        runs on its own thread one frame ahead of fusion (in frame order: its state), overlapping it
        (live.overlap; auto: when a core is free)."""
        positions = list(range(len(self.reader))) if positions is None else list(positions)
        self.fuser, self.temporal  # noqa: B018 - built here, not on the temporal stage's thread

        self.overlapped = self.temporal is not None and overlap_on(self.cfg.live.overlap)

        def denoised():
            for p, frame in zip(positions, self.reader.stream(positions, prefetch=max(1, self.cfg.reader.prefetch))):
                t0 = time.perf_counter()
                frame = self.denoise(p, frame)
                stacked = self.fuser.stack(frame) if self.overlapped else None  # fusion's input copy, on this thread too
                yield frame, stacked, time.perf_counter() - t0

        frames = ahead(denoised(), depth=1) if self.overlapped else denoised()
        for frame, stacked, dt in frames:
            cloud, dt_fuse = self.fuse_one(frame, stacked)
            yield frame.index, cloud, dt + dt_fuse  # compute: the temporal stage and fusion

    def frame_path(self, t: int) -> Path:
        return self.out_dir / f"frame_{frame_name(t)}.{self.cfg.fuse.format}"

    def settings(self) -> dict:
        """What decides the output bytes; --resume refuses a folder written with other settings."""
        fuse = {k: v for k, v in dataclasses.asdict(self.cfg.fuse).items() if k not in ("device", "threads", "compile")}
        source = self.extrinsics_path if self.extrinsics_path is not None else self.rig_root / RIG_FILE
        return {"rig_yaml_sha1": _sha1(self.rig_root / RIG_FILE), "cameras": self.reader.rig.ids, "extrinsics_sha1": _sha1(source), "fuse": fuse,
                "temporal": dataclasses.asdict(self.cfg.temporal)}

    def entry(self, t: int, cloud: FusedCloud, dt: float, size: int, worker: str) -> dict:
        views = float(cloud.views.mean()) if len(cloud) else 0.0
        return {"frame": int(t), "file": self.frame_path(t).name, "bytes": int(size), "points": int(len(cloud)), "views": views, "compute_s": float(dt), "worker": worker}

    # ---- running ---------------------------------------------------------------------------------------------
    def run(self, progress: bool = True, resume: bool = False, overwrite: bool = False, engine=None) -> dict:
        """Fuse every selected frame into out_dir (with `engine`, default in-process); returns (and writes) the summary."""
        if self.out_dir is None:
            raise SparkError("FusePipeline.run needs out_dir (use .clouds() to fuse without writing)")
        claim_output_dir(self.out_dir, OWNED, resume=resume, overwrite=overwrite)
        manifest = FrameManifest(self.out_dir)
        settings = self.settings()
        stats = RunStats()
        todo, recovered = self._resumable(manifest.previous(settings, resume), stats, resume)
        self.expected_frames = len(todo) if engine is None else max(1, len(todo) // max(1, engine.workers))
        if engine is None:
            self.fuser  # noqa: B018 - built (and its checks made) before anything is written
        manifest.start(settings)
        for e in recovered:
            manifest.add(e)
        bar = tqdm(total=len(self.reader), initial=stats.frames, desc="spark fuse", unit="frame", disable=not progress)
        start = time.perf_counter()
        lock = threading.Lock()
        fresh = [0]

        def record(e: dict) -> None:  # a frame's file is complete under its final name
            manifest.add(e)
            stats.add(e)
            with lock:
                fresh[0] += 1
                bar.update(1)
                bar.set_postfix(fps=f"{fresh[0] / (time.perf_counter() - start):.2f}", points=e["points"])

        self.engine_info = {"engine": "in-process", "workers": 1}
        self.write_seconds = 0.0
        try:
            if engine is None:
                self._run_local(todo, record)
            else:
                self.engine_info = engine.describe()
                self._run_engine(engine, todo, record)
        except SparkError as e:
            raise e.add(self._stopped(stats, start, f"error: {e}")) from None
        except KeyboardInterrupt as e:
            sig = getattr(e, "signal_name", "SIGINT")
            raise Interrupted(sig, self._stopped(stats, start, f"signal {sig}")) from None
        except Exception as e:  # not the user's input (a bug, an unexpected OSError): still leave an account
            self._stopped(stats, start, f"error: {type(e).__name__}: {e}")
            raise
        finally:
            bar.close()
            manifest.close()
            remove_stale_temps(self.out_dir)  # a killed worker's temporary file (its process is gone)
        return self._write_summary(stats, start, complete=True)

    def _resumable(self, entries: dict[int, dict], stats: RunStats, resume: bool) -> tuple[list[int], list[dict]]:
        """(positions still to fuse, entries of complete frames the manifest lacks); frames already complete in
        OUT (with --resume) go into `stats`."""
        todo, recovered = [], []
        for p, t in enumerate(self.reader.indices):
            path = self.frame_path(t)
            size = file_size(path) if resume else None
            e = entries.get(t)
            if size is not None and e is not None and e.get("bytes") == size:
                stats.add(e, resumed=True)
            elif size is not None and e is None:  # renamed but not yet recorded when the run stopped: read it back
                e = self.entry(t, read_cloud(path), 0.0, size, "recovered")
                recovered.append(e)
                stats.add(e, resumed=True)
            else:
                todo.append(p)
        return todo, recovered

    def _store(self, t: int, cloud: FusedCloud, dt: float, worker: str, record) -> None:
        size = write_bytes(self.frame_path(t), *cloud_parts(cloud, self.cfg.fuse.format))
        record(self.entry(t, cloud, dt, size, worker))

    def _run_local(self, todo: list[int], record) -> None:
        writer = AsyncWriter(max_pending=max(1, self.cfg.reader.prefetch))
        try:
            with writer:
                for t, cloud, dt in self.clouds(todo):
                    writer.submit(self._store, t, cloud, dt, "in-process", record)
        finally:
            self.write_seconds = writer.busy_seconds

    def _run_engine(self, engine, todo: list[int], record) -> None:
        """Chunks of frames as engine tasks; with engine.collect the clouds come back and are written here."""
        cfg = dataclasses.replace(self.cfg, fuse=dataclasses.replace(self.cfg.fuse, threads=1, compile="on" if self.should_compile(self.expected_frames) else "off"))
        spec = FuseSpec(str(self.rig_root), self.reader.rig.ids, self.frames, None if self.extrinsics_path is None else str(self.extrinsics_path), str(self.out_dir), cfg, engine.collect, self.include_failed)
        self.worker_info: dict[str, dict] = {}
        writer = AsyncWriter(max_pending=4)
        try:
            with writer:
                for meta, results in engine.map(fuse_chunk, spec, todo):
                    info = self.worker_info.setdefault(meta["worker"], {**meta, "task_seconds": 0.0})
                    info["task_seconds"] += meta["seconds"]
                    for e, data in results:
                        if data is None:
                            record(e)
                        else:
                            writer.submit(_write_collected, self.frame_path(e["frame"]), data, e, record)
        finally:
            self.write_seconds = writer.busy_seconds

    # ---- the account of a run ----------------------------------------------------------------------------
    def _stopped(self, stats: RunStats, start: float, reason: str) -> str:
        """Write summary.json marked incomplete; the sentence the error line ends with."""
        done = f"{stats.frames} of {len(self.reader)} frames complete"
        try:
            self._write_summary(stats, start, complete=False, reason=reason)
            return f"{done} in {self.out_dir} (summary.json marked incomplete; rerun with --resume to finish)"
        except (SparkError, OSError):
            return f"{done} in {self.out_dir} (no summary.json: it could not be written either; rerun with --resume to finish)"

    def _write_summary(self, stats: RunStats, start: float, complete: bool, reason: str = "") -> dict:
        wall = time.perf_counter() - start
        fresh = stats.frames - stats.resumed
        n = max(stats.frames, 1)
        per_worker = {w: {**v, "fps": v["frames"] / max(v["compute_seconds"], 1e-9)} for w, v in stats.workers.items()}
        for w, info in getattr(self, "worker_info", {}).items():  # an engine's tasks: decode + fuse + write per worker
            if w in per_worker:
                per_worker[w].update(task_seconds=info["task_seconds"], task_fps=per_worker[w]["frames"] / max(info["task_seconds"], 1e-9))
        summary = {
            "frames": stats.frames,
            "frames_requested": len(self.reader),
            "complete": bool(complete),
            "stopped_by": None if complete else reason,
            "resumed_frames": stats.resumed,
            "cameras": len(self.reader.cameras),
            "camera_ids": self.reader.rig.ids,
            "mean_points_per_frame": stats.points / n,
            "mean_views_per_point": stats.views / n,
            "compute_fps": float(stats.frames / max(stats.compute, 1e-9)),
            "end_to_end_fps": float(fresh / max(wall, 1e-9)),  # this run's frames over this run's wall time
            "compute_seconds": float(stats.compute),
            "wall_seconds": float(wall),
            "write_seconds": float(getattr(self, "write_seconds", 0.0)),
            "temporal_seconds": None if self._temporal is None else float(self._temporal.seconds),  # in-process: the stage's share of compute_seconds
            "overlap": bool(self.overlapped),  # the temporal stage on its own thread (live.overlap)
            **getattr(self, "engine_info", {"engine": "in-process", "workers": 1}),
            "per_worker": per_worker,
            "format": self.cfg.fuse.format,
            "extrinsics": self.extrinsics_source,
            "left_out": dict(self.left_out),  # failed calibration: not fused
            "included_failed": dict(self.included_failed),  # failed calibration, fused anyway (--include-failed)
            "uncertain": dict(self.uncertain),  # fused, calibration flagged uncertain
            "rig": str(self.reader.root),
            "first_frame": int(self.reader.indices[0]),
            "last_frame": int(self.reader.indices[-1]),
            "config": config_to_dict(self.cfg),
        }
        info = next(iter(getattr(self, "worker_info", {}).values()), None)
        if info is not None:  # an engine ran: what its workers used
            summary.update(device=info["device"], compiled=info["compiled"])
        elif self._fuser is not None:
            summary.update(device=str(self._fuser.device), compiled=bool(self._fuser.compiled))
        else:  # nothing fused in this run (all resumed)
            summary.update(device=None, compiled=None)
        if complete and summary.get("compiled") and self.cfg.fuse.compile != "off":
            self._mark_compiled()
        with atomic_file(self.out_dir / "summary.json") as tmp:
            tmp.write_text(json.dumps(summary, indent=1))
        return summary

    def _mark_compiled(self) -> None:
        try:
            _compile_marker(self.reader.cameras, self.cfg.fuse).touch()
        except Exception:  # noqa: BLE001 - only a hint for fuse.compile = auto
            pass


def _write_collected(path: Path, data: bytes, e: dict, record) -> None:
    write_bytes(path, data)
    record(e)


# ---- engine tasks: what a worker runs ----------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class FuseSpec:
    """Everything a worker needs to rebuild the pipeline (paths on storage every worker sees)."""

    rig: str
    cams: list
    frames: slice | None
    extrinsics: str | None
    out_dir: str
    cfg: SparkConfig
    collect: bool
    include_failed: bool = False

    def key(self) -> str:
        return json.dumps([self.rig, self.cams, repr(self.frames), self.extrinsics, self.out_dir, config_to_dict(self.cfg)], sort_keys=True)


_WORKER_PIPES: dict[str, FusePipeline] = {}  # per worker process: the FuseFlow and its compiled kernels live on


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def fuse_chunk(spec: FuseSpec, positions: list[int]) -> tuple[dict, list]:
    """Fuse the frames at `positions` in this worker; each frame is written atomically (or returned as bytes with
    spec.collect). Returns (worker meta, [(manifest entry, bytes or None)])."""
    pipe = _WORKER_PIPES.get(spec.key())
    if pipe is None:
        import torch

        torch.set_num_threads(1)  # one compute thread per task: tasks, not threads, use the cores
        pipe = FusePipeline(spec.rig, spec.cfg, cams=spec.cams, frames=spec.frames, extrinsics_path=spec.extrinsics, out_dir=spec.out_dir,
                            include_failed=spec.include_failed)
        _WORKER_PIPES.clear()  # one run at a time per worker: never hold two rigs' state
        _WORKER_PIPES[spec.key()] = pipe
    me = worker_name()
    t0 = time.perf_counter()
    out = []
    for p in positions:
        frame = pipe.reader[p]
        t1 = time.perf_counter()
        cloud, _ = pipe.fuse_one(pipe.denoise(p, frame))
        dt = time.perf_counter() - t1
        parts = cloud_parts(cloud, spec.cfg.fuse.format)
        if spec.collect:
            data = b"".join(parts)
            size = len(data)
        else:
            data, size = None, write_bytes(pipe.frame_path(frame.index), *parts)
        out.append((pipe.entry(frame.index, cloud, dt, size, me), data))
    return {"worker": me, "device": str(pipe.fuser.device), "compiled": bool(pipe.fuser.compiled), "seconds": time.perf_counter() - t0}, out

