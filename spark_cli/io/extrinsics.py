"""The extrinsics file `spark calibrate` writes and `spark fuse --extrinsics` reads (JSON).

{"convention": ..., "cameras": [ids], "T_world_cam": {id: 4x4},          final poses
 "per_frame": {"frames": [t...], "T_world_cam": {id: [4x4 per frame]}},  optional, online mode
 "report": {...}}                                                       residuals, events, ...
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spark_cli.errors import SparkError
from spark_cli.io.atomic import atomic_file

CONVENTION = "T_world_cam: camera-to-world 4x4, metres, OpenCV camera axes (x right, y down, z forward)"


@dataclass
class Extrinsics:
    cam_ids: list[str]
    poses: np.ndarray  # (N,4,4) final T_world_cam
    frames: list[int] | None = None  # per-frame series, online mode
    series: np.ndarray | None = None  # (F,N,4,4)
    report: dict = field(default_factory=dict)

    def at(self, t: int, cam_ids: list[str] | None = None) -> np.ndarray:
        """Poses (N,4,4) valid at frame t: the latest per-frame estimate at or before t, else the final one."""
        cols = list(range(len(self.cam_ids))) if cam_ids is None else [self._col(c) for c in cam_ids]
        if self.series is None or not self.frames:
            return self.poses[cols]
        k = int(np.searchsorted(np.asarray(self.frames), t, side="right")) - 1
        return (self.series[max(k, 0)])[cols]

    def _col(self, cam: str) -> int:
        if cam not in self.cam_ids:
            raise SparkError(f"extrinsics have no camera '{cam}' (they have {', '.join(self.cam_ids)})")
        return self.cam_ids.index(cam)


def _mat(x) -> list:
    return [[float(v) for v in row] for row in np.asarray(x)]


def save_extrinsics(ex: Extrinsics, path: str | Path) -> None:
    doc = {"convention": CONVENTION, "cameras": list(ex.cam_ids), "T_world_cam": {c: _mat(ex.poses[i]) for i, c in enumerate(ex.cam_ids)}}
    if ex.series is not None:
        doc["per_frame"] = {"frames": [int(f) for f in ex.frames], "T_world_cam": {c: [_mat(T) for T in ex.series[:, i]] for i, c in enumerate(ex.cam_ids)}}
    doc["report"] = ex.report
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(doc, indent=1, default=_json_default))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def load_extrinsics(path: str | Path) -> Extrinsics:
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        ids = [str(c) for c in doc["cameras"]]
        poses = np.array([doc["T_world_cam"][c] for c in ids], dtype=np.float64)
        frames = series = None
        if "per_frame" in doc:
            frames = [int(f) for f in doc["per_frame"]["frames"]]
            series = np.stack([np.array(doc["per_frame"]["T_world_cam"][c], dtype=np.float64) for c in ids], axis=1)
    except FileNotFoundError:
        raise SparkError("extrinsics file not found", path) from None
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise SparkError(f"not a SPARK extrinsics file ({type(e).__name__}: {e})", path) from None
    if poses.shape != (len(ids), 4, 4) or not np.all(np.isfinite(poses)):
        raise SparkError("T_world_cam entries must be finite 4x4 matrices", path)
    return Extrinsics(ids, poses, frames, series, doc.get("report", {}))
