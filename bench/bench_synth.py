"""Speed of `spark synth` (8 cameras, 640x480 by default): frames/s of the cached renderer, side by side with
the uncached peer (every frame re-casts and re-shades the static scene, as a naive renderer would).

    .venv/bin/python bench/bench_synth.py [--scene structured|complex|dynamic|random] [--seed 0] [--frames 20] [--cams 8]

Numbers from a shared machine are noisy: run it alone when you can.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from spark_cli.config import SynthConfig
from spark_cli.synth import generate
from spark_cli.synth.generate import make_scene
from spark_cli.synth.layout import kinect_intrinsics
from spark_cli.synth.render import MeshRaycaster, make_rays


def run_generate(cfg: SynthConfig) -> tuple[float, float]:
    """(total seconds, seconds of the first frame) for a full generate() run into a temporary directory."""
    with tempfile.TemporaryDirectory() as d:
        first = SynthConfig(**{**cfg.__dict__, "frames": 1})
        t0 = time.perf_counter()
        generate(Path(d) / "one", first, progress=False)
        t1 = time.perf_counter()
        generate(Path(d) / "all", cfg, progress=False)
        t2 = time.perf_counter()
    return t2 - t1, t1 - t0


def run_naive(cfg: SynthConfig, frames: int) -> float:
    """Seconds per frame of re-casting and re-shading everything (no cache, no files): the peer."""
    scene = make_scene(cfg)
    caster = MeshRaycaster(scene.static, cfg.seed)
    P = scene.poses
    K = kinect_intrinsics(cfg.width, cfg.height).K
    t0 = time.perf_counter()
    for _ in range(frames):
        caster.cast(make_rays(P, K, cfg.height, cfg.width))
    return (time.perf_counter() - t0) / frames


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="structured")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--cams", type=int, default=8)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--noise", default="kinect")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cfg = SynthConfig(scene=a.scene, cams=a.cams, frames=a.frames, width=a.width, height=a.height, noise=a.noise, seed=a.seed,
                      random_cams=a.cams)
    total, first = run_generate(cfg)
    steady = (total - first) / max(a.frames - 1, 1)
    naive = run_naive(cfg, 2)
    print(f"scene {a.scene}, {a.cams} cams {a.width}x{a.height}, noise {a.noise}, {a.frames} frames")
    print(f"spark synth : {a.frames / total:6.2f} frames/s overall ({total:.1f} s; first frame {first:.1f} s; then {1 / steady:.2f} frames/s)")
    print(f"naive render: {1 / naive:6.2f} frames/s (cast + shade every frame, no noise, no files)")
    print(f"ratio (steady spark synth / naive): {naive / steady:.1f}x")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
