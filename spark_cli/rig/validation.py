"""Checks of a rig directory's images against rig.yaml, with one-line errors naming the file."""

from __future__ import annotations

from pathlib import Path

from spark_cli.errors import SparkError
from spark_cli.rig.format import FRAME_DIGITS, RigSpec, frame_name

COLOR_EXT = (".png", ".jpg", ".jpeg")


def _frame_ids(folder: Path, exts: tuple[str, ...]) -> list[int]:
    if not folder.is_dir():
        raise SparkError("missing folder", folder)
    ids = []
    for p in folder.iterdir():
        if p.suffix.lower() in exts and p.stem.isdigit() and len(p.stem) == FRAME_DIGITS:
            ids.append(int(p.stem))
    return sorted(ids)


def count_frames(root: Path, rig: RigSpec) -> int:
    """Number of synchronized frames; every camera must hold frames 0..T-1 in color and depth."""
    expected = None
    for cam in rig.cameras:
        for kind, exts in (("depth", (".png",)), ("color", COLOR_EXT)):
            folder = Path(root) / cam.id / kind
            ids = _frame_ids(folder, exts)
            if not ids:
                raise SparkError(f"no frames (expected {'0' * FRAME_DIGITS}.png ...)", folder)
            if ids != list(range(len(ids))):
                missing = sorted(set(range(ids[-1] + 1)) - set(ids))
                raise SparkError(f"frame {frame_name(missing[0])} is missing", folder)
            if expected is None:
                expected, ref = len(ids), folder
            elif len(ids) != expected:
                what = "missing frames" if len(ids) < expected else "extra frames"
                raise SparkError(f"{what}: {len(ids)} frames, but {ref} has {expected}", folder)
    return expected or 0


def validate_rig(root: str | Path, deep: bool = False) -> int:
    """Check rig.yaml and the frame lists; `deep` decodes every image (sizes, bit depth, truncation)."""
    from spark_cli.rig.reader import RigReader

    reader = RigReader(root)
    for i in range(len(reader) if deep else min(1, len(reader))):
        reader[i]
    return len(reader)
