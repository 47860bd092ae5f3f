"""The per-frame output of every fusion method (SPARK and the baselines), in world coordinates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class FusedCloud:
    points: np.ndarray  # (M,3) float32, metres, world frame
    colors: np.ndarray  # (M,3) uint8 RGB
    confidence: np.ndarray | None = None  # (M,) float32 in [0,1]
    views: np.ndarray | None = None  # (M,) uint8: number of agreeing views

    def __len__(self) -> int:
        return len(self.points)
