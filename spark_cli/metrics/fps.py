"""Frame-rate bookkeeping (paper Tables VI/VII) and a description of the machine the numbers came from.

compute-only FPS = frames / time inside the method's fuse call (torch synchronized on CUDA);
end-to-end FPS = frames / (time reading + decoding the frame + the method's fuse call).
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass, field

import torch


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def sync(device: str) -> None:
    """Wait for queued GPU work so a timer measures it (no-op on CPU)."""
    if str(device).startswith("cuda") and torch.cuda.is_available():
        torch.cuda.synchronize()


def machine_info(device: str) -> dict:
    dev = resolve_device(device)
    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "device": dev,
    }
    if dev.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


@dataclass
class FrameTimer:
    """Accumulates per-frame read and compute seconds of one method."""

    read_s: list[float] = field(default_factory=list)
    compute_s: list[float] = field(default_factory=list)

    def add(self, read_s: float, compute_s: float) -> None:
        self.read_s.append(read_s)
        self.compute_s.append(compute_s)

    def summary(self) -> dict:
        n = len(self.compute_s)
        comp, total = sum(self.compute_s), sum(self.read_s) + sum(self.compute_s)
        return {
            "frames": n,
            "fps_compute": n / comp if comp > 0 else None,
            "fps_end_to_end": n / total if total > 0 else None,
            "ms_compute": 1000.0 * comp / n if n else None,
            "ms_read": 1000.0 * sum(self.read_s) / n if n else None,
        }


class stopwatch:
    """`with stopwatch(device) as sw: ...; sw.s` -> seconds, synchronized on CUDA."""

    def __init__(self, device: str = "cpu"):
        self.device = device
        self.s = 0.0

    def __enter__(self):
        sync(self.device)
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        sync(self.device)
        self.s = time.perf_counter() - self._t0
        return False
