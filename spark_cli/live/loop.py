"""LiveLoop: the paper's per-frame pipeline in one pass - GMAC online (Eq. 7), then FUSE-Flow (Eq. 9-16) with
*that frame's* extrinsics. `process_frame` is the only verb; outputs are the caller's (live/outputs.py).

Per frame:  tracker.step (poses, events)  ->  input filter (the temporal stage, fusion/temporal.py, unless
temporal.stateless; told which cameras GMAC found moved, it resets them)  ->  FuseFlow.fuse_frame  ->  FrameResult.
The tracker's start needs its first `tracker.needs` frames (the calibration from nothing pools them), so the
first results come out when that many frames have arrived; `finish()` flushes a shorter stream.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from spark_cli.config import SparkConfig
from spark_cli.fusion.cloud import FusedCloud
from spark_cli.fusion.fuseflow import FuseFlow, auto_threads
from spark_cli.fusion.temporal import make_filter
from spark_cli.live.source import Arrival
from spark_cli.live.threads import FreeCores, QuietGate, ThreadGovernor, cores
from spark_cli.live.tracker import PoseTracker
from spark_cli.rig.reader import Frame

AUTO_COMPILE_FRAMES = 20  # as `spark fuse`: fuse.compile = auto compiles for runs of at least this many frames


class FrameFilter(Protocol):
    """A per-frame input stage in front of fusion: (frame of the tracked cameras, their world poses, ids of the
    cameras GMAC found moved in this frame) -> the frame to fuse. Stateful filters reset a moved camera."""

    def __call__(self, frame: Frame, poses: np.ndarray, moved: list[str]) -> Frame: ...


def no_filter(frame: Frame, poses: np.ndarray, moved: list[str]) -> Frame:
    return frame


@dataclass
class FrameResult:
    index: int
    poses: np.ndarray  # (N,4,4) T_world_cam of the tracked cameras, used for this frame's fusion
    cloud: FusedCloud
    events: list[dict]  # new tracker events at this frame (moved, settled, failed at the start)
    seconds: dict  # stage wall seconds: decode, gmac, filter, fuse
    arrived: float | None  # perf_counter when the frame's files were complete (follow mode)
    threads: int  # torch threads fusion ran with
    mean_views: float = 0.0
    extra: dict = field(default_factory=dict)


def subset(frame: Frame, keep: list[int]) -> Frame:
    if len(keep) == len(frame.cameras):
        return frame
    return Frame(frame.index, frame.timestamp, [frame.cameras[k] for k in keep], [frame.color[k] for k in keep], [frame.depth[k] for k in keep])


class LiveLoop:
    """GMAC online + FUSE-Flow for the cameras of `rig`, one frame at a time, in arrival order."""

    def __init__(self, rig, cfg: SparkConfig, tracker: PoseTracker, frame_filter: FrameFilter | Callable | None = None,
                 expected_frames: int | None = None):
        self.rig, self.cfg, self.tracker = rig, cfg, tracker
        self.filter = frame_filter  # None: the temporal stage from cfg (set up in _start, on fusion's device)
        self.expected = expected_frames  # None: unknown (follow mode)
        self.pending: list[Arrival] = []
        self.started = False
        self.fuser: FuseFlow | None = None
        self.governor: ThreadGovernor | None = None
        self.start_seconds = 0.0
        self.fused = 0  # frames fused so far
        self.quiet = QuietGate()
        self.overlapped = False  # True: prepare() runs on its own thread, overlapping fuse() (session.py)
        self._last_fused = 0.0

    def _start(self) -> None:
        t0 = time.perf_counter()
        self.tracker.start([a.frame for a in self.pending[: self.tracker.needs]])
        self.start_seconds = time.perf_counter() - t0
        fc = self.cfg.fuse
        if fc.compile == "auto":  # a live run of unknown length is a long one
            fc = dataclasses.replace(fc, compile="on" if self.expected is None or self.expected >= AUTO_COMPILE_FRAMES else "off")
        cams = [self.rig.cameras[self.rig.ids.index(c)] for c in self.tracker.ids]
        self.keep = [self.rig.ids.index(c) for c in self.tracker.ids]
        self.fuser = FuseFlow(fc, cams, fc.device)
        if self.filter is None:
            self.filter = make_filter(self.cfg, str(self.fuser.device), self.fuser.compiled) or no_filter
        if fc.threads <= 0 and self.fuser.device.type == "cpu":
            self.governor = ThreadGovernor(list(range(1, cores() + 1)), first=auto_threads(), free=FreeCores(), frames=self.expected)
        self.started = True

    def prepare(self, arrival: Arrival) -> list["Prepared"]:
        """Track one arrived frame (GMAC step, events) and filter it: the part that must run in frame order.
        Returns the frames now ready to fuse (none while the tracker starts)."""
        self.pending.append(arrival)
        if not self.started:
            if len(self.pending) < self.tracker.needs:
                return []
            self._start()
        out = [self._prepare(a) for a in self.pending]
        self.pending = []
        return out

    def prepare_rest(self) -> list["Prepared"]:
        """End of stream: frames still waiting for the tracker's start are prepared with what arrived."""
        if not self.pending:
            return []
        if not self.started:
            self._start()
        out = [self._prepare(a) for a in self.pending]
        self.pending = []
        return out

    def process_frame(self, arrival: Arrival) -> list[FrameResult]:
        """Track and fuse one arrived frame; returns the results now complete (none while the tracker starts)."""
        return [self.fuse(x) for x in self.prepare(arrival)]

    def finish(self) -> list[FrameResult]:
        """End of stream: frames still waiting for the tracker's start are processed with what arrived."""
        return [self.fuse(x) for x in self.prepare_rest()]

    def _prepare(self, a: Arrival) -> "Prepared":
        t0 = time.perf_counter()
        poses = self.tracker.step(a.frame)
        events = self.tracker.pop_events()
        t1 = time.perf_counter()
        moved = [e["camera"] for e in events if e["event"] == "moved"]
        frame = self.filter(subset(a.frame, self.keep), poses, moved)
        stacked = self.fuser.stack(frame) if self.overlapped else None  # fusion's input copy, on the tracking thread
        t2 = time.perf_counter()
        return Prepared(a, frame, poses, events, {"decode": a.decode_s, "gmac": t1 - t0, "filter": t2 - t1}, stacked)

    def fuse(self, x: "Prepared") -> FrameResult:
        """FUSE-Flow of a prepared frame (any thread; frames in order). The governor is told the interval since
        the previous frame was fused, not the fusion alone: with the tracking overlapped (live.overlap) one thread
        beside it may give more frames per second than two threads that make the tracking wait (quiet_fuse)."""
        threads = self.fuser.threads
        if self.governor is not None:
            threads = self.fuser.threads = self.governor.pick()
        t2 = time.perf_counter()
        with self.quiet.closed(threads > 1 and self.cfg.live.quiet_fuse):
            cloud = self.fuser.fuse_frame(x.frame, x.poses, x.stacked)
        t3 = time.perf_counter()
        if self.governor is not None:  # it leaves each thread count's first frame (compiling, allocation) untimed
            self.governor.record(threads, t3 - (self._last_fused if self.overlapped else t2))
        self._last_fused = t3
        self.fused += 1
        sec = dict(x.seconds, fuse=t3 - t2)
        return FrameResult(x.arrival.frame.index, x.poses, cloud, x.events, sec, x.arrival.arrived, threads,
                           float(cloud.views.mean()) if len(cloud) and cloud.views is not None else 0.0)


@dataclass
class Prepared:
    """A frame tracked and filtered, ready to fuse."""

    arrival: Arrival
    frame: Frame  # the tracked cameras' frame after the filter
    poses: np.ndarray
    events: list[dict]
    seconds: dict  # decode, gmac, filter
    stacked: tuple | None = None  # FuseFlow.stack(frame) where it was made on the tracking thread
