"""Temporal stage (issue 16): a bounded per-camera, per-pixel model of the *input* depth, in front of the unchanged
per-frame fusion. Fusion stays per frame; only the depth maps it is given are denoised over time where the pixel
is static. docs/fusion.md "Temporal stage" has the choice and the numbers.

Per camera and pixel the state is a running depth estimate m and its variance v (m^2, the sensor model's units:
sigma_z(z) of fuse.noise_*). A reading z with variance r = sigma_z(z)^2:
  * consistent (|z - m| <= k_sigma * sqrt(r + v)): m += g (z - m), v = (1-g)^2 v + g^2 r with the Kalman gain
    g = v / (v + r), but never below 1 / max_history: the effective history is bounded, the model never stops
    adapting (no drift, no accumulated error);
  * inconsistent (motion, a moved chair, a bumped camera, the other side of a depth edge or a mixed pixel) or no
    state: the pixel is reset to the reading at once (never averaged across surfaces);
  * no reading (0): the state is kept but ages (v grows by AGE per frame), the output there is 0 (no measurement).
A camera reported moved (GMAC's `moved` events, or its pose in a per-frame extrinsics series jumping by more
than temporal.reset_rot_deg / reset_t) is reset as a whole.

Exact chunk boundaries. Two such estimators run side by side and are restarted (emptied) in turn every
temporal.restart positions; a frame's output is the older one's, which has seen >= restart frames (its history
cap makes older frames weigh < (1 - 1/max_history)^restart anyway). So the output at reader position p is a
function of the frames at positions start_of(p) .. p only, and a run that starts there (a Ray chunk, --resume)
reproduces an uninterrupted run bit for bit. The price: 2 x the per-pixel arithmetic (the pair shares one
pass over each camera's maps: still_blocks, update_pair), and a chunk decodes up to 2 restart - 1 earlier depth
maps to warm up (warm_positions).
"""

from __future__ import annotations

import math
import time
import warnings

import numpy as np
import torch

from spark_cli.config import FuseConfig, TemporalConfig
from spark_cli.fusion.confidence import sigma_z
from spark_cli.fusion.device import resolve_device
from spark_cli.fusion.fuseflow import compiled_kernel

AGE = 1.25  # variance growth per frame without a reading: a pixel unseen for ~max_history frames takes the next one as new
V_MAX = 1.0  # m^2: aged variance stops growing here (finite: inf / inf would be nan)
THREADS = 1  # CPU threads of the stage: two short passes per camera; on a contested core more threads stall (fuseflow.auto_threads)


def _terms(m0, v0, m1, v1, z, cfg: TemporalConfig, fc: FuseConfig):
    """What the block test and the update share: the readings' mask and variance r = sigma_z(z)^2, and per
    estimator z - m, its variance r + v and the pixels consistent with the estimate, |z - m| <= k_sigma sqrt(r + v)
    (tested squared: no root where none is needed)."""
    valid = z > 0
    r = sigma_z(z, fc) ** 2
    per = []
    for m, v in ((m0, v0), (m1, v1)):
        d = z - m
        s2 = r + v + 1e-12
        per.append((d, s2, valid & (v > 0) & (d * d <= cfg.k_sigma**2 * s2)))
    return valid, r, per


def _block_test(terms, cfg: TemporalConfig) -> torch.Tensor:
    """(2, H/b, W/b) bool: True where a block's consistent pixels do not move together.

    Motion too slow for one pixel to show (a ramp of < 1 sigma per frame: a surface sliding sideways, a slow
    approach) moves the innovations of a whole patch the same way; on a static patch the mean of n of them
    scatters by 1/sqrt(n). A block whose mean exceeds k_motion / sqrt(n), i.e. |sum| > k_motion sqrt(n), is reset.
    Summed over the block's rows first, then its columns: compiled, the first sum is one vectorised pass that
    reads each map once (a 4 x 4 reduction or a pooling window is not), and nothing full-size is stored."""
    valid, _, per = terms
    H, W = valid.shape
    b = cfg.motion_block
    out = []
    for d, s2, ok in per:
        u = d * torch.rsqrt(s2)  # the innovation in its own sigmas: N(0,1) on a static pixel
        w = ok.to(u.dtype)
        s = (u * w).view(H // b, b, W).sum(1).view(H // b, W // b, b).sum(2)
        n = w.view(H // b, b, W).sum(1).view(H // b, W // b, b).sum(2)
        out.append(s.abs() <= cfg.k_motion * torch.sqrt(n))
    return torch.stack(out)


def _apply(m0, v0, m1, v1, z, terms, still, cfg: TemporalConfig) -> torch.Tensor:
    """The update of both estimators, in place; the first one's filtered depth. still: the block test repeated
    over each block's columns, (2, H/b, W) (by_columns: the compiled loop then reads it vectorised along a row;
    a per-pixel block index is a gather)."""
    valid, r, per = terms
    H, W = z.shape
    b = cfg.motion_block
    for e, ((m, v), (d, _, ok)) in enumerate(zip(((m0, v0), (m1, v1)), per)):
        ok = ok & still[e][:, None, :].expand(H // b, b, W).reshape(H, W)
        g = torch.clamp(v / (v + r).clamp(min=1e-12), min=1.0 / cfg.max_history)
        v2 = torch.where(ok, (1 - g) ** 2 * v + g * g * r, torch.where(valid, r, torch.clamp(v * AGE, max=V_MAX)))
        torch.where(ok, m + g * d, torch.where(valid, z, m), out=m)
        v.copy_(v2)
    return torch.where(valid, m0, 0.0)


_INT_OF_BYTES = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}


def by_columns(still: torch.Tensor, b: int) -> torch.Tensor:
    """(..., W/b) bool -> (..., W), each entry repeated b times. For b of 1, 2, 4 or 8 bytes: the 0/1 times
    0x0101.. as a b-byte integer, seen as bytes (4x faster than repeat_interleave: 1 ms a frame at 8 x VGA)."""
    if b not in _INT_OF_BYTES:
        return still.repeat_interleave(b, dim=-1)
    return (still.to(_INT_OF_BYTES[b]) * int.from_bytes(b"\x01" * b, "little")).view(torch.uint8).view(torch.bool)


# One frame of both estimators on one camera's (H, W) maps (H, W multiples of motion_block; v = 0: no state),
# updated in place, returning the first one's filtered depth. Compiled, as two kernels: still_blocks (one pass:
# the block sums) and update_pair (one pass: the update, recomputing the shared terms, cheaper than storing
# them); eager, as step_pair (the shared terms once).
def still_blocks(m0, v0, m1, v1, z, cfg: TemporalConfig, fc: FuseConfig) -> torch.Tensor:
    return _block_test(_terms(m0, v0, m1, v1, z, cfg, fc), cfg)


def update_pair(m0, v0, m1, v1, z, still, cfg: TemporalConfig, fc: FuseConfig) -> torch.Tensor:
    return _apply(m0, v0, m1, v1, z, _terms(m0, v0, m1, v1, z, cfg, fc), still, cfg)


def step_pair(m0, v0, m1, v1, z, cfg: TemporalConfig, fc: FuseConfig) -> torch.Tensor:
    t = _terms(m0, v0, m1, v1, z, cfg, fc)
    return _apply(m0, v0, m1, v1, z, t, by_columns(_block_test(t, cfg), cfg.motion_block), cfg)


class TemporalStage:
    """The stage for one camera set: `step(position, depth, reset)` per reader position, in order."""

    def __init__(self, cfg: TemporalConfig, fuse_cfg: FuseConfig, device: str = "cpu", compiled: bool = False):
        if cfg.max_history < 1 or cfg.restart < 1:
            raise ValueError("temporal.max_history and temporal.restart must be >= 1")
        self.cfg, self.fc = cfg, fuse_cfg
        self.device = resolve_device(device)
        # Compiled with fusion (fuse.compile): two fused passes per camera, ~6x the eager ops on the CPU (docs/fusion.md).
        self.compiled = compiled
        self._still, self._pair = (compiled_kernel(still_blocks), compiled_kernel(update_pair)) if compiled else (None, None)
        self.state: list | None = None
        self.shapes: list | None = None
        self.last: int | None = None  # position of the last step
        self.seconds = 0.0  # time spent in step (the stage's share of the run)

    # ---- positions ---------------------------------------------------------------------------------------
    def start_of(self, p: int) -> int:
        """First position whose frame the output at p depends on (the older estimator's restart)."""
        h = self.cfg.restart
        return max(0, (p // h - 1) * h)

    def warm_positions(self, first: int) -> range:
        """Positions to step (output unused) before `first` so that it comes out exactly as in an uninterrupted
        run: none when the stage has just done first - 1, else from start_of(first) (the stage is cleared)."""
        if self.last is not None and self.last < first and first - self.last - 1 <= first - self.start_of(first):
            return range(self.last + 1, first)
        self.clear()
        return range(self.start_of(first), first)

    def clear(self) -> None:
        self.state, self.shapes, self.last = None, None, None

    # ---- the step ----------------------------------------------------------------------------------------
    def step(self, p: int, depth: list[np.ndarray], reset=()) -> list[np.ndarray]:
        """Filtered depth maps (float32 metres, 0 = none) of the frame at position p; `reset`: camera indices
        reported moved at this frame (their models are emptied first)."""
        t0 = time.perf_counter()
        if self.last is not None and p != self.last + 1:
            raise RuntimeError(f"temporal stage stepped at position {p} after {self.last}: positions must be consecutive")
        prev = torch.get_num_threads()
        if self.device.type == "cpu" and prev != THREADS:
            torch.set_num_threads(THREADS)
        try:
            with torch.inference_mode():
                out = self._step(p, depth, list(reset))
        finally:
            if torch.get_num_threads() != prev:
                torch.set_num_threads(prev)
        self.last = p
        self.seconds += time.perf_counter() - t0
        return out

    def _step(self, p: int, depth: list[np.ndarray], reset: list[int]) -> list[np.ndarray]:
        shapes = [tuple(d.shape) for d in depth]
        if self.state is None or shapes != self.shapes:
            self.state = [None] * len(shapes)  # per camera [m0, v0, m1, v1], (H, W) each, padded to whole blocks
            self.shapes = shapes
        h = self.cfg.restart
        young = (p // h) % 2
        use = 0 if p < h else 1 - young  # the older estimator
        out = []
        for k, d in enumerate(depth):  # per camera (not per pixel): no stacked copy of the frame, any mix of sizes
            z = self._padded(d)
            if self.state[k] is None:
                self.state[k] = [torch.zeros_like(z) for _ in range(4)]
            st = self.state[k]
            if p % h == 0:  # this estimator restarts: it becomes the young one
                st[2 * young].zero_(), st[2 * young + 1].zero_()
            if k in reset:
                st[1].zero_(), st[3].zero_()  # v = 0: no state
            pair = st[2 * use : 2 * use + 2] + st[2 - 2 * use : 4 - 2 * use]  # the used estimator first
            f = self._run(pair, z)
            out.append(f.cpu().numpy()[: d.shape[0], : d.shape[1]])
        return out

    def _padded(self, d: np.ndarray) -> torch.Tensor:
        """One camera's depth as a float32 tensor on the stage's device, zero-padded (no reading, no state) to
        whole motion blocks; no copy on the CPU when it is float32 and whole blocks already."""
        b = self.cfg.motion_block
        a = np.ascontiguousarray(d, dtype=np.float32)
        z = torch.from_numpy(a if a.flags.writeable else a.copy()).to(self.device)
        H, W = -(-z.shape[0] // b) * b, -(-z.shape[1] // b) * b
        return z if (H, W) == tuple(z.shape) else torch.nn.functional.pad(z, (0, W - z.shape[1], 0, H - z.shape[0]))

    def _run(self, pair: list[torch.Tensor], z: torch.Tensor) -> torch.Tensor:
        """Both estimators' update of one camera (in place), through the compiled kernels when compiled; the
        filtered depth of the first."""
        b = self.cfg.motion_block
        if self.compiled:
            try:
                still = by_columns(self._still(*pair, z, self.cfg, self.fc), b)
                return self._pair(*pair, z, still, self.cfg, self.fc)
            except Exception as e:  # noqa: BLE001 - torch.compile raises backend-specific errors; as FuseFlow: run eager
                warnings.warn(f"temporal stage: torch.compile failed ({type(e).__name__}: {str(e)[:200]}); running eager")
                self.compiled = False
        return step_pair(*pair, z, self.cfg, self.fc)


def pose_jumped(a: np.ndarray, b: np.ndarray, cfg: TemporalConfig) -> list[int]:
    """Cameras whose pose (N,4,4) changed from a to b by more than temporal.reset_rot_deg or reset_t: a physical
    move (small per-frame refinements of an online calibration do not reset anything)."""
    out = []
    for k in range(len(a)):
        R = a[k, :3, :3].T @ b[k, :3, :3]
        ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))
        if ang > cfg.reset_rot_deg or np.linalg.norm(a[k, :3, 3] - b[k, :3, 3]) > cfg.reset_t:
            out.append(k)
    return out


def moved_events(report: dict, ids: list[str]) -> dict[int, set[int]]:
    """{frame: camera indices} of the `moved` events an online calibration (GMAC) wrote into its report."""
    out: dict[int, set[int]] = {}
    for e in (report or {}).get("events", []) or []:
        if e.get("event") == "moved" and e.get("frame") is not None and e.get("camera") in ids:
            out.setdefault(int(e["frame"]), set()).add(ids.index(e["camera"]))
    return out


class FrameTemporal:
    """The stage as a FrameFilter (live loop, `spark eval`): frames in arrival order, one position each; a camera
    is reset when it is named in `moved` or its pose jumps. Camera sets that change (a camera dropped) start over."""

    def __init__(self, cfg: TemporalConfig, fuse_cfg: FuseConfig, device: str = "cpu", compiled: bool = False):
        self.stage = TemporalStage(cfg, fuse_cfg, device, compiled)
        self.cfg = cfg
        self.ids: list[str] | None = None
        self.prev_poses: np.ndarray | None = None
        self.position = 0

    def reset(self) -> None:
        self.stage.clear()
        self.ids, self.prev_poses, self.position = None, None, 0

    def warm(self, reader, first: int):
        """The depth-only frames of `reader` to feed (in order) before position `first` (warm_positions)."""
        todo = self.stage.warm_positions(first)
        self.position = todo.start if len(todo) else first
        for p in todo:
            yield depth_frame(reader, p)

    def __call__(self, frame, poses: np.ndarray, moved=()):
        from spark_cli.rig.reader import Frame

        ids = [c.id for c in frame.cameras]
        if ids != self.ids:
            self.reset()
            self.ids = ids
        poses = np.asarray(poses, dtype=np.float64)
        reset = {ids.index(c) for c in moved if c in ids}
        if self.prev_poses is not None and self.prev_poses.shape == poses.shape:
            reset.update(pose_jumped(self.prev_poses, poses, self.cfg))
        self.prev_poses = poses
        depth = self.stage.step(self.position, frame.depth, sorted(reset))
        self.position += 1
        return Frame(frame.index, frame.timestamp, frame.cameras, frame.color, depth, frame.camera_times)


def depth_frame(reader, p: int):
    """The frame at reader position p without its colour images (warming the stage up needs depth only)."""
    from spark_cli.rig.reader import read_frame

    return reader.correct(read_frame(reader.root, reader.rig, reader.indices[p], load_color=False))


def make_filter(cfg, device: str = "cpu", compiled: bool = False):
    """The live loop's input filter from a SparkConfig: None when temporal.stateless."""
    return None if cfg.temporal.stateless else FrameTemporal(cfg.temporal, cfg.fuse, device, compiled)
