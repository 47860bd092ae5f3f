"""Benchmark: FUSE-Flow's CPU time per kernel, this tree against another (e.g. an export of an older commit), in
two persistent workers asked in turn (A B, B A, ...) to fuse the same frame, so that a shared machine's load hits
both alike; also whether the two trees' fused clouds are the same bit for bit.

    git archive <commit> | tar -x -C /tmp/base
    PYTHONPATH=. .venv/bin/python bench/fuse_kernels.py --base /tmp/base [--rig out/bench/dynamic8-vga] [--frames 4] [--passes 3]
    PYTHONPATH=. .venv/bin/python bench/fuse_kernels.py --base /tmp/base --eager [--frames 2] [--passes 2]
    PYTHONPATH=. .venv/bin/python bench/fuse_kernels.py --base /tmp/base --compile-time [--passes 1]

Each worker: its own spark_cli on sys.path, compiled kernels (--eager: eager), torch on 1 thread, CPU, pinned to
core 0, GT poses of the rig (8 cameras VGA dynamic Kinect noise by default, bench/fuse.py's rig). Every FuseFlow
kernel (the `_`-prefixed callables: the compiled kernels and `_stack`, `_groups` / `_associate_pairs`) and the
overlap-graph functions are wrapped with a thread-CPU timer (time.thread_time); printed: median ms per frame of
each and of the whole `fuse_frame`.

--compile-time: instead, the compile cost of each tree, as bench/compile_auto.py measures it (the first compiled
frame's time minus a later frame's), cold (a new process with an empty inductor cache) and warm (a second new
process with the cache the cold one left), the two trees one after the other, their order swapped every pass.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GRAPH = ("pair_covisibility", "pair_tiles", "pair_transforms", "neighbor_pairs", "overlap_matrix", "flat_nonzero", "voxel_mean")


def worker(rig: str, frames: int, dump: str, compile_: str = "on") -> None:
    import numpy as np
    import torch

    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):  # both workers on the same core: the other core's load hits them alike
        os.sched_setaffinity(0, {0})
    from spark_cli.config import FuseConfig
    from spark_cli.fusion import fuseflow
    from spark_cli.rig.groundtruth import GroundTruth
    from spark_cli.rig.reader import RigReader

    reader = RigReader(Path(rig))
    fr = [reader[i] for i in range(min(frames, len(reader)))]
    poses = GroundTruth(Path(rig)).poses(reader.rig.ids)
    fu = fuseflow.FuseFlow(FuseConfig(compile=compile_, threads=1, device="cpu"), reader.cameras, "cpu")
    for f in fr[:2] * 2:  # compile outside the timing
        fu.fuse_frame(f, poses[f.index])
    T: dict = {}

    def timed(name, fn):
        def run(*a, **k):
            c0 = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                T[name] = T.get(name, 0.0) + time.thread_time() - c0

        return run

    for name in [n for n in dir(fu) if n.startswith("_") and not n.startswith("__") and n not in ("_kernels", "_fuse")]:
        if callable(getattr(fu, name)):
            setattr(fu, name, timed(name, getattr(fu, name)))
    for name in GRAPH:
        if hasattr(fuseflow, name):
            setattr(fuseflow, name, timed(name, getattr(fuseflow, name)))
    from spark_cli.io.ply import ply_parts

    for f in fr:
        c = fu.fuse_frame(f, poses[f.index])
        np.savez(f"{dump}_{f.index}.npz", p=c.points, c=c.colors, q=c.confidence, v=c.views, b=np.frombuffer(b"".join(ply_parts(c)), np.uint8))
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        f = fr[int(line)]
        T.clear()
        c0 = time.thread_time()
        c = fu.fuse_frame(f, poses[f.index])
        T["fuse_frame (total)"] = time.thread_time() - c0
        c0 = time.thread_time()
        ply_parts(c)  # what the PLY writer does before writing the bytes
        T["PLY header + records (ply_parts, writer thread)"] = time.thread_time() - c0
        T["fuse_frame + ply_parts"] = T["fuse_frame (total)"] + T["PLY header + records (ply_parts, writer thread)"]
        print(json.dumps(T), flush=True)


def compile_worker(rig: str) -> None:
    import torch

    torch.set_num_threads(1)
    from spark_cli.config import FuseConfig
    from spark_cli.fusion import fuseflow
    from spark_cli.rig.groundtruth import GroundTruth
    from spark_cli.rig.reader import RigReader

    reader = RigReader(Path(rig))
    fr = [reader[i] for i in range(min(3, len(reader)))]
    poses = GroundTruth(Path(rig)).poses(reader.rig.ids)
    fu = fuseflow.FuseFlow(FuseConfig(compile="on", threads=1, device="cpu"), reader.cameras, "cpu")
    times = []
    for f in fr:
        t0 = time.perf_counter()
        fu.fuse_frame(f, poses[f.index])
        times.append(time.perf_counter() - t0)
    print(json.dumps({"first_s": times[0], "steady_s": min(times[1:]), "compiled": fu.compiled}))


def compile_time(trees: dict, rig: Path, passes: int) -> None:
    import tempfile

    rec: dict = {k: [] for k in trees}
    for ps in range(passes):
        for name in list(trees) if ps % 2 == 0 else list(trees)[::-1]:
            row = {"load": os.getloadavg()[0]}
            with tempfile.TemporaryDirectory() as cache:
                for kind in ("cold", "warm"):
                    env = {**os.environ, "PYTHONPATH": str(trees[name]), "OMP_NUM_THREADS": "1", "TORCHINDUCTOR_CACHE_DIR": cache}
                    cmd = [sys.executable, str(Path(__file__).resolve()), "--compile-worker", str(rig.resolve())]
                    r = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=trees[name])
                    if r.returncode:
                        raise SystemExit(r.stderr[-2000:])
                    out = json.loads(r.stdout.strip().splitlines()[-1])
                    if not out["compiled"]:
                        raise SystemExit(f"{name}: torch.compile failed, ran eager")
                    row[kind] = out["first_s"] - out["steady_s"]
            rec[name].append(row)
            print(f"pass {ps} {name}: compile cold {row['cold']:.1f} s, warm {row['warm']:.1f} s (load {row['load']:.2f})", flush=True)
    for name, rows in rec.items():
        print(f"{name}: cold {statistics.median([r['cold'] for r in rows]):.1f} s, warm {statistics.median([r['warm'] for r in rows]):.1f} s (median of {len(rows)})")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", type=Path, default=None, help="tree of the base version (a checkout with spark_cli/)")
    ap.add_argument("--tree", type=Path, default=REPO)
    ap.add_argument("--rig", type=Path, default=REPO / "out/bench/dynamic8-vga")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--out", type=Path, default=REPO / "out/bench/kernels")
    ap.add_argument("--compile-time", action="store_true", help="measure the compile cost instead (cold and warm)")
    ap.add_argument("--eager", action="store_true", help="time the eager kernels (fuse.compile: off)")
    ap.add_argument("--worker", nargs=4, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--compile-worker", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        return worker(a.worker[0], int(a.worker[1]), a.worker[2], a.worker[3])
    if a.compile_worker:
        return compile_worker(a.compile_worker)
    if a.base is None:
        ap.error("--base is required")
    a.out.mkdir(parents=True, exist_ok=True)
    trees = {"base": a.base.resolve(), "this": a.tree.resolve()}
    print(f"load average {os.getloadavg()[0]:.2f}; rig {a.rig}", flush=True)
    if a.compile_time:
        return compile_time(trees, a.rig, a.passes)
    procs = {}
    for name, tree in trees.items():
        env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(a.rig.resolve()), str(a.frames), str(a.out.resolve() / name), "off" if a.eager else "on"]
        procs[name] = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tree)
    for p in procs.values():
        json.loads(p.stdout.readline())
    rec: dict = {k: [] for k in trees}
    for ps in range(a.passes):
        for i in range(a.frames):
            for name in list(procs) if (ps + i) % 2 == 0 else list(procs)[::-1]:  # A B, then B A: no position bias
                procs[name].stdin.write(f"{i}\n")
                procs[name].stdin.flush()
                rec[name].append(json.loads(procs[name].stdout.readline()))
    for p in procs.values():
        p.stdin.close()
        p.wait()
    med = {n: {k: statistics.median([r.get(k, 0.0) for r in rec[n]]) * 1e3 for k in {k for r in rec[n] for k in r}} for n in trees}
    keys = sorted(set(med["base"]) | set(med["this"]), key=lambda k: -max(med["base"].get(k, 0), med["this"].get(k, 0)))
    print(f"| kernel (thread CPU ms / frame, median of {len(rec['this'])}) | base | this |\n|---|---|---|")
    for k in keys:
        print(f"| {k} | {med['base'].get(k, 0):.1f} | {med['this'].get(k, 0):.1f} |")
    import numpy as np

    same = all(np.array_equal(np.load(a.out / f"base_{i}.npz")[k], np.load(a.out / f"this_{i}.npz")[k]) for i in range(a.frames) for k in "pcqvb")
    print(f"fused clouds and their PLY files bit for bit the same: {same}; load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
