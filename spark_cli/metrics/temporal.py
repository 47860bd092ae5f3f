"""Temporal stability E_temp (paper Eq. 18): mean squared displacement of static points between frames.

P_t: output points of frame t (subsampled, fixed seed) that are static and have a nearest neighbour in the
output of frame t+1 within `radius`; X_{t+1}(p) is that neighbour. Static means: with ground truth, farther
than a margin from the dynamic mesh at t and at t+1 (the caller passes `is_static`); without, the radius
itself is the motion threshold (a point that moved farther has no partner and is left out).
E_temp = mean over P_t of ||X_t(p) - X_{t+1}(p)||^2 (m^2; reported mm^2).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from spark_cli.metrics.geom import subsample


@dataclass
class TempResult:
    mse_m2: float  # nan when no point has a partner
    matched: int  # |P_t|
    static: int  # static points examined (after subsampling and the dynamic filter)

    @property
    def mm2(self) -> float:
        return self.mse_m2 * 1e6


def temporal_stability(
    prev: np.ndarray,
    cur: np.ndarray,
    radius: float,
    max_points: int = 20000,
    seed: int = 0,
    is_static: Callable[[np.ndarray], np.ndarray] | None = None,
) -> TempResult:
    """E_temp between the output clouds of two consecutive frames (see module docstring)."""
    q = subsample(np.asarray(prev, dtype=np.float64), max_points, seed)
    if is_static is not None and len(q):
        q = q[is_static(q)]
    cur = np.asarray(cur, dtype=np.float64)
    if len(q) == 0 or len(cur) == 0:
        return TempResult(float("nan"), 0, len(q))
    dist, _ = cKDTree(cur).query(q, k=1, distance_upper_bound=radius)
    ok = np.isfinite(dist)
    if not ok.any():
        return TempResult(float("nan"), 0, len(q))
    return TempResult(float(np.mean(dist[ok] ** 2)), int(ok.sum()), len(q))
