"""TUM RGB-D layout: rgb.txt and depth.txt (`timestamp filename` lines), groundtruth.txt (TUM trajectory).

Depth PNGs are uint16 in 1/5000 m. Each rgb frame is paired with the nearest depth image and the nearest pose
in time; a frame is kept only when both lie within MAX_DT (TUM's own associate.py uses 0.02 s), and each
depth image serves one rgb frame (the closest).
The intrinsics default to freiburg1's; give --fx/--fy/--cx/--cy for freiburg2/3.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spark_cli.errors import SparkError
from spark_cli.io.trajectory import read_tum_trajectory
from spark_cli.rig.importers.base import Sequence, SourceFrame, image_size, make_intrinsics, register

DEFAULT_INTRINSICS = (517.3, 516.5, 318.6, 255.3)  # freiburg1
DEPTH_SCALE = 5000.0
MAX_DT = 0.02  # seconds


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """`timestamp filename` lines (comments '#') -> sorted timestamps and file names."""
    if not path.is_file():
        raise SparkError("missing file (TUM layout: rgb.txt, depth.txt, groundtruth.txt)", path)
    stamps, names = [], []
    for i, ln in enumerate(path.read_text().splitlines()):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        try:
            t = float(parts[0])
        except ValueError:
            raise SparkError(f"line {i + 1}: expected 'timestamp filename', got {s!r}", path) from None
        if len(parts) < 2:
            raise SparkError(f"line {i + 1}: expected 'timestamp filename', got {s!r}", path)
        stamps.append(t)
        names.append(parts[1])
    if not stamps:
        raise SparkError("no entries", path)
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps)[order], [names[k] for k in order]


def nearest(query: np.ndarray, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest of sorted `stamps` for each query time, and the gap (s)."""
    j = np.clip(np.searchsorted(stamps, query), 1, max(len(stamps) - 1, 1))
    lo = np.clip(j - 1, 0, len(stamps) - 1)
    hi = np.clip(j, 0, len(stamps) - 1)
    pick = np.where(np.abs(stamps[lo] - query) <= np.abs(stamps[hi] - query), lo, hi)
    return pick, np.abs(stamps[pick] - query)


@register("tum")
def open_tum(src: Path, fx=None, fy=None, cx=None, cy=None) -> Sequence:
    t_rgb, rgb = read_file_list(src / "rgb.txt")
    t_depth, depth = read_file_list(src / "depth.txt")
    gt = src / "groundtruth.txt"
    if not gt.is_file():
        raise SparkError("missing file (TUM layout: rgb.txt, depth.txt, groundtruth.txt)", gt)
    t_pose, poses = read_tum_trajectory(gt)
    order = np.argsort(t_pose, kind="stable")
    t_pose, poses = t_pose[order], poses[order]
    jd, dd = nearest(t_rgb, t_depth)
    jp, dp = nearest(t_rgb, t_pose)
    keep = (dd <= MAX_DT) & (dp <= MAX_DT)
    # one depth image per rgb frame: when two rgb frames pick the same depth image, the closer one keeps it
    for j in np.unique(jd[keep]):
        same = np.flatnonzero(keep & (jd == j))
        keep[same[same != same[np.argmin(dd[same])]]] = False
    frames = []
    for k in np.flatnonzero(keep):
        c, d = src / rgb[k], src / depth[jd[k]]
        for p in (c, d):
            if not p.is_file():
                raise SparkError("image listed in rgb.txt/depth.txt not found", p)
        frames.append(SourceFrame(Path(rgb[k]).stem, c, d, poses[jp[k]], float(t_rgb[k])))
    if not frames:
        raise SparkError(f"no rgb frame has a depth image and a pose within {MAX_DT} s", src)
    w, h = image_size(frames[0].color)
    fps = 1.0 / float(np.median(np.diff(t_rgb))) if len(t_rgb) > 1 and np.median(np.diff(t_rgb)) > 0 else 30.0
    return Sequence("tum", src, frames, make_intrinsics(DEFAULT_INTRINSICS, fx, fy, cx, cy), w, h, DEPTH_SCALE, True, fps=fps)
