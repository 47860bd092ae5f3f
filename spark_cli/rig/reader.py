"""Streaming reader of a rig directory: random access (`len`, `[t]`) and prefetching iteration.

Memory stays flat: frames are decoded on demand, and `stream()` keeps at most `prefetch` frames in flight.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
from collections import deque
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np

from spark_cli.errors import SparkError
from spark_cli.rig.container import NPY, npy_expected_size, read_npy_image
from spark_cli.rig.distortion import Undistorter, has_distortion
from spark_cli.rig.format import CameraSpec, RigSpec, color_path, depth_path, load_rig, load_timestamps
from spark_cli.rig.validation import count_frames
from spark_cli.validate import parse_frames, regular_file, select_frames  # noqa: F401 - parse_frames is used via this module

cv2.setNumThreads(1)


@dataclass
class Frame:
    """One synchronized multi-camera frame. Lists are indexed like `cameras`."""

    index: int
    timestamp: float  # seconds, index / fps
    cameras: list[CameraSpec]
    color: list[np.ndarray]  # (H, W, 3) uint8 RGB
    depth: list[np.ndarray]  # (H, W) float32 metres, 0 = no measurement
    camera_times: list[float] | None = None  # per-camera capture times (s) from timestamps.csv, if the rig has one

    @property
    def K(self) -> np.ndarray:
        return np.stack([c.intrinsics.K for c in self.cameras])

    @property
    def timestamps(self) -> list[float]:
        """Per-camera capture time (s): timestamps.csv of an imported recording, else `timestamp` for all."""
        return list(self.camera_times) if self.camera_times is not None else [self.timestamp] * len(self.cameras)


def on_one_grid(frame: Frame) -> Frame:
    """The frame with every camera's images padded at the bottom and right to the largest camera's height and width:
    depth with 0 (no measurement), colour by repeating its edge (no false corners for the keypoints). The intrinsics
    stay, so every pixel keeps its ray and a point projected past a smaller camera's image lands on no measurement.
    Calibration stacks the cameras' images; a rig of mixed sensors (a Kinect v2's 512x424 beside 640x480) needs one
    grid. The same frame where the cameras agree."""
    H = max(d.shape[0] for d in frame.depth)
    W = max(d.shape[1] for d in frame.depth)
    if all(d.shape == (H, W) for d in frame.depth):
        return frame

    def pad(a, mode, **kw):
        if a is None or a.shape[:2] == (H, W):
            return a
        return np.pad(a, ((0, H - a.shape[0]), (0, W - a.shape[1])) + ((0, 0),) * (a.ndim - 2), mode=mode, **kw)

    return dataclasses.replace(frame, depth=[pad(d, "constant", constant_values=0) for d in frame.depth],
                               color=[pad(c, "edge") for c in frame.color])


_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"


def decode_image(path: Path, flags: int, kind: str) -> np.ndarray:
    """Decode an image file, with one-line errors for missing, empty, truncated or corrupt files.

    Truncation is checked from the container's end marker before decoding: OpenCV silently returns a
    partly grey picture for a cut JPEG, and libpng prints to stderr before failing on a cut PNG.
    """
    path = regular_file(path, f"{kind} image")  # a FIFO would block np.fromfile forever
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise SparkError(f"{kind} image not found", path) from None
    except OSError as e:
        raise SparkError(f"cannot read {kind} image ({e.strerror or type(e).__name__})", path) from None
    if data.size == 0:
        raise SparkError(f"empty {kind} image file", path)
    head, tail = data[:8].tobytes(), data[-1024:].tobytes()
    if head == _PNG_SIG:
        if not tail.rstrip(b"\x00").endswith(_PNG_END):
            raise SparkError(f"truncated {kind} image (PNG has no IEND chunk)", path)
    elif head[:2] == b"\xff\xd8":
        # 0xFFD9 (end of image) cannot occur inside JPEG entropy-coded data (0xFF is byte-stuffed there).
        if b"\xff\xd9" not in tail:
            raise SparkError(f"truncated {kind} image (JPEG has no end-of-image marker)", path)
    img = cv2.imdecode(data, flags)
    if img is None:
        raise SparkError(f"unreadable {kind} image (corrupt or not an image)", path)
    return img


def image_complete(path: Path) -> bool:
    """False while a writer may still be appending to `path` (no PNG IEND / JPEG end marker / short .npy).

    Used when following a rig that is being written (docs/live.md: writers should rename into place; this is
    for those that do not)."""
    path = Path(path)
    try:
        if path.suffix == NPY:
            want = npy_expected_size(path)
            return want is not None and path.stat().st_size >= want
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 1024))
            tail = f.read()
    except OSError:
        return False
    if head == _PNG_SIG:
        return tail.rstrip(b"\x00").endswith(_PNG_END)
    if head[:2] == b"\xff\xd8":
        return b"\xff\xd9" in tail
    return bool(head)


def read_color(path: Path, cam: CameraSpec) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a PNG/JPEG (BGR on disk) or a raw .npy (RGB on disk)."""
    path = Path(path)
    if path.suffix == NPY:
        img = read_npy_image(path, "color")
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise SparkError(f"color .npy must be uint8 (H, W, 3) RGB, got {img.dtype} {img.shape}", path)
    else:
        img = decode_image(path, cv2.IMREAD_COLOR, "color")
    if img.shape[:2] != (cam.height, cam.width):
        raise SparkError(f"color image is {img.shape[1]}x{img.shape[0]}, rig.yaml says {cam.width}x{cam.height} for camera {cam.id}", path)
    return img if path.suffix == NPY else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth_raw(path: Path, cam: CameraSpec) -> np.ndarray:
    """(H, W) uint16 in depth_scale units, from a 16-bit PNG or a raw .npy."""
    path = Path(path)
    raw = read_npy_image(path, "depth") if path.suffix == NPY else decode_image(path, cv2.IMREAD_UNCHANGED, "depth")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        what = "a single-channel 16-bit PNG" if path.suffix != NPY else "a uint16 (H, W) .npy"
        raise SparkError(f"depth must be {what}, got {raw.dtype} with {1 if raw.ndim == 2 else raw.shape[2]} channel(s)", path)
    if raw.shape != (cam.height, cam.width):
        raise SparkError(f"depth image is {raw.shape[1]}x{raw.shape[0]}, rig.yaml says {cam.width}x{cam.height} for camera {cam.id}", path)
    return raw


def read_depth(path: Path, cam: CameraSpec, depth_scale: float) -> np.ndarray:
    return read_depth_raw(path, cam).astype(np.float32) / np.float32(depth_scale)


def _or_npy(p: Path) -> Path:
    """p if it exists, else its raw .npy sibling if that exists (rig/container.py), else p (for the error)."""
    if p.exists():
        return p
    q = p.with_suffix(NPY)
    return q if q.exists() else p


def find_depth(root: Path, cam: str, t: int) -> Path:
    """The depth file of camera `cam` at frame t: the PNG, else the raw .npy."""
    return _or_npy(depth_path(root, cam, t))


def find_color(root: Path, cam: str, t: int) -> Path:
    return _or_npy(color_path(root, cam, t))


def read_frame(root: Path, rig: RigSpec, t: int, load_color: bool = True, pool: cf.Executor | None = None) -> Frame:
    """Frame t of the cameras of `rig`; with `pool`, the images are decoded in parallel (cv2 releases the GIL)."""
    root = Path(root)
    jobs = [(read_color, find_color(root, c.id, t), c) for c in rig.cameras] if load_color else []
    jobs += [(read_depth, find_depth(root, c.id, t), c, rig.depth_scale) for c in rig.cameras]
    if pool is None:
        out = [fn(*args) for fn, *args in jobs]
    else:
        out = [f.result() for f in [pool.submit(fn, *args) for fn, *args in jobs]]
    n = len(rig.cameras)
    color = out[:n] if load_color else [None] * n
    return Frame(t, t / rig.fps, rig.cameras, color, out[-n:])


class FrameCorrection:
    """What decoded frames of a rig still need: undistortion where rig.yaml has lens distortion (docs/dataset-format.md
    "Lens distortion"; colour shares the depth lens only when registered to depth) and per-camera capture times from
    timestamps.csv (checked against `total` frames; None = a rig still being written: no per-camera times)."""

    def __init__(self, root: Path, rig: RigSpec, total: int | None):
        self.rig = rig
        times = load_timestamps(root, rig.ids) if total is not None else None
        if times is not None and len(times) != total:
            raise SparkError(f"has {len(times)} rows, the rig has {total} frames", root / "timestamps.csv")
        self.times = times
        try:
            self.undistort = {c.id: Undistorter(c.intrinsics.K, c.intrinsics.distortion, c.width, c.height) for c in rig.cameras if has_distortion(c.intrinsics.distortion)}
        except SparkError as e:
            raise SparkError(e.message, root / "rig.yaml") from None

    def __call__(self, frame: Frame) -> Frame:
        for k, c in enumerate(frame.cameras):
            u = self.undistort.get(c.id)
            if u is not None:
                frame.depth[k] = u.depth(frame.depth[k])
                if frame.color[k] is not None and self.rig.color_registered:
                    frame.color[k] = u.color(frame.color[k])
        if self.times is not None:
            frame.camera_times = [float(x) for x in self.times[frame.index]]
        return frame


class RigReader:
    """Frames of a rig directory. `cams` selects cameras (see RigSpec.select), `frames` a range."""

    def __init__(self, root: str | Path, cams=None, frames: slice | None = None, color: bool = True, threads: int = 4):
        full = load_rig(root)
        self.rig: RigSpec = full.select(cams)
        self.root = Path(root)
        total = count_frames(self.root, full)  # every camera is checked, not only the selected ones
        self.indices = select_frames(total, frames, self.root)
        self.load_color = color
        self.threads = threads
        self.correct = FrameCorrection(self.root, self.rig, total)

    @property
    def cameras(self) -> list[CameraSpec]:
        return self.rig.cameras

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(i)
        return self.correct(read_frame(self.root, self.rig, self.indices[i], self.load_color))

    def __iter__(self) -> Iterator[Frame]:
        return self.stream()

    def stream(self, positions: Iterable[int] | None = None, prefetch: int = 3) -> Iterator[Frame]:
        """Yield frames in order while background threads decode the next `prefetch` ones."""
        positions = list(range(len(self))) if positions is None else list(positions)
        with cf.ThreadPoolExecutor(max_workers=max(1, self.threads)) as pool:
            pending: deque = deque()
            it = iter(positions)
            for p in it:
                pending.append(pool.submit(self.__getitem__, p))
                if len(pending) >= prefetch:
                    break
            while pending:
                frame = pending.popleft().result()
                nxt = next(it, None)
                if nxt is not None:
                    pending.append(pool.submit(self.__getitem__, nxt))
                yield frame
