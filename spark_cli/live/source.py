"""Frames for the live loop, in order, decoded ahead on a background thread: a finished rig, or one being written.

Follow mode (`spark run --follow`): frame t is handed out once every selected camera has its depth and colour file
for t and each is complete. The contract for capture programs (docs/live.md): write each image under a temporary
name and rename it into place (an atomic rename: a file under its final name is whole). A writer that writes in
place is tolerated: a PNG without its IEND chunk, a JPEG without its end marker or a .npy shorter than its header
says is waited for (re-checked every poll) up to `live.incomplete_timeout` seconds, then reported by name.
A frame some camera never completes is skipped once a later frame has been complete for `live.skip_after` seconds
(a dropped frame must not stall the loop forever); the run ends after `live.idle_timeout` seconds without a new
complete frame, or when `stop` is set (SIGINT / SIGTERM).
"""

from __future__ import annotations

import concurrent.futures as cf
import itertools
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from spark_cli.config import LiveConfig
from spark_cli.errors import SparkError
from spark_cli.rig.format import RIG_FILE, RigSpec, load_rig
from spark_cli.rig.reader import Frame, FrameCorrection, RigReader, find_color, find_depth, image_complete, read_frame


@dataclass
class Arrival:
    frame: Frame
    arrived: float | None  # time.perf_counter() when all its files were first seen (follow mode), else None
    decode_s: float  # wall seconds spent reading + decoding it (on the source's threads)


_END = object()
LOOK_AHEAD = 8  # frames looked for past one that is not complete (to decide a skip)


class FrameSource:
    """Iterate -> Arrival per frame. `frames` (a slice of frame indices) applies to both modes."""

    def __init__(self, root, cams=None, frames: slice | None = None, follow: bool = False, cfg: LiveConfig | None = None,
                 threads: int = 4, stop: threading.Event | None = None, gate=lambda: None):
        self.root = Path(root)
        self.cfg = cfg or LiveConfig()
        self.follow = follow
        self.stop = stop or threading.Event()
        self.threads = max(1, threads)
        self.gate = gate  # called before decoding a frame (LiveLoop.quiet.wait)
        self.end_reason = ""
        self.events: list[dict] = []  # skipped frames (appended by the source thread: read them with pop_events)
        self._lock = threading.Lock()
        self.newest = -1  # newest frame index seen complete (follow mode) or available (batch)
        if follow:
            self.rig = self._wait_for_rig().select(cams)
            start = 0 if frames is None or frames.start is None else frames.start
            self.todo = iter(range(start, frames.stop)) if frames is not None and frames.stop is not None else itertools.count(start)
            self.total = None if frames is None or frames.stop is None else max(0, frames.stop - start)
            self.correct = FrameCorrection(self.root, self.rig, None)
        else:
            reader = RigReader(self.root, cams=cams, frames=frames)  # validates the whole rig first
            if len(reader) == 0:
                raise SparkError("no frames selected", self.root)
            self.rig = reader.rig
            self.todo = iter(reader.indices)
            self.total = len(reader)
            self.newest = reader.indices[-1]
            self.correct = reader.correct
        self._seen: dict[int, float] = {}  # frame -> when first seen complete

    def _wait_for_rig(self) -> RigSpec:
        t0 = time.monotonic()
        while not (self.root / RIG_FILE).is_file():
            if self.stop.is_set() or time.monotonic() - t0 > self.cfg.idle_timeout:
                raise SparkError(f"no {RIG_FILE} appeared within {self.cfg.idle_timeout:g} s (live.idle_timeout)", self.root)
            time.sleep(self.cfg.poll_interval)
        # A capture program may write rig.yaml in place: a partial file is retried until it parses, for as long as
        # an incomplete image would be (live.incomplete_timeout); then its error is the answer.
        t1 = time.monotonic()
        while True:
            try:
                return load_rig(self.root)
            except SparkError:
                if self.stop.is_set() or time.monotonic() - t1 > self.cfg.incomplete_timeout:
                    raise
                time.sleep(self.cfg.poll_interval)

    # -- follow mode -------------------------------------------------------------------------------------------
    def _files(self, t: int) -> list[Path]:
        return [p for c in self.rig.cameras for p in (find_depth(self.root, c.id, t), find_color(self.root, c.id, t))]

    def _present(self, t: int) -> bool:
        return all(p.exists() for p in self._files(t))

    def _scan(self) -> None:
        """Note the arrival time of every frame whose files all exist (stat only): the run after the newest seen,
        and past a gap (a frame not complete yet) a few frames ahead, so a skip can be decided."""
        t = self.newest + 1
        while self._present(t):
            self._seen.setdefault(t, time.perf_counter())
            self.newest = t
            t += 1
        for u in range(t + 1, t + 1 + LOOK_AHEAD):
            if u not in self._seen and self._present(u):
                self._seen[u] = time.perf_counter()
                self.newest = max(self.newest, u)

    def _wait_complete(self, t: int) -> bool:
        """Block until frame t is present and complete; False if it is skipped or the run ends first."""
        last_new = time.monotonic()
        while True:
            if self.stop.is_set():
                self.end_reason = "stopped"
                return False
            before = self.newest
            if t not in self._seen and self._present(t):
                self._seen[t] = time.perf_counter()
            self._scan()
            if self.newest > before:
                last_new = time.monotonic()
            if t in self._seen:
                break
            later = [v for u, v in self._seen.items() if u > t]
            if later and time.perf_counter() - min(later) > self.cfg.skip_after:
                missing = [str(p.relative_to(self.root)) for p in self._files(t) if not p.exists()]
                with self._lock:
                    self.events.append({"frame": t, "camera": None, "event": "skipped",
                                        "detail": f"frame {t} skipped: {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''} "
                                                  f"still missing {self.cfg.skip_after:g} s after a later frame was complete"})
                return False
            if time.monotonic() - last_new > self.cfg.idle_timeout:
                self.end_reason = f"no new frame for {self.cfg.idle_timeout:g} s (live.idle_timeout)"
                return False
            time.sleep(self.cfg.poll_interval)
        t0 = time.monotonic()
        for p in self._files(t):  # present; a writer that does not rename may still be appending
            while not image_complete(p):
                if self.stop.is_set():
                    self.end_reason = "stopped"
                    return False
                if time.monotonic() - t0 > self.cfg.incomplete_timeout:
                    raise SparkError(f"image still incomplete after {self.cfg.incomplete_timeout:g} s (live.incomplete_timeout): "
                                     "writers should write a temporary file and rename it into place", p)
                time.sleep(self.cfg.poll_interval)
        return True

    def pop_events(self) -> list[dict]:
        with self._lock:
            ev, self.events = self.events, []
        return ev

    # -- both ---------------------------------------------------------------------------------------------------
    def _produce(self, q: queue.Queue) -> None:
        try:
            with cf.ThreadPoolExecutor(max_workers=self.threads) as pool:
                for t in self.todo:
                    if self.stop.is_set():
                        self.end_reason = "stopped"
                        break
                    if self.follow:
                        if not self._wait_complete(t):
                            if self.end_reason:
                                break
                            continue  # skipped
                    self.gate()
                    t0 = time.perf_counter()
                    frame = self.correct(read_frame(self.root, self.rig, t, True, pool))
                    item = Arrival(frame, self._seen.pop(t, None), time.perf_counter() - t0)
                    while not self.stop.is_set():  # bounded queue; keep noting arrivals meanwhile
                        try:
                            q.put(item, timeout=self.cfg.poll_interval)
                            break
                        except queue.Full:
                            if self.follow:
                                self._scan()
                else:
                    self.end_reason = self.end_reason or ("last frame of --frames" if self.follow else "end of the rig")
            if self.stop.is_set() and not self.end_reason:
                self.end_reason = "stopped"
        except BaseException as e:  # surfaced on the consumer's thread
            q.put(e)
            return
        q.put(_END)

    def __iter__(self) -> Iterator[Arrival]:
        q: queue.Queue = queue.Queue(maxsize=max(1, self.cfg.prefetch))
        th = threading.Thread(target=self._produce, args=(q,), name="spark-source", daemon=True)
        th.start()
        try:
            while True:
                try:
                    item = q.get(timeout=0.1)
                except queue.Empty:
                    if self.stop.is_set() and not th.is_alive():
                        return
                    continue
                if item is _END:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            if th.is_alive():
                self.stop.set()  # the consumer left early (error, stop): let the producer finish
                th.join(timeout=5)
