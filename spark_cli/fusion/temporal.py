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
reproduces an uninterrupted run bit for bit. The price: 2 x the per-pixel work, and a chunk decodes up to
2 restart - 1 earlier depth maps to warm up (warm_positions).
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
THREADS = 1  # CPU threads of the stage: a few memory-bound passes; on a contested core more threads stall (fuseflow.auto_threads)


def block_mean(x: torch.Tensor, w: torch.Tensor, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean of x over the pixels with weight w of each b x b block of (N,H,W) maps (H, W multiples of b), and
    their count, both back at full resolution. Blocks, not sliding windows: two passes instead of (2b)^2 taps."""
    N, H, W = x.shape
    s = torch.stack([x * w, w]).view(2, N, H // b, b, W // b, b).sum((3, 5))
    mean = s[0] / s[1].clamp(min=1.0)
    up = lambda y: y[:, :, None, :, None].expand(N, H // b, b, W // b, b).reshape(N, H, W)  # noqa: E731
    return up(mean), up(s[1])


def update(m: torch.Tensor, v: torch.Tensor, z: torch.Tensor, cfg: TemporalConfig, fc: FuseConfig):
    """One frame of one estimator on (N,H,W) tensors: (new m, new v, filtered depth). v = 0: no state."""
    valid = z > 0
    r = sigma_z(z, fc) ** 2
    d = z - m
    u = d * torch.rsqrt(r + v + 1e-12)  # the innovation in its own sigmas: N(0,1) on a static pixel
    ok = valid & (v > 0) & (u.abs() <= cfg.k_sigma)
    # Motion too slow for one pixel to show (a ramp of < 1 sigma per frame: a surface sliding sideways, a slow
    # approach) moves the innovations of a whole patch the same way; on a static patch their mean over n pixels
    # scatters by 1/sqrt(n). A patch (motion_block^2 pixels) whose mean innovation exceeds k_motion / sqrt(n) is
    # reset. (H, W: multiples of motion_block, TemporalStage pads.)
    um, n = block_mean(u, ok.to(u.dtype), cfg.motion_block)
    ok = ok & (um.abs() * torch.sqrt(n) <= cfg.k_motion)
    g = torch.clamp(v / (v + r).clamp(min=1e-12), min=1.0 / cfg.max_history)
    m2 = torch.where(ok, m + g * d, torch.where(valid, z, m))
    v2 = torch.where(ok, (1 - g) ** 2 * v + g * g * r, torch.where(valid, r, torch.clamp(v * AGE, max=V_MAX)))
    return m2, v2, torch.where(valid, m2, 0.0)


class TemporalStage:
    """The stage for one camera set: `step(position, depth, reset)` per reader position, in order."""

    def __init__(self, cfg: TemporalConfig, fuse_cfg: FuseConfig, device: str = "cpu", compiled: bool = False):
        if cfg.max_history < 1 or cfg.restart < 1:
            raise ValueError("temporal.max_history and temporal.restart must be >= 1")
        self.cfg, self.fc = cfg, fuse_cfg
        self.device = resolve_device(device)
        # Compiled with fusion (fuse.compile): one fused loop, ~8x the eager ops on the CPU (docs/fusion.md).
        self.compiled = compiled
        self._update = compiled_kernel(update) if compiled else update
        self.state: list | None = None  # per estimator [m, v], each (N, H, W): all cameras, zero-padded to the largest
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
        b = self.cfg.motion_block
        H, W = -(-max(s[0] for s in shapes) // b) * b, -(-max(s[1] for s in shapes) // b) * b
        if all(s == (H, W) for s in shapes):
            z = torch.from_numpy(np.stack(depth).astype(np.float32, copy=False)).to(self.device)
        else:  # cameras of different sizes: zero-padded (no reading, no state) to the largest, in whole blocks
            z = torch.zeros((len(depth), H, W), dtype=torch.float32, device=self.device)
            for k, d in enumerate(depth):  # per camera, not per pixel
                z[k, : d.shape[0], : d.shape[1]] = torch.from_numpy(np.asarray(d, dtype=np.float32)).to(self.device)
        if self.state is None or shapes != self.shapes:
            self.state = [self._empty(z), self._empty(z)]
            self.shapes = shapes
        h = self.cfg.restart
        if p % h == 0:  # this estimator restarts: it becomes the young one
            self.state[(p // h) % 2] = self._empty(z)
        for e in range(2):
            for k in reset:
                self.state[e][1][k] = 0.0  # v = 0: no state
        use = 0 if p < h else (p // h - 1) % 2  # the older estimator
        out = None
        for e in range(2):
            m, v, f = self._run(*self.state[e], z)
            self.state[e] = [m, v]
            if e == use:
                out = f.cpu().numpy()
        return [out[k, : s[0], : s[1]] for k, s in enumerate(shapes)]

    def _run(self, m, v, z):
        if not self.compiled:
            return update(m, v, z, self.cfg, self.fc)
        try:
            return self._update(m, v, z, self.cfg, self.fc)
        except Exception as e:  # noqa: BLE001 - torch.compile raises backend-specific errors; as FuseFlow: run eager
            warnings.warn(f"temporal stage: torch.compile failed ({type(e).__name__}: {str(e)[:200]}); running eager")
            self.compiled = False
            return update(m, v, z, self.cfg, self.fc)

    def _empty(self, z: torch.Tensor) -> list[torch.Tensor]:
        return [torch.zeros_like(z), torch.zeros_like(z)]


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
