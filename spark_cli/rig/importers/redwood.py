"""Open3D / Redwood layout: `trajectory.log` + `color/` (or `image/`) + `depth/` folders, one file per frame.

Frames pair up in sorted file order; pose k of the .log belongs to the k-th image (its metadata id is checked).
"""

from __future__ import annotations

from pathlib import Path

from spark_cli.errors import SparkError
from spark_cli.io.trajectory import read_log_with_ids
from spark_cli.rig.importers.base import Sequence, SourceFrame, image_size, make_intrinsics, register

DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)  # PrimeSense default, used by Redwood / ICL-NUIM
DEPTH_SCALE = 1000.0  # millimetres
IMAGE_EXT = (".jpg", ".jpeg", ".png")


def _images(folder: Path, exts) -> list[Path]:
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in exts and p.stem.isdigit()), key=lambda p: int(p.stem))
    if not files:
        raise SparkError(f"no images ({'/'.join(exts)}) with numeric names", folder)
    return files


def _trajectory(src: Path) -> Path:
    p = src / "trajectory.log"
    if p.is_file():
        return p
    logs = sorted(src.glob("*.log"))
    if len(logs) == 1:
        return logs[0]
    raise SparkError("no trajectory.log (Open3D/Redwood layout: trajectory.log, color/, depth/)" if not logs else f"several .log files, name one trajectory.log ({', '.join(l.name for l in logs)})", src)


@register("redwood")
def open_redwood(src: Path, fx=None, fy=None, cx=None, cy=None) -> Sequence:
    color_dir = next((src / n for n in ("color", "image", "rgb") if (src / n).is_dir()), None)
    if color_dir is None:
        raise SparkError("missing color folder (color/ or image/)", src)
    if not (src / "depth").is_dir():
        raise SparkError("missing folder", src / "depth")
    colors, depths = _images(color_dir, IMAGE_EXT), _images(src / "depth", (".png",))
    if len(colors) != len(depths):
        raise SparkError(f"{len(colors)} color images but {len(depths)} depth images in {src / 'depth'}", color_dir)
    log = _trajectory(src)
    ids, poses = read_log_with_ids(log)
    if len(poses) != len(colors):
        raise SparkError(f"{len(poses)} poses but {len(colors)} frames in {color_dir}", log)
    if ids != list(range(len(ids))) and ids != [int(c.stem) for c in colors]:
        raise SparkError("pose ids are neither 0..T-1 nor the image numbers", log)
    frames = [SourceFrame(c.stem, c, d, T, k / 30.0) for k, (c, d, T) in enumerate(zip(colors, depths, poses))]
    w, h = image_size(colors[0])
    return Sequence("redwood", src, frames, make_intrinsics(DEFAULT_INTRINSICS, fx, fy, cx, cy), w, h, DEPTH_SCALE, True)
