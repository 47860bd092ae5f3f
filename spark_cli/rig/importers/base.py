"""What every importer produces (a `Sequence` of posed RGB-D frames) and how one becomes a virtual rig.

An importer plug-in (redwood.py, sevenscenes.py, tum.py) only parses its source layout into a Sequence; choosing
frames (rig/importers/select.py) and writing the rig directory happen here, once, for all formats.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from tqdm import tqdm

from spark_cli.errors import SparkError
from spark_cli.io.atomic import atomic_dir
from spark_cli.rig.format import CameraSpec, Intrinsics, RigSpec, color_path, depth_path, save_rig
from spark_cli.rig.groundtruth import save_poses
from spark_cli.rig.reader import decode_image
from spark_cli.rig.validation import validate_rig

RIG_DEPTH_SCALE = 1000.0  # imported depth is always uint16 millimetres


@dataclass
class SourceFrame:
    name: str  # the source's own frame id (file stem), recorded in rig.yaml `source.frames`
    color: Path
    depth: Path
    pose: np.ndarray  # (4,4) T_world_cam, metres
    timestamp: float = 0.0  # seconds


@dataclass
class Sequence:
    """One moving camera in a static scene, as read from a recording."""

    format: str
    root: Path
    frames: list[SourceFrame]
    intrinsics: Intrinsics
    width: int
    height: int
    depth_scale: float  # source depth PNG units per metre
    color_registered: bool
    fps: float = 30.0
    invalid_depth: tuple[int, ...] = (0,)  # raw values meaning "no measurement" (7-Scenes also uses 65535)
    extra: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def poses(self) -> np.ndarray:
        return np.stack([f.pose for f in self.frames])

    def read_depth(self, i: int) -> np.ndarray:
        """Depth of frame i, float32 metres, 0 = no measurement."""
        raw = self.read_raw_depth(i)
        d = raw.astype(np.float32) / np.float32(self.depth_scale)
        d[np.isin(raw, self.invalid_depth)] = 0.0
        return d

    def read_raw_depth(self, i: int) -> np.ndarray:
        p = self.frames[i].depth
        raw = decode_image(p, cv2.IMREAD_UNCHANGED, "depth")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise SparkError(f"depth must be a single-channel 16-bit PNG, got {raw.dtype} with shape {raw.shape}", p)
        if raw.shape != (self.height, self.width):
            raise SparkError(f"depth image is {raw.shape[1]}x{raw.shape[0]}, expected {self.width}x{self.height}", p)
        return raw


# name -> open(src, fx, fy, cx, cy) -> Sequence; filled by the plug-ins' @register.
IMPORTERS: dict[str, Callable[..., Sequence]] = {}


def register(name: str):
    def deco(fn):
        IMPORTERS[name] = fn
        return fn

    return deco


def open_sequence(fmt: str, src: str | Path, **intrinsics) -> Sequence:
    """Parse recording `src` of format `fmt` (redwood | 7scenes | tum); intrinsics overrides fx/fy/cx/cy (None = default)."""
    import spark_cli.rig.importers  # noqa: F401  (registers the plug-ins)

    if fmt not in IMPORTERS:
        raise SparkError(f"unknown import format '{fmt}' (known: {', '.join(sorted(IMPORTERS))})")
    src = Path(src)
    if not src.is_dir():
        raise SparkError("source folder not found", src)
    return IMPORTERS[fmt](src, **intrinsics)


def make_intrinsics(defaults: tuple[float, float, float, float], fx=None, fy=None, cx=None, cy=None) -> Intrinsics:
    """Per-format defaults, each overridable from the command line."""
    vals = [float(d) if v is None else float(v) for d, v in zip(defaults, (fx, fy, cx, cy))]
    for n, v in zip(("fx", "fy", "cx", "cy"), vals):
        if not np.isfinite(v) or v < 0 or (n in ("fx", "fy") and v == 0):
            raise SparkError(f"--{n} must be {'positive' if n in ('fx', 'fy') else 'non-negative'} and finite, got {v}")
    return Intrinsics(*vals)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file."""
    img = decode_image(path, cv2.IMREAD_UNCHANGED, "color")
    return img.shape[1], img.shape[0]


def write_virtual_rig(
    seq: Sequence, frames: list[int], out: str | Path, extrinsics: bool = True, overwrite: bool = False, name: str | None = None, selection: dict | None = None
) -> RigSpec:
    """Each chosen frame becomes a static camera camKK holding frame 000000; its pose goes to gt/poses.npz (T=1)
    and, unless `extrinsics` is False, to rig.yaml's T_world_cam. Depth is rewritten as uint16 millimetres."""
    out = Path(out)
    for i in frames:
        if not 0 <= i < len(seq):
            raise SparkError(f"frame index {i} out of range (the sequence has {len(seq)} frames: 0..{len(seq) - 1})", seq.root)
    if len(set(frames)) != len(frames):
        raise SparkError(f"frame indices must be distinct, got {frames}", seq.root)
    ids = [f"cam{k:02d}" for k in range(len(frames))]
    cams = [CameraSpec(cid, seq.width, seq.height, seq.intrinsics, seq.frames[i].pose.copy() if extrinsics else None) for cid, i in zip(ids, frames)]
    rig = RigSpec(name or f"{seq.format}-{seq.root.name}", seq.fps, cams, RIG_DEPTH_SCALE, out, seq.color_registered)
    source = {
        "format": seq.format,
        "path": str(seq.root.resolve()),
        "note": "virtual rig: each camera is one frame of a single moving camera; gt/poses.npz holds the reference poses",
        "frames": {cid: {"index": int(i), "name": seq.frames[i].name, "timestamp": float(seq.frames[i].timestamp)} for cid, i in zip(ids, frames)},
    }
    if selection:
        source["selection"] = selection
    with atomic_dir(out, overwrite=overwrite) as tmp:
        for cid, i in tqdm(list(zip(ids, frames)), desc="import", unit="cam", leave=False, disable=None):
            f = seq.frames[i]
            src_color = f.color
            w, h = image_size(src_color)
            if (w, h) != (seq.width, seq.height):
                raise SparkError(f"color image is {w}x{h}, expected {seq.width}x{seq.height}", src_color)
            dst = color_path(tmp, cid, 0).with_suffix(".jpg" if src_color.suffix.lower() in (".jpg", ".jpeg") else ".png")
            dst.parent.mkdir(parents=True)
            if src_color.suffix.lower() in (".jpg", ".jpeg", ".png"):
                shutil.copyfile(src_color, dst)  # keep the original bytes (no JPEG re-compression)
            else:
                cv2.imwrite(str(dst), decode_image(src_color, cv2.IMREAD_COLOR, "color"))
            raw = seq.read_raw_depth(i)
            mm = np.rint(raw.astype(np.float64) * (RIG_DEPTH_SCALE / seq.depth_scale))
            mm[np.isin(raw, seq.invalid_depth)] = 0
            dpath = depth_path(tmp, cid, 0)
            dpath.parent.mkdir(parents=True)
            if not cv2.imwrite(str(dpath), np.clip(mm, 0, 65535).astype(np.uint16)):
                raise SparkError("cannot write depth image", dpath)
        save_rig(rig, tmp, extra={"source": source})
        save_poses(tmp / "gt", np.stack([seq.frames[i].pose for i in frames])[None], ids)
        validate_rig(tmp, deep=True)  # never publish a rig the reader would refuse
    return rig
