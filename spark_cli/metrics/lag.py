"""Lag of moving objects: what a temporal filter that smears would show and E_temp (static points only) cannot.

Points of a frame's output that belong to a moving object: within `margin` of the gt dynamic mesh of the
current frame t or of the previous frame t-1 (a point left behind at the old position, a ghost, is one of
them). Their error: the distance to the gt surface of the *current* frame (its dynamic mesh, or the static
scene where such a point lies on the floor beside a foot: the margin's share of static points is not an error). lag = the median of that
distance (m); a stateless fusion has the sensor's error there, a smearing filter adds the motion.
The other points are static: their median distance to the gt surface is the static accuracy a temporal
filter should improve.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class LagResult:
    median_m: float  # nan when no output point lies on a moving object
    points: int  # output points on a moving object (t or t-1)
    static_median_m: float = float("nan")  # median distance of the other points to the gt surface

    @property
    def mm(self) -> float:
        return self.median_m * 1000.0


def moving_lag(pts_gt: np.ndarray, cur, prev, margin: float) -> LagResult:
    """pts_gt (M,3) in the gt world (subsampled by the caller); cur, prev: FrameSurface of frames t and t-1
    (prev None at the first frame)."""
    nan = float("nan")
    if len(pts_gt) == 0 or cur is None:
        return LagResult(nan, 0)
    d = cur.dynamic_distance(pts_gt)
    near = d <= margin
    if prev is not None:
        near |= prev.dynamic_distance(pts_gt) <= margin
    err = cur.distance(pts_gt)
    static = err[~near]
    static_med = float(np.median(static)) if len(static) else nan
    x = err[near]
    x = x[np.isfinite(x)]
    return LagResult(float(np.median(x)) if len(x) else nan, int(len(x)), static_med)
