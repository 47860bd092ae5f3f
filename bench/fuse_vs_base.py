"""Benchmark: FUSE-Flow of this tree against FUSE-Flow of another tree (e.g. a `git worktree` of an older commit),
frame by frame interleaved, so that the load of a shared machine hits both alike.

    git worktree add /tmp/base fb0f994
    PYTHONPATH=. .venv/bin/python bench/fuse_vs_base.py --base /tmp/base                 # compiled and eager
    PYTHONPATH=. .venv/bin/python bench/fuse_vs_base.py --base /tmp/base --modes off --passes 5
    PYTHONPATH=. .venv/bin/python bench/fuse_vs_base.py --base /tmp/base --tree /tmp/other    # two other trees

One persistent worker process per tree and mode (its own `spark_cli` on sys.path, torch on 1 thread, fuse.threads
1, CPU); after warm-up (compilation), the parent asks the workers in turn (A B A B ...) to fuse the same frame of the
same rig (8 cameras VGA dynamic Kinect noise, seed 0, rendered once by bench/fusion_quality.py's ensure_rig) and
collects per-frame wall time (perf_counter) and process CPU time (time.process_time, which a loaded machine
disturbs less). Prints min and median per frame of each and the ratios this / base; --json writes everything.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def worker(rig: str, compile_mode: str, frames: int) -> None:
    """Child: fuse the frames named on stdin (one index per line) with the spark_cli on sys.path; answer JSON lines."""
    import torch

    torch.set_num_threads(1)
    from spark_cli.config import FuseConfig
    from spark_cli.fusion.fuseflow import FuseFlow
    from spark_cli.rig.groundtruth import GroundTruth
    from spark_cli.rig.reader import RigReader

    reader = RigReader(Path(rig))
    fr = [reader[i] for i in range(min(frames, len(reader)))]
    poses = GroundTruth(Path(rig)).poses(reader.rig.ids)
    fuser = FuseFlow(FuseConfig(compile=compile_mode, threads=1, device="cpu"), reader.cameras, "cpu")
    t0 = time.perf_counter()
    for f in fr[:2] * 2:  # compile (and finish's dynamic-shape recompile) outside the timing
        fuser.fuse_frame(f, poses[f.index])
    print(json.dumps({"ready": True, "warmup_s": time.perf_counter() - t0, "file": sys.modules["spark_cli"].__file__}), flush=True)
    for line in sys.stdin:
        f = fr[int(line)]
        w0, c0 = time.perf_counter(), time.process_time()
        n = len(fuser.fuse_frame(f, poses[f.index]))
        print(json.dumps({"wall": time.perf_counter() - w0, "cpu": time.process_time() - c0, "points": n}), flush=True)


def stats(x: list[float]) -> dict:
    s = sorted(x)
    return {"min": s[0] * 1e3, "median": s[len(s) // 2] * 1e3}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", type=Path, required=False, help="tree of the base version (a checkout with spark_cli/)")
    ap.add_argument("--tree", type=Path, default=REPO, help="tree timed as 'this' (default: the tree of this script)")
    ap.add_argument("--modes", default="on,off", help="fuse.compile modes to compare (on: compiled kernels, off: eager)")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--passes", type=int, default=5, help="interleaved passes over the frames")
    ap.add_argument("--root", type=Path, default=REPO / "out/bench/quality")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--worker", nargs=3, default=None, help=argparse.SUPPRESS)  # internal: rig compile frames
    args = ap.parse_args(argv)
    if args.worker:
        return worker(args.worker[0], args.worker[1], int(args.worker[2]))
    if args.base is None:
        ap.error("--base is required")
    sys.path.insert(0, str(REPO / "bench"))
    from fusion_quality import ensure_rig

    rig = ensure_rig(args.root.resolve(), "dynamic", 0, 640, 480, 8, max(args.frames, 4))
    trees = {"base": args.base.resolve(), "this": args.tree.resolve()}
    load0 = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}; rig {rig}", flush=True)
    out = {"load_start": load0, "rig": str(rig), "modes": {}}
    for mode in args.modes.split(","):
        procs = {}
        for name, tree in trees.items():
            env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
            cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(rig), mode, str(args.frames)]
            procs[name] = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=tree)
        for name, p in procs.items():  # warm-ups run side by side; only the timed frames are interleaved
            r = json.loads(p.stdout.readline())
            print(f"  {mode} {name}: ready after {r['warmup_s']:.1f} s ({r['file']})", flush=True)
        rec = {k: {"wall": [], "cpu": [], "points": []} for k in trees}
        for ps in range(args.passes):
            for i in range(args.frames):
                order = list(procs) if (ps + i) % 2 == 0 else list(procs)[::-1]  # A B, then B A: no position bias
                for name in order:
                    p = procs[name]
                    p.stdin.write(f"{i}\n")
                    p.stdin.flush()
                    r = json.loads(p.stdout.readline())
                    for k in ("wall", "cpu", "points"):
                        rec[name][k].append(r[k])
        for p in procs.values():
            p.stdin.close()
            p.wait()
        res = {name: {"wall_ms": stats(r["wall"]), "cpu_ms": stats(r["cpu"]), "points": sum(r["points"]) / len(r["points"])} for name, r in rec.items()}
        # Per-frame ratios of the interleaved pairs: the two runs of a pair saw nearly the same load.
        pair = {k: sorted(t / b for t, b in zip(rec["this"][k], rec["base"][k])) for k in ("wall", "cpu")}
        res["ratio"] = {
            **{f"{k}_min": res["this"][f"{k}_ms"]["min"] / res["base"][f"{k}_ms"]["min"] for k in ("wall", "cpu")},
            **{f"{k}_median": res["this"][f"{k}_ms"]["median"] / res["base"][f"{k}_ms"]["median"] for k in ("wall", "cpu")},
            **{f"{k}_pair_median": v[len(v) // 2] for k, v in pair.items()},
        }
        res["samples"] = len(rec["this"]["wall"])
        out["modes"][mode] = res
        print(f"compile={mode}: {res['samples']} frames each, ms per frame (min / median)")
        for name in trees:
            r = res[name]
            print(f"  {name:5s} wall {r['wall_ms']['min']:7.1f} / {r['wall_ms']['median']:7.1f}   CPU {r['cpu_ms']['min']:7.1f} / {r['cpu_ms']['median']:7.1f}   points {r['points']:.0f}")
        q = res["ratio"]
        print(f"  this / base: wall min {q['wall_min']:.3f} median {q['wall_median']:.3f} pair-median {q['wall_pair_median']:.3f};"
              f"  CPU min {q['cpu_min']:.3f} median {q['cpu_median']:.3f} pair-median {q['cpu_pair_median']:.3f}", flush=True)
    out["load_end"] = os.getloadavg()
    print(f"load average at the end {out['load_end'][0]:.2f} (start {load0[0]:.2f})")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
