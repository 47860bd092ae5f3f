"""Pick the torch device for fusion: 'auto' = CUDA when available, else CPU."""

from __future__ import annotations

import torch

from spark_cli.errors import SparkError


def resolve_device(name: str | None) -> torch.device:
    name = (name or "auto").lower()
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise SparkError("CUDA requested but torch sees no CUDA device (use --device cpu or auto)", "--device")
        return torch.device(name)
    if name == "cpu":
        return torch.device("cpu")
    raise SparkError(f"unknown device {name!r} (auto | cpu | cuda)", "--device")


def synchronize(device: torch.device) -> None:
    """Wait for queued GPU work, so timings measure compute and not kernel launches."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def tune_malloc() -> bool:
    """Keep freed large blocks in the heap (glibc): per-frame temporaries of the same sizes are then reused
    instead of being unmapped and page-faulted in again on every op, which costs up to ~10x on elementwise
    ops of frame-sized tensors. Memory stays flat (the same sizes repeat every frame). False if not glibc."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
        return bool(libc.mallopt(M_MMAP_THRESHOLD, 1 << 30)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 1 << 30))
    except (OSError, AttributeError):
        return False
