"""Thread counts and quiet periods for fusion next to other work in the same process (live loop, `spark fuse`)."""

from __future__ import annotations

import contextlib
import os
import queue
import sys
import threading
from typing import Iterable, Iterator


# Set in the environment before torch (and with it libgomp) is loaded, where the user has not set them. OpenMP's
# waiting threads then sleep instead of spinning on a core (by default GOMP spins GOMP_SPINCOUNT, 300 000
# iterations, after every parallel region before it sleeps). A 2-thread fusion region then leaves the core to the
# writer, the decoders, the tracking thread or another process (docs/performance.md stops 22-23: 22-41 % less CPU
# per 2-thread frame under load).
OMP_ENV = {"OMP_WAIT_POLICY": "PASSIVE"}


def omp_environment(environ=os.environ) -> None:
    """Put OMP_ENV into `environ` where it is not set (a user's value wins). Only acts before torch is imported
    (libgomp reads its environment once, when it is loaded): the CLI calls it first thing."""
    for k, v in OMP_ENV.items():
        environ.setdefault(k, v)


def cores() -> int:
    """CPU cores this process may run on (its affinity mask, e.g. under taskset), not the machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


class QuietGate:
    """Background work (PLY writing, decoding ahead) waits while fusion runs a multi-threaded region: a torch
    parallel region waits for its slowest thread, so one preempted by our own writer stalls the whole frame.
    The single-threaded GMAC step leaves a core free, and that is when the background threads run."""

    def __init__(self):
        self._open = threading.Event()
        self._open.set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._open.wait(timeout)

    @contextlib.contextmanager
    def closed(self, close: bool = True):
        if close:
            self._open.clear()
        try:
            yield
        finally:
            self._open.set()


class FreeCores:
    """Cores that other processes leave free, from the 1-minute load average minus this process's own share.

    The load average counts our own threads too (a benchmark alone on 2 cores reads 1.7-2.8), so it is corrected
    by the CPU this process used over about the same minute (getrusage, sampled at each call). Called per frame."""

    def __init__(self, window: float = 60.0):
        self.window = window
        self.samples: list[tuple[float, float]] = []  # (monotonic time, process CPU seconds)

    def __call__(self) -> float:
        import resource
        import time

        r = resource.getrusage(resource.RUSAGE_SELF)
        now, cpu = time.monotonic(), r.ru_utime + r.ru_stime
        self.samples.append((now, cpu))
        while len(self.samples) > 2 and now - self.samples[1][0] >= self.window:
            self.samples.pop(0)
        t0, c0 = self.samples[0]
        own = (cpu - c0) / (now - t0) if now - t0 > 1.0 else 0.0
        try:
            load = os.getloadavg()[0]
        except OSError:
            return float(cores())
        return cores() - max(0.0, load - own)


def _cpu_times() -> tuple[float, float] | None:
    """(idle, total) jiffies of all CPUs from /proc/stat (Linux), None elsewhere."""
    try:
        with open("/proc/stat") as f:
            v = [float(x) for x in f.readline().split()[1:9]]  # user nice system idle iowait irq softirq steal
    except (OSError, ValueError):
        return None
    return v[3] + v[4], sum(v)


def idle_cores(window: float = 0.2) -> float:
    """Cores idle right now: /proc/stat sampled `window` seconds apart (not the 1-minute load average, which a
    run that just ended, e.g. the previous benchmark row, still carries); FreeCores() where /proc/stat is absent."""
    import time

    a = _cpu_times()
    if a is None:
        return FreeCores()()
    time.sleep(window)
    b = _cpu_times()
    if b is None or b[1] <= a[1]:
        return FreeCores()()
    n = os.cpu_count() or 1  # /proc/stat counts every CPU of the machine
    return min(float(cores()), n * (b[0] - a[0]) / (b[1] - a[1]))


def overlap_on(setting: str) -> bool:
    """live.overlap: on | off | auto. auto: on when a whole core is idle at the start; on a machine whose cores
    are all taken the extra thread only adds GIL hand-overs (run 5 at load 10: 0.83-0.91x)."""
    if setting != "auto":
        return setting == "on"
    return cores() >= 2 and idle_cores() >= 1.5


# Seconds the first frame at a new thread count costs beyond a normal one: the compiled kernels are specialized on
# torch's thread count (dynamo's global-state guard), so each new count rebuilds them, from inductor's cache at best
# (measured 4.5-4.6 s at 8 x VGA on the 2-core machine, docs/live.md run 7; with a cold cache far more).
WARM_S = 4.5


class ThreadGovernor:
    """fuse.threads = 0 in the live loop: each frame runs with the thread count that has been fastest *measured*.

    auto_threads() reads the 1-minute load average, which also counts this process's own threads, and is read
    once; a torch parallel region waits for its slowest thread, so with a core taken by another process two
    threads ran 7-8x slower than one (docs/performance.md). Here every candidate (1 .. cores) is timed on real
    frames (running mean of the last ones) and a slower one is re-tried after `explore` frames, the interval
    doubling each time it is still slower (at most 16x), so a load change is followed within a few frames and a
    stalling setting costs little.

    `frames`: how many frames the run will ask for (None: unknown, a live stream). A count not yet run is then only
    tried while the frames left could pay its warm-up (WARM_S) back, even if it scaled perfectly: in a 20-frame run
    the first 2-thread frame cost more than every later frame could save (docs/performance.md)."""

    def __init__(self, candidates: list[int], explore: int = 8, first: int | None = None, free=None, frames: int | None = None):
        self.cands = sorted(set(max(1, c) for c in candidates))
        # free() -> cores other processes leave free (FreeCores): a count above it is neither tried nor kept. Why: on
        # a loaded machine one 2-thread frame took 8-30 s (each of its barriers waits for a preempted thread), so
        # even one exploration there cost more than the whole run gains (docs/live.md run 5).
        self.free = free
        self.first = first if first in self.cands else self.cands[-1]  # tried first (e.g. auto_threads(): the load now)
        self.mean: dict[int, float | None] = {c: None for c in self.cands}
        self.explore = {c: explore for c in self.cands}
        self.base = explore
        self.since = {c: 0 for c in self.cands}
        # The first frame at a thread count is not timed: compiled kernels are built per count and OpenMP starts its
        # team (measured 4.6 s for the first 2-thread frame at 8 x VGA, then 0.14 s against 0.16-0.20 s on one
        # thread); counted, it made an idle machine settle on 1 thread for good (docs/live.md run 7).
        self.warm: set[int] = set()
        self.frames, self.picks = frames, 0

    def best(self) -> int:
        known = {c: m for c, m in self.mean.items() if m is not None}
        return min(known, key=known.get) if known else self.cands[-1]

    def pays(self, c: int) -> bool:
        """Whether running count c for the first time can pay for its warm-up in the frames left: each of them
        would save at most the best mean times the perfect-scaling fraction 1 - min/max of the two counts."""
        if self.frames is None or c in self.warm or c == self.first:
            return True
        known = {k: m for k, m in self.mean.items() if m is not None}
        if not known:  # nothing measured yet: the first count's frames come first
            return False
        b = min(known, key=known.get)
        return (self.frames - self.picks) * known[b] * (1 - min(b, c) / max(b, c)) >= WARM_S

    def pick(self) -> int:
        cap = self.cands[-1] if self.free is None else max(1, int(self.free() + 0.5))
        cands = [c for c in self.cands if c <= cap and self.pays(c)] or self.cands[:1]
        self.picks += 1
        if self.first in cands and self.mean[self.first] is None:
            return self.first
        for c in reversed(cands):
            if self.mean[c] is None:
                return c
        known = {c: self.mean[c] for c in cands}
        b = min(known, key=known.get)
        for c in cands:
            if c != b and self.since[c] >= self.explore[c]:
                return c
        return b

    def record(self, c: int, seconds: float) -> None:
        if c not in self.warm:
            self.warm.add(c)
            return
        b = self.best()
        m = self.mean[c]
        self.mean[c] = seconds if m is None else 0.6 * m + 0.4 * seconds
        for k in self.cands:
            self.since[k] = 0 if k == c else self.since[k] + 1
        if c != b and m is not None:  # an exploration: back off while it stays slower
            self.explore[c] = self.base if self.mean[c] < self.mean[b] else min(16 * self.base, 2 * self.explore[c])


_DONE = object()
GIL_SWITCH_S = 0.0005  # seconds: Python's switch interval while an `ahead` thread runs (default 0.005)


def ahead(items: Iterable, depth: int = 1, torch_threads: int | None = 1, name: str = "spark-ahead") -> Iterator:
    """Iterate `items` on a background thread, up to `depth` items ahead of the consumer, in order.

    Why: a stage that must run in frame order (the temporal stage, GMAC's step) but not on fusion's thread then
    overlaps with the fusion of the frame before, on the other core (compiled kernels release the GIL:
    fusion/device.py). `torch_threads`: the intra-op threads of that thread (its OpenMP setting is its own), 1
    so that it does not start a parallel region of its own next to fusion's. An exception in `items` is raised
    in the consumer; a consumer that stops early stops the thread (at its next item)."""
    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            if torch_threads:
                import torch

                torch.set_num_threads(torch_threads)
            for x in items:
                if not put((x, None)):
                    return
        except BaseException as e:  # noqa: BLE001 - surfaced in the consumer
            put((_DONE, e))
            return
        put((_DONE, None))

    th = threading.Thread(target=run, name=name, daemon=True)
    # The fusing thread re-takes the GIL after every kernel (~40 per frame); while the other thread runs Python
    # (GMAC's step) it would wait up to the switch interval (5 ms) each time: a shorter one while both run.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(min(switch, GIL_SWITCH_S))
    th.start()
    try:
        while True:
            x, err = q.get()
            if x is _DONE:
                if err is not None:
                    raise err
                return
            yield x
    finally:
        stop.set()
        th.join(timeout=30)
        sys.setswitchinterval(switch)
