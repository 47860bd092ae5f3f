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
