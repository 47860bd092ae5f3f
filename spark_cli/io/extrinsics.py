"""The extrinsics file `spark calibrate` writes and `spark fuse --extrinsics` reads (JSON).

{"convention": ..., "cameras": [ids], "T_world_cam": {id: 4x4},          final poses of the calibrated cameras
 "per_frame": {"frames": [t...], "T_world_cam": {id: [4x4 per frame]}},  optional, online mode
 "failed": {id: {"reason": str, "T_world_cam": 4x4 or null}},           optional: cameras calibration failed for,
                                                                        with the best-guess pose (not for fusing)
 "report": {...}}                                                       residuals, events, ...
Files without "failed" (older ones) load with no failed cameras.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spark_cli.errors import SparkError
from spark_cli.io.atomic import atomic_file
from spark_cli.validate import not_rigid, read_text, rigid_pose

CONVENTION = "T_world_cam: camera-to-world 4x4, metres, OpenCV camera axes (x right, y down, z forward)"


@dataclass
class Extrinsics:
    cam_ids: list[str]
    poses: np.ndarray  # (N,4,4) final T_world_cam
    frames: list[int] | None = None  # per-frame series, online mode
    series: np.ndarray | None = None  # (F,N,4,4)
    report: dict = field(default_factory=dict)
    failed: dict = field(default_factory=dict)  # id -> (reason, best-guess (4,4) T_world_cam or None)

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
    if ex.failed:
        doc["failed"] = {c: {"reason": r, "T_world_cam": None if T is None else _mat(T)} for c, (r, T) in ex.failed.items()}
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
    """Read and check an extrinsics file: every T_world_cam a rigid 4x4 (scale or shear is refused, as in
    rig.yaml), and a per-frame series with one matrix per camera for every frame of its strictly increasing list."""
    path = Path(path)
    text = read_text(path, "extrinsics file")
    try:
        doc = json.loads(text)
        ids = [str(c) for c in doc["cameras"]]
        poses = np.array([doc["T_world_cam"][c] for c in ids], dtype=np.float64)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise SparkError(f"not a SPARK extrinsics file ({type(e).__name__}: {e})", path) from None
    if poses.shape != (len(ids), 4, 4):
        raise SparkError(f"T_world_cam entries must be 4x4 matrices, got shape {poses.shape[1:]}", path)
    for i in np.flatnonzero(not_rigid(poses)):
        rigid_pose(poses[i], f"T_world_cam.{ids[i]}", path)  # raises, naming the camera and what is wrong
    frames = series = None
    if "per_frame" in doc:
        frames, series = _per_frame(doc["per_frame"], ids, path)
    return Extrinsics(ids, poses, frames, series, doc.get("report", {}), _failed(doc.get("failed", {}), ids, path))


def _failed(doc, ids: list[str], path: Path) -> dict:
    """The failed cameras' reasons and best-guess poses (checked like the others: rigid 4x4 or null)."""
    if not isinstance(doc, dict):
        raise SparkError("'failed' must map camera ids to {reason, T_world_cam}", path)
    out = {}
    for c, v in doc.items():
        if c in ids:
            raise SparkError(f"camera '{c}' is both calibrated and in 'failed'", path)
        if not isinstance(v, dict) or not isinstance(v.get("reason", ""), str):
            raise SparkError(f"failed.{c} must be {{reason, T_world_cam}}", path)
        T = v.get("T_world_cam")
        out[str(c)] = (v.get("reason", ""), None if T is None else rigid_pose(T, f"failed.{c}.T_world_cam", path))
    return out


def _per_frame(pf, ids: list[str], path: Path) -> tuple[list[int], np.ndarray]:
    """(frames, (F,N,4,4) series) of a per_frame section, checked before any frame is fused with it."""
    if not isinstance(pf, dict) or not isinstance(pf.get("frames"), list) or not isinstance(pf.get("T_world_cam"), dict):
        raise SparkError("per_frame must hold 'frames' (a list) and 'T_world_cam' (a mapping camera -> matrices)", path)
    frames = pf["frames"]
    if not frames or not all(isinstance(f, int) and not isinstance(f, bool) and f >= 0 for f in frames):
        raise SparkError("per_frame.frames must be a non-empty list of frame numbers >= 0", path)
    if any(b <= a for a, b in zip(frames, frames[1:])):
        raise SparkError("per_frame.frames must be strictly increasing", path)
    cols = []
    for c in ids:
        if c not in pf["T_world_cam"]:
            raise SparkError(f"per_frame.T_world_cam has no camera '{c}'", path)
        try:
            m = np.array(pf["T_world_cam"][c], dtype=np.float64)
        except (TypeError, ValueError):
            raise SparkError(f"per_frame.T_world_cam.{c} must be a list of 4x4 matrices", path) from None
        if m.ndim != 3 or m.shape[1:] != (4, 4):
            raise SparkError(f"per_frame.T_world_cam.{c} must be a list of 4x4 matrices, got shape {m.shape}", path)
        if len(m) != len(frames):
            raise SparkError(f"per_frame.T_world_cam.{c} has {len(m)} matrices for {len(frames)} frames in per_frame.frames", path)
        bad = np.flatnonzero(not_rigid(m))
        if len(bad):
            rigid_pose(m[bad[0]], f"per_frame.T_world_cam.{c}[{bad[0]}] (frame {frames[bad[0]]})", path)
        cols.append(m)
    return [int(f) for f in frames], np.stack(cols, axis=1)
