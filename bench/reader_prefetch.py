"""Reader prefetch vs plain random access: does decoding overlap compute? (python bench/reader_prefetch.py)

Builds a temporary rig (CAMS cameras, FRAMES frames, 640x480 JPEG color + PNG depth), then runs the same
per-frame compute (back-projection + a few matrix products in torch, one thread) twice:
  sequential: frame = reader[t]; compute(frame)
  stream:     for frame in reader.stream(prefetch): compute(frame)
and prints both wall times and their ratio. Numbers are noisy on a shared machine: repeat and compare ratios.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from spark_cli.geometry.projection import backproject
from spark_cli.rig.format import CameraSpec, Intrinsics, RigSpec, save_rig
from spark_cli.rig.reader import RigReader


def make_rig(root: Path, cams: int, frames: int) -> None:
    rng = np.random.default_rng(0)
    specs = [CameraSpec(f"cam{c:02d}", 640, 480, Intrinsics(525.0, 525.0, 319.5, 239.5)) for c in range(cams)]
    save_rig(RigSpec("bench", 30.0, specs, 1000.0, root), root)
    color = (rng.random((480, 640, 3)) * 255).astype(np.uint8)
    depth = (500 + rng.random((480, 640)) * 3000).astype(np.uint16)
    for c in range(cams):
        (root / f"cam{c:02d}/color").mkdir(parents=True)
        (root / f"cam{c:02d}/depth").mkdir()
        for t in range(frames):
            cv2.imwrite(str(root / f"cam{c:02d}/color/{t:06d}.jpg"), np.roll(color, t, axis=1))
            cv2.imwrite(str(root / f"cam{c:02d}/depth/{t:06d}.png"), np.roll(depth, t, axis=0))


def compute(frame, reps: int) -> float:
    K = torch.from_numpy(frame.K).float()
    d = torch.from_numpy(np.stack(frame.depth))
    pts = backproject(d, K).reshape(len(frame.depth), -1, 3)
    acc = 0.0
    for _ in range(reps):
        acc += float((pts @ torch.eye(3)).square().mean())
    return acc


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cams", type=int, default=4)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--reps", type=int, default=10, help="compute per frame (matrix products)")
    ap.add_argument("--prefetch", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "rig"
        make_rig(root, a.cams, a.frames)
        reader = RigReader(root, threads=a.threads)
        compute(reader[0], a.reps)  # warm-up
        t0 = time.perf_counter()
        for t in range(len(reader)):
            compute(reader[t], a.reps)
        seq = time.perf_counter() - t0
        t0 = time.perf_counter()
        for frame in reader.stream(prefetch=a.prefetch):
            compute(frame, a.reps)
        pre = time.perf_counter() - t0
    n = a.cams * a.frames
    print(f"{a.cams} cams x {a.frames} frames 640x480, decode threads {a.threads}, prefetch {a.prefetch}")
    print(f"sequential  {seq:.2f} s  ({n / seq:.1f} images/s)")
    print(f"stream      {pre:.2f} s  ({n / pre:.1f} images/s)")
    print(f"speed-up    {seq / pre:.2f}x")


if __name__ == "__main__":
    main()
