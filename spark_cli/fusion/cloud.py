"""The per-frame output of every fusion method (SPARK and the baselines), in world coordinates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# One point as 20 packed bytes, little-endian: the binary PLY vertex record (io/ply.py writes these bytes as they are).
RECORD = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("confidence", "<f4"), ("views", "u1")])


@dataclass
class FusedCloud:
    points: np.ndarray  # (M,3) float32, metres, world frame
    colors: np.ndarray  # (M,3) uint8 RGB
    confidence: np.ndarray | None = None  # (M,) float32 in [0,1]
    views: np.ndarray | None = None  # (M,) uint8: number of agreeing views
    # (M,) RECORD where the fusion wrote the points in that layout itself: the fields above are views of it (strided),
    # and the PLY writer writes its bytes without building records again (15-17 ms of CPU per 8 x VGA frame).
    records: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    @classmethod
    def from_records(cls, rec: np.ndarray, views: np.ndarray | None = None) -> "FusedCloud":
        """A cloud whose fields are views of `rec` ((M,) RECORD, or its (M, 20) bytes / (M, 5) 32-bit words);
        `views`: the same values as rec's views, contiguous (a mean over a 20-byte stride reads every cache line of
        the records: 1.9 against 0.55 ms at 1.3 M points)."""
        rec = np.ascontiguousarray(rec).reshape(-1).view(np.uint8).view(RECORD)
        n, s = len(rec), RECORD.itemsize
        view = lambda dtype, offset, shape, strides: np.ndarray(shape, dtype, rec, offset, strides) if n else np.zeros(shape, dtype)
        views = view("u1", 19, (n,), (s,)) if views is None else views
        return cls(view("<f4", 0, (n, 3), (s, 4)), view("u1", 12, (n, 3), (s, 1)), view("<f4", 15, (n,), (s,)), views, rec)

