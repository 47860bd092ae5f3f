"""Where the CPU of a `spark fuse` / `spark run` row goes, per thread and per Python function (a sampling profiler).

    PYTHONPATH=. .venv/bin/python bench/cpu_profile.py --row run-npy [--frames 20] [--top 25] [--rig out/bench/live8-vga]
    PYTHONPATH=. .venv/bin/python bench/cpu_profile.py --cli 'run data/samples/dynamic8 --out out/p --overwrite' --frames 12

Runs one of bench/run.py's rows in this process (kernels compiled first, as there), or a whole `spark` command, while a sampler thread, every
--interval seconds, reads each thread's CPU time (Linux /proc/self/task/TID/schedstat, nanoseconds on a core) and
charges what it used since the last sample to the Python stack the thread is in now. Compiled kernels release the
GIL, so the sampler runs while they do. Printed: CPU ms per frame per thread, then per function inclusive (the
function or anything it called) and self (the innermost Python frame: time in C called from it, e.g. a kernel).
"""

from __future__ import annotations

import argparse
import collections
import os
import shutil
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import run as bench_run  # noqa: E402  (bench/run.py: its rows, rigs and warm-up)


def thread_cpu_ns(tid: int) -> int | None:
    try:
        with open(f"/proc/self/task/{tid}/schedstat") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


class Sampler:
    def __init__(self, interval: float):
        self.interval, self.stop = interval, threading.Event()
        self.last: dict[int, int] = {}
        self.by_thread: collections.Counter = collections.Counter()
        self.incl: collections.Counter = collections.Counter()
        self.self_: collections.Counter = collections.Counter()
        self.native: collections.Counter = collections.Counter()  # non-Python threads' CPU by the main thread's frame
        self.native_tids: collections.Counter = collections.Counter()
        self.own = 0.0
        self.th = threading.Thread(target=self.run, name="sampler", daemon=True)

    def run(self) -> None:
        me = threading.get_ident()
        while not self.stop.wait(self.interval):
            frames = sys._current_frames()
            for t in threading.enumerate():
                if t.ident == me or t.native_id is None:
                    continue
                ns = thread_cpu_ns(t.native_id)
                if ns is None:
                    continue
                d, self.last[t.native_id] = ns - self.last.get(t.native_id, ns), ns
                if d <= 0:
                    continue
                name = t.name.rstrip("0123456789-_ ") or t.name
                self.by_thread[name] += d
                f, seen, first = frames.get(t.ident), set(), True
                while f is not None:
                    key = f"{Path(f.f_code.co_filename).name}:{f.f_code.co_name}"
                    if first:
                        self.self_[key] += d
                        first = False
                    if key not in seen:
                        self.incl[key] += d
                        seen.add(key)
                    f = f.f_back
            # Threads that are not Python's (OpenMP workers, torch's pools): their CPU, charged to what the main thread
            # is doing meanwhile (the parallel region that woke them, or what runs beside them).
            py = {t.native_id for t in threading.enumerate()}
            main = frames.get(threading.main_thread().ident)
            where = "idle" if main is None else f"{Path(main.f_code.co_filename).name}:{main.f_code.co_name}"
            if main is not None and main.f_back is not None:
                where = f"{Path(main.f_back.f_code.co_filename).name}:{main.f_back.f_code.co_name} > {where}"
            self.own = time.thread_time()  # the sampler's own CPU (in the process total)
            for tid in os.listdir("/proc/self/task"):
                tid = int(tid)
                if tid in py:
                    continue
                ns = thread_cpu_ns(tid)
                if ns is None:
                    continue
                d, self.last[tid] = ns - self.last.get(tid, ns), ns
                if d > 0:
                    self.native[where] += d
                    self.native_tids[tid] += d


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--row", default="run-npy")
    ap.add_argument("--rig", type=Path, default=bench_run.REPO / "out/bench/live8-vga")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--interval", type=float, default=0.002)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--out", type=Path, default=bench_run.REPO / "out/bench/cpu_profile")
    ap.add_argument("--cli", default="", help="profile this `spark` command line instead, whole (imports, compiling, start), e.g. "
                                             "'run data/samples/dynamic8 --out out/p --overwrite'; --frames: what to divide by")
    a = ap.parse_args(argv)
    s = Sampler(a.interval)
    if a.cli:
        import shlex

        from spark_cli.cli import main as spark

        c0, l0, t0 = bench_run.process_cpu(), bench_run.load(), time.perf_counter()
        s.th.start()
        try:
            spark(shlex.split(a.cli))
        except SystemExit as e:
            if e.code:
                raise
        s.stop.set()
        s.th.join()
        n = a.frames
        print(f"\nspark {a.cli}: {time.perf_counter() - t0:.1f} s wall, load {l0}, {bench_run.load()}")
    else:
        png, npy, ex = bench_run.ensure_rigs(a.rig, a.frames)
        print(f"warm-up {bench_run.warm_compile(npy, ex):.1f} s, load {bench_run.load()}", flush=True)
        fn = bench_run.plan_rows(png, npy, ex, a.frames, "rerun" in a.row)[a.row][3]
        c0 = bench_run.process_cpu()
        s.th.start()
        r = fn(a.out / "row")
        s.stop.set()
        s.th.join()
        shutil.rmtree(a.out / "row", ignore_errors=True)
        n = r["frames"]
        print(f"\n{a.row}: {r['fps']:.2f} FPS steady, over {n} frames, load {r['load']}")
    total = 1000 * (bench_run.process_cpu() - c0) / n
    per = lambda ns: ns / 1e6 / n
    print(f"process CPU {total:.1f} ms / frame")
    print("\n| thread | CPU ms / frame |\n|---|---|")
    for k, v in s.by_thread.most_common():
        print(f"| {k} | {per(v):.1f} |")
    print(f"| (the sampler itself) | {1000 * s.own / n:.1f} |")
    print(f"| (rest: threads that started and ended between two samples) | {total - per(sum(s.by_thread.values())) - 1000 * s.own / n:.1f} |")
    print(f"\nnon-Python threads sampled: {len(s.native_tids)}, CPU ms / frame each: " + ", ".join(f"{per(v):.1f}" for _, v in s.native_tids.most_common(8)))
    print("\n| non-Python threads' CPU, by the main thread's frame (caller > innermost) | CPU ms / frame |\n|---|---|")
    for k, v in s.native.most_common(12):
        print(f"| {k} | {per(v):.1f} |")
    for title, c in (("inclusive", s.incl), ("self (innermost Python frame)", s.self_)):
        print(f"\n| function, {title} | CPU ms / frame |\n|---|---|")
        for k, v in c.most_common(a.top):
            print(f"| {k} | {per(v):.1f} |")


if __name__ == "__main__":
    main()
