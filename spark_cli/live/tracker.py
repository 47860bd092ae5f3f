"""The live loop's pose tracker: GMAC's online filter (Eq. 7, calib/online.py) behind a small interface.

LiveLoop needs only: `needs` (how many first frames the start uses), `start(frames)`, `step(frame)` -> the
world poses (N,4,4) of the tracked cameras `ids`, `pop_events()`, and `extrinsics(...)` for OUT/extrinsics.json.

Two starts:
- from nothing (no --extrinsics): calib.runner.initial, what `spark calibrate --online` does before its per-frame
  loop (verified placement from the priors of `calib.prior`, the joint refinement of the first `calib.frames`
  frames, the failure checks and the final verification, then the online filter from frame 0), so `spark run`
  and `spark calibrate --online` give the same poses (tests/test_run.py).
- from an extrinsics file (--extrinsics, e.g. a previous `spark calibrate`): its poses at the first frame are the
  candidates, verified against the depth like any prior's (calib/verify.py); the refinement runs only at the
  final 2 cm gate, with the same failure checks (a camera the depth contradicts is reported failed, not tracked
  silently wrong).
World frame: as `spark calibrate` (the reference camera's, or rig.yaml's world anchored at the reference camera's
rig.yaml pose); from a file, the file's world (anchored at the reference camera's pose in the file).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from spark_cli.calib import runner
from spark_cli.calib.online import OnlineCalibrator
from spark_cli.calib.solver import Problem, information
from spark_cli.config import CalibConfig
from spark_cli.errors import SparkError
from spark_cli.io.extrinsics import Extrinsics
from spark_cli.rig.format import RigSpec
from spark_cli.rig.reader import Frame


class PoseTracker(Protocol):
    ids: list[str]  # tracked cameras (after start); failed ones are left out

    @property
    def needs(self) -> int: ...

    def start(self, frames: list[Frame]) -> None: ...

    def step(self, frame: Frame) -> np.ndarray: ...

    def pop_events(self) -> list[dict]: ...

    def extrinsics(self, frames: list[int], series: np.ndarray) -> Extrinsics: ...


def _torch_single_thread():
    """GMAC's per-pair tensors are small: intra-op threads cost more than they save (calib/runner.py)."""
    import contextlib

    import torch

    @contextlib.contextmanager
    def ctx():
        before = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            yield
        finally:
            torch.set_num_threads(before)

    return ctx()


class GmacTracker:
    """Online GMAC over the cameras of `rig`; `start_poses` (N,4,4 world, e.g. from --extrinsics) or None."""

    def __init__(self, rig: RigSpec, cfg: CalibConfig, start_poses: np.ndarray | None = None, start_source: str = ""):
        if len(rig.cameras) < 2:
            raise SparkError("the live loop calibrates online: it needs at least two cameras", rig.root / "rig.yaml")
        if cfg.ref and cfg.ref not in rig.ids:
            raise SparkError(f"reference camera '{cfg.ref}' not in the rig ({', '.join(rig.ids)})", rig.root / "rig.yaml")
        self.rig, self.cfg = rig, cfg
        self.ref = rig.ids.index(cfg.ref) if cfg.ref else 0
        self.start_poses = None if start_poses is None else np.asarray(start_poses, np.float64)
        self.start_source = start_source
        self.oc: OnlineCalibrator | None = None
        self.keep: list[int] = []
        self.ids: list[str] = []
        self.anchor = np.eye(4)
        self.report: dict = {}
        self.failed: dict = {}
        self._seen = 0

    @property
    def needs(self) -> int:
        return max(1, self.cfg.frames)

    def start(self, frames: list[Frame]) -> None:
        with _torch_single_thread():
            self._start(frames)

    def _start(self, frames: list[Frame]) -> None:
        cfg, rig, ref = self.cfg, self.rig, self.ref
        ids, n = rig.ids, len(rig.ids)
        st = runner.initial(frames, ref, cfg, rig.color_registered, online=True, start_poses=self.start_poses,
                            start_source=self.start_source, root=rig.root)
        if self.start_poses is None:
            anchor = rig.cameras[ref].T_world_cam
            self.anchor = np.eye(4) if anchor is None else anchor
            kind = cfg.prior
        else:
            self.anchor = self.start_poses[ref]
            kind = "extrinsics"
        T, active, failed = st.T, st.active, st.failed
        free = [k for k in active if k != ref]
        H0 = information(Problem(T, free, frames[0].K, None, st.assoc, lam=1.0, robust_k=cfg.robust_k)) if free else np.zeros((n, 6, 6))
        self.oc = OnlineCalibrator(T, active, ref, st.prior_poses, st.prior.covs, H0, cfg, "full", rig.color_registered, ids)
        self.keep = [k for k in range(n) if k not in failed]
        self.ids = [ids[k] for k in self.keep]
        for k, reason in sorted(failed.items()):
            self.oc.events.append({"frame": None, "camera": ids[k], "event": "failed", "detail": f"camera {ids[k]} not calibrated: {reason}"})
        self.failed = {ids[k]: (r, self.anchor @ st.guess[k] if k in st.guess else None) for k, r in failed.items()}
        self.report = {
            "reference": ids[ref],
            "world": (f"{self.start_source}'s world, anchored at the reference camera's pose there" if self.start_poses is not None
                      else "rig.yaml world, anchored at the reference camera's rig.yaml pose" if rig.cameras[ref].T_world_cam is not None
                      else "reference camera frame (T_ref = I)"),
            "prior": kind,
            "variant": "full",
            "online": True,
            "frames_used": [int(f.index) for f in frames],
            "cameras": {ids[k]: runner.camera_row(st, k, ref) for k in self.keep},
            "failed": {ids[k]: r for k, r in failed.items()},
            "placement": runner.placement_report(st, ids),
            "notes": st.notes,
        }
        if len(self.keep) < 2:
            raise SparkError(f"only the reference camera could be calibrated; failed: {'; '.join(f'{ids[k]}: {r}' for k, r in failed.items())}", rig.root)

    def step(self, frame: Frame) -> np.ndarray:
        with _torch_single_thread():
            T = self.oc.step(frame)
        return self.anchor[None] @ T[self.keep]

    def pop_events(self) -> list[dict]:
        new = self.oc.events[self._seen :] if self.oc is not None else []
        self._seen += len(new)
        return new

    def extrinsics(self, frames: list[int], series: np.ndarray) -> Extrinsics:
        """The calibrate-format file: per-frame series (F,N,4,4) of the tracked cameras, final poses = last frame."""
        rep = dict(self.report, events=list(self.oc.events) if self.oc is not None else [])
        return Extrinsics(list(self.ids), series[-1], list(frames), series, rep, failed=dict(self.failed))
