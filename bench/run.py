"""Benchmark: `spark run` (decode + GMAC online + FUSE-Flow + PLY write) and `spark fuse` end to end, per stage.

    .venv/bin/python bench/run.py                     # 8 cameras 640x480, dynamic scene, Kinect noise, 40 frames
    .venv/bin/python bench/run.py --frames 20 --skip-png

The rig is rendered once (out/bench/live8-vga) and copied once into the raw .npy container (-npy: the same pixels),
its extrinsics calibrated once by `spark calibrate` (the runs start from them: `spark run --extrinsics`; the start
itself is reported as start_s). The compiled fusion kernels are built once before timing (they are shared by every
FuseFlow of the process), so every row is steady state.

Printed (and OUT/run_bench.json): (1) each stage alone on one thread - CPU ms per frame (thread time, what the
stage costs whatever the load) and wall ms; (2) end-to-end rows: FPS and the stage budget in wall ms per frame
(decode, write and rerun run on their own threads, overlapped with GMAC / fuse; idle = the loop waiting for frames);
(3) ratios to the PNG rows and to the targets. The 1-minute load average is printed with every row: on a shared
machine the numbers are provisional; rerun on a quiet one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# SPARK_BENCH_CODE=DIR: import spark_cli from DIR instead of this tree (--baseline runs main's code this way)
sys.path.insert(0, os.environ.get("SPARK_BENCH_CODE") or str(Path(__file__).resolve().parents[1]))
if not os.environ.get("SPARK_BENCH_NO_ENV_DEFAULTS"):  # the environment the CLI sets before torch loads (--env-ab's "unset" arm skips it)
    try:
        from spark_cli.live.threads import omp_environment

        omp_environment()
    except ImportError:  # code from before it (a --baseline checkout): as its CLI ran
        pass

from spark_cli.config import SparkConfig, SynthConfig  # noqa: E402
from spark_cli.fusion.fuseflow import FuseFlow  # noqa: E402
from spark_cli.fusion.temporal import TemporalStage  # noqa: E402
from spark_cli.io.extrinsics import load_extrinsics  # noqa: E402
from spark_cli.io.ply import write_ply  # noqa: E402
from spark_cli.live.session import STAGES, run_live  # noqa: E402
from spark_cli.live.tracker import GmacTracker  # noqa: E402
from spark_cli.pipeline import FusePipeline  # noqa: E402
from spark_cli.rig.container import convert_rig  # noqa: E402
from spark_cli.rig.reader import RigReader  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TARGETS = {"spark run": 8.0, "spark fuse": 10.0}


def load() -> float:
    return round(os.getloadavg()[0], 2)


def ensure_rigs(png: Path, frames: int) -> tuple[Path, Path, Path]:
    if not (png / "rig.yaml").is_file():
        from spark_cli.synth import generate

        print(f"rendering {png} (8 cameras, {frames} frames, 640x480, dynamic, kinect noise) ...", flush=True)
        generate(png, SynthConfig(scene="dynamic", cams=8, frames=frames, width=640, height=480, noise="kinect", seed=0, perturb="5deg,10cm"),
                 progress=True)
    npy = png.with_name(png.name + "-npy")
    if not (npy / "rig.yaml").is_file():
        print(f"copying {png} into the .npy container -> {npy}", flush=True)
        convert_rig(png, npy, progress=True)
    ex = png.with_name(png.name + "-calib.json")
    if not ex.is_file():
        from spark_cli.calib.runner import calibrate_rig

        print("calibrating once (spark calibrate, from nothing) ...", flush=True)
        calibrate_rig(png, SparkConfig().calib, out=ex, progress=False)
    return png, npy, ex


def cpu_wall(fn, reps: int) -> tuple[float, float]:
    """Mean thread-CPU ms and wall ms of fn() over reps calls (after one untimed call)."""
    fn()
    c0, w0 = time.thread_time(), time.perf_counter()
    for _ in range(reps):
        fn()
    return 1000 * (time.thread_time() - c0) / reps, 1000 * (time.perf_counter() - w0) / reps


def isolated_stages(png: Path, npy: Path, ex_path: Path, reps: int, out: Path) -> dict:
    """Each stage alone, on this thread (fusion: 1 torch thread, thread time = its CPU; 2 threads: wall only)."""
    import torch

    rows = {}
    rp, rn = RigReader(png), RigReader(npy)
    it = iter(range(1, len(rp)))
    rows["decode PNG (16 images)"] = cpu_wall(lambda: rp[next(it) % len(rp)], reps)
    it = iter(range(1, len(rn)))
    rows["decode .npy (16 images)"] = cpu_wall(lambda: rn[next(it) % len(rn)], reps)
    ex = load_extrinsics(ex_path)
    frames = [rn[p] for p in range(min(len(rn), reps + 3))]
    tr = GmacTracker(rn.rig, SparkConfig().calib, ex.at(0, rn.rig.ids), str(ex_path))
    tr.start(frames[:2])
    it = iter(frames[1:])
    rows["GMAC online step"] = cpu_wall(lambda: tr.step(next(it)), reps)
    cfg = dataclasses.replace(SparkConfig().fuse, compile="on")
    fuser = FuseFlow(cfg, [rn.rig.camera(c) for c in tr.ids], "cpu")
    poses = ex.at(0, tr.ids)
    cloud = {}
    for threads in (1, 2):
        fuser.threads = threads
        it = iter(frames[1:])
        key = f"fuse, compiled, {threads} thread{'s' * (threads > 1)}"
        rows[key] = cpu_wall(lambda: cloud.setdefault("c", fuser.fuse_frame(next(it), poses)), reps)
        if threads > 1:  # thread time counts only this thread of the parallel region: wall is the figure
            rows[key] = (float("nan"), rows[key][1])
    torch.set_num_threads(torch.get_num_threads())
    path = out / "write_test.ply"
    rows[f"PLY write ({len(cloud['c']) / 1e3:.0f} k points)"] = cpu_wall(lambda: write_ply(path, cloud["c"]), reps)
    path.unlink(missing_ok=True)
    return {k: {"cpu_ms": round(c, 1), "wall_ms": round(w, 1), "load": load()} for k, (c, w) in rows.items()}


def warm_compile(npy: Path, ex_path: Path) -> float:
    """Build the compiled kernels once (shared by every FuseFlow and TemporalStage of the process): rows below are
    steady state. The temporal stage's two kernels too: without them every `spark fuse` row compiled them inside
    its timed frames (~2 s of CPU, 0.1 s per frame of a 20-frame row)."""
    r = RigReader(npy)
    cfg = SparkConfig()
    t0 = time.perf_counter()
    FuseFlow(dataclasses.replace(cfg.fuse, compile="on"), r.cameras, "cpu").fuse_frame(r[0], load_extrinsics(ex_path).at(0, r.rig.ids))
    if not cfg.temporal.stateless:
        stage = TemporalStage(cfg.temporal, cfg.fuse, "cpu", compiled=True)
        for p in range(min(2, len(r))):
            stage.step(p, r[p].depth)
    return time.perf_counter() - t0


def process_cpu() -> float:
    """Seconds of CPU (user + system, every thread) this process has used."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def fuse_row(rig: Path, ex: Path, frames: int, out: Path, threads: int, overlap: str = "auto") -> dict:
    cfg = SparkConfig()
    cfg.fuse.compile, cfg.fuse.threads = "on", threads
    cfg.live.overlap = overlap  # the temporal stage on its own thread (code without the knob: nothing reads it)
    l0, c0 = load(), process_cpu()
    pipe = FusePipeline(rig, cfg, frames=slice(0, frames), extrinsics_path=ex, out_dir=out)
    s = pipe.run(progress=False)
    n = s["frames"]
    cpu = 1000 * (process_cpu() - c0) / n
    used = "fixed" if pipe.governor is None else {c: round(1000 * m, 1) for c, m in pipe.governor.mean.items() if m is not None}
    temporal = s.get("temporal_seconds") or 0.0  # the filter (temporal stage): on its own thread since run 5
    fuse = s["compute_seconds"] - temporal
    stages = {"decode": None, "gmac": 0.0, "filter": 1000 * temporal / n, "fuse": 1000 * fuse / n, "write": 1000 * s["write_seconds"] / n,
              "rerun": 0.0, "idle": 1000 * (s["wall_seconds"] - fuse) / n}  # idle: the fusing thread not fusing
    return {"fps": s["end_to_end_fps"], "end_to_end_fps": s["end_to_end_fps"], "stages_ms": stages, "cpu_ms": cpu, "overlap": s.get("overlap"),
            "threads": threads or f"governor, ms by threads {used}", "load": [l0, load()], "frames": n}


def run_row(rig: Path, ex: Path, frames: int, out: Path, quiet: bool = True, rerun: bool = False, overlap: str = "auto", threads: int = 0) -> dict:
    cfg = SparkConfig()
    cfg.fuse.compile, cfg.fuse.threads = "on", threads
    cfg.live.quiet_fuse = quiet
    cfg.live.overlap = overlap  # (code without the knob: an attribute nothing reads)
    l0, c0 = load(), process_cpu()
    s = run_live(rig, cfg, frames=slice(0, frames), extrinsics=ex, out_dir=out, rerun_path=out / "run.rrd" if rerun else None, progress=False, overwrite=True,
                 echo=lambda m: None)
    n, m = s["frames"], max(1, s["steady_frames"])
    cpu = 1000 * (process_cpu() - c0) / n  # includes the tracker's start (--extrinsics: one refinement)
    stages = {k: 1000 * v / n for k, v in s["stage_seconds"].items()}
    stages.update({k: 1000 * v / m for k, v in s["steady_stage_seconds"].items()})  # the frames steady_fps counts
    return {"fps": s["steady_fps"], "end_to_end_fps": s["end_to_end_fps"], "start_s": s["start_seconds"], "stages_ms": stages, "cpu_ms": cpu, "threads": s["fuse_threads"], "overlap": s.get("overlap"), "load": [l0, load()], "frames": n}


def cpu_bound(iso: dict, cores: int = 2) -> dict:
    """Upper bound on FPS from the stages' measured CPU alone: if they packed perfectly onto `cores` cores."""
    get = lambda prefix: next(v["cpu_ms"] for k, v in iso.items() if k.startswith(prefix))
    fuse, write, gmac = get("fuse, compiled, 1 thread"), get("PLY write"), get("GMAC")
    out = {}
    for container, dec in (("PNG", get("decode PNG")), (".npy", get("decode .npy"))):
        for cmd, parts in (("spark fuse", dec + fuse + write), ("spark run", dec + gmac + fuse + write)):
            out[f"{cmd} | {container}"] = {"cpu_ms": round(parts, 1), "fps_bound": round(1000 * cores / parts, 2)}
    return out


def fmt(v, spec=".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def plan_rows(png: Path, npy: Path, ex: Path, frames: int, rerun: bool) -> dict:
    """short key -> (command, container, setting, fn(out dir) -> row)."""
    plan = {"fuse-png": ("spark fuse", "PNG", "auto", lambda o: fuse_row(png, ex, frames, o, 0)),
            "fuse-npy": ("spark fuse", ".npy", "auto", lambda o: fuse_row(npy, ex, frames, o, 0)),
            "fuse-npy-t1": ("spark fuse", ".npy", "fuse.threads 1", lambda o: fuse_row(npy, ex, frames, o, 1)),
            "fuse-npy-t2": ("spark fuse", ".npy", "fuse.threads 2", lambda o: fuse_row(npy, ex, frames, o, 2)),
            "fuse-npy-nooverlap": ("spark fuse", ".npy", "auto, live.overlap off", lambda o: fuse_row(npy, ex, frames, o, 0, overlap="off")),
            "run-png": ("spark run", "PNG", "auto", lambda o: run_row(png, ex, frames, o)),
            "run-npy": ("spark run", ".npy", "auto", lambda o: run_row(npy, ex, frames, o)),
            "run-npy-t1": ("spark run", ".npy", "fuse.threads 1", lambda o: run_row(npy, ex, frames, o, threads=1)),
            "run-npy-noquiet": ("spark run", ".npy", "auto, live.quiet_fuse off", lambda o: run_row(npy, ex, frames, o, quiet=False)),
            "run-npy-nooverlap": ("spark run", ".npy", "auto, live.overlap off", lambda o: run_row(npy, ex, frames, o, overlap="off"))}
    if rerun:
        plan["run-npy-rerun"] = ("spark run", ".npy", "auto + --rerun", lambda o: run_row(npy, ex, frames, o, rerun=True))
    return plan


def one_row_in_subprocess(a, key: str, code: str | None, out: Path, env_set: dict | None = None) -> dict:
    """Row `key` in a fresh process importing spark_cli from `code` (None: this tree), its environment changed by
    `env_set` (name -> value, None: removed): back-to-back comparisons of two versions of the code, or of two
    environments (variables read when torch loads), under the same load."""
    env = dict(os.environ, SPARK_BENCH_CODE=code or "")
    for k, v in (env_set or {}).items():
        env.pop(k, None) if v is None else env.__setitem__(k, v)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", key, "--rig", str(a.rig), "--frames", str(a.frames), "--out", str(out)]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    line = next((x for x in p.stdout.splitlines()[::-1] if x.startswith("ROW ")), None)
    if line is None:
        raise RuntimeError(f"row {key} with code {code or 'this tree'} failed: {p.stderr[-2000:]}")
    return json.loads(line[4:])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rig", type=Path, default=REPO / "out/bench/live8-vga", help="8-camera VGA rig (rendered if missing)")
    ap.add_argument("--frames", type=int, default=40, help="frames per end-to-end row (and rendered)")
    ap.add_argument("--reps", type=int, default=8, help="frames per isolated stage timing")
    ap.add_argument("--skip-png", action="store_true", help="only the .npy rows")
    ap.add_argument("--skip-isolated", action="store_true", help="no per-stage timings, only the end-to-end rows")
    ap.add_argument("--rows", default="", help="comma-separated row keys (fuse-png, fuse-npy, fuse-npy-t2, run-png, run-npy, "
                                               "run-npy-noquiet, run-npy-nooverlap, fuse-npy-nooverlap, run-npy-rerun, fuse-npy-t1, run-npy-t1); default: all but nooverlap and t1")
    ap.add_argument("--rerun", action="store_true", help="add a `spark run --rerun` row")
    ap.add_argument("--repeats", type=int, default=1, help="run the rows this many times, interleaved; the best FPS of each is kept")
    ap.add_argument("--baseline", default="", help="a checkout of other code (e.g. /work/main): every row runs with its code and "
                                                  "this tree's, back to back, each in a fresh process")
    ap.add_argument("--env-ab", default="", metavar="VAR=VALUE", help="every row runs twice back to back, each in a fresh process: with VAR "
                                                                    "unset (and the CLI's own default for it not applied) and with VAR=VALUE (e.g. OMP_WAIT_POLICY=PASSIVE)")
    ap.add_argument("--one", default="", help=argparse.SUPPRESS)  # internal: one row in this process, printed as JSON
    ap.add_argument("--out", type=Path, default=REPO / "out/bench/run")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    png, npy, ex = ensure_rigs(a.rig, a.frames)
    plan = plan_rows(png, npy, ex, a.frames, a.rerun or a.rows.find("rerun") >= 0)
    if a.one:
        warm_compile(npy, ex)
        r = plan[a.one][3](a.out / "row")
        shutil.rmtree(a.out / "row", ignore_errors=True)
        print("ROW " + json.dumps(r))
        return r
    res = {"machine": {"cores": os.cpu_count(), "load_start": load()}}
    if not (a.baseline or a.env_ab):
        print(f"compiling the fusion kernels once: {warm_compile(npy, ex):.1f} s (load {load()})", flush=True)
    if not a.skip_isolated:
        res["isolated"] = isolated_stages(png, npy, ex, a.reps, a.out)
        print("\n## Each stage alone (one thread; 8 cameras 640x480)\n\n| stage | CPU ms / frame | wall ms / frame | load |\n|---|---|---|---|")
        for k, v in res["isolated"].items():
            print(f"| {k} | {fmt(v['cpu_ms'])} | {fmt(v['wall_ms'])} | {v['load']} |")
        res["cpu_bound"] = cpu_bound(res["isolated"])
        print("\n## CPU per frame, all stages (one thread each), and the FPS bound on 2 cores if they packed perfectly\n")
        print("| command | container | CPU ms / frame | FPS bound (2 cores) | vs target |\n|---|---|---|---|---|")
        for k, v in res["cpu_bound"].items():
            print(f"| {k} | {v['cpu_ms']} | {v['fps_bound']} | {v['fps_bound'] / TARGETS[k.split(' | ')[0]]:.2f}x |")
    keys = [k.strip() for k in a.rows.split(",") if k.strip()] or [k for k in plan if k not in ("run-npy-nooverlap", "fuse-npy-nooverlap", "fuse-npy-t1", "run-npy-t1")]
    keys = [k for k in keys if not (a.skip_png and k.endswith("png"))]
    # (label, code, environment changes): the first is the reference of the "vs baseline" column
    versions = [("baseline", a.baseline, None), ("this", None, None)] if a.baseline else [("this", None, None)]
    if a.env_ab:
        var, _, value = a.env_ab.partition("=")
        label = lambda n, what: f"{n} {what}" if a.baseline else what
        versions = [(label(n, f"{var} unset"), c, {var: None, "SPARK_BENCH_NO_ENV_DEFAULTS": "1"}) for n, c, _ in versions] + \
                   [(label(n, a.env_ab), c, {var: value}) for n, c, _ in versions]
    sub = len(versions) > 1
    rows = {}
    for rep in range(a.repeats):  # interleaved, so that a load change hits every row alike
        for key in keys:
            cmd, container, setting, fn = plan[key]
            for version, code, env_set in versions if rep % 2 == 0 else versions[::-1]:  # A B, then B A
                name = f"{cmd} | {container} | {setting}" + (f" | {version}" if sub else "")
                print(f"running {name} (repeat {rep + 1}/{a.repeats}) ...", flush=True)
                out = a.out / f"row-{key}-{version.replace(' ', '_')}"
                r = one_row_in_subprocess(a, key, code, out, env_set) if sub else fn(out)
                shutil.rmtree(out, ignore_errors=True)
                print(f"  -> {fmt(r['fps'], '.2f')} FPS, CPU {fmt(r.get('cpu_ms'))} ms/frame, stages ms "
                      + ", ".join(f"{k} {fmt(r['stages_ms'].get(k))}" for k in STAGES) + f", threads {r['threads']}, load {r['load']}", flush=True)
                if name not in rows or (r["fps"] or 0) > (rows[name]["fps"] or 0):
                    rows[name] = r
                res["rows"] = rows
                (a.out / "run_bench.json").write_text(json.dumps(res, indent=1))  # partial results survive a cut-off run
    print("\n## End to end (steady state; stage budget in wall ms per frame; CPU = the process, every thread)\n")
    print("| command | container | threads | code | FPS | vs target | vs baseline | CPU ms / frame | " + " | ".join(STAGES) + " | fuse threads used | load (start, end) |")
    print("|---|---|---|---|---|---|---|---|" + "---|" * len(STAGES) + "---|---|")
    for name, r in rows.items():
        cmd, container, setting, *v = name.split(" | ")
        version = v[0] if v else "this"
        base = rows.get(f"{cmd} | {container} | {setting} | {versions[0][0]}") if sub else None
        ratio = r["fps"] / base["fps"] if base and base["fps"] and r["fps"] else None
        st = " | ".join(fmt(r["stages_ms"].get(k)) for k in STAGES)
        print(f"| {cmd} | {container} | {setting} | {version} | {fmt(r['fps'], '.2f')} | {fmt(r['fps'] / TARGETS[cmd] if r['fps'] else None, '.2f')}x | "
              f"{fmt(ratio, '.2f')}x | {fmt(r.get('cpu_ms'))} | {st} | {r['threads']} | {r['load'][0]}, {r['load'][1]} |")
    res["machine"]["load_end"] = load()
    (a.out / "run_bench.json").write_text(json.dumps(res, indent=1))
    print(f"\nwrote {a.out / 'run_bench.json'}")
    return res


if __name__ == "__main__":
    main()
