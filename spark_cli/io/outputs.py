"""Where a command writes: checked before any work starts, so a run never fails at its end for a bad --out.

- `check_output_dir` / `check_output_file`: the place can be created and written (no regular file in the way,
  not read-only, writable), found with a probe file that is removed at once;
- `claim_output_dir`: the policy of a streaming output folder (`spark fuse`): an existing non-empty folder is
  an error unless --resume (continue it) or --overwrite (remove what an earlier run of ours wrote there);
- stale temporary files of our own naming (left by kill -9) are removed on the way (io/atomic.py).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from spark_cli.errors import SparkError
from spark_cli.io.atomic import DISK_ERRORS, _create_temp_file, disk_error, is_stale_temp, remove_stale_temps


def _nearest_existing(p: Path) -> Path:
    a = p
    while not a.exists() and a != a.parent:
        a = a.parent
    return a


def _probe(folder: Path, target: Path, option: str) -> None:
    """Create and remove a temporary file in `folder`: the only reliable writability test (root ignores modes,
    a read-only mount, a full inode table or ACLs do not show in os.access)."""
    try:
        os.unlink(_create_temp_file(folder / "spark-probe"))
    except OSError as e:
        raise SparkError(f"{option}: cannot write in {folder} ({DISK_ERRORS.get(e.errno, e.strerror)})", target) from None


def _check_parent(folder: Path, target: Path, option: str) -> None:
    a = _nearest_existing(folder)
    if not a.is_dir():
        raise SparkError(f"{option}: cannot create it, {a} is a file, not a folder", target)
    _probe(a, target, option)


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """`path` is, or can be made, a folder this process can write into. Creates nothing."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise SparkError(f"{option} must be a folder, but this is a file", p)
    _check_parent(p, p, option)
    remove_stale_temps(p)  # left by an earlier run killed with -9 (only dead writers' files of our naming)
    return p


def check_output_file(path: str | Path, option: str = "--out") -> Path:
    """`path` can be written as a file (its folder exists or can be made, and is writable). Creates nothing."""
    p = Path(path)
    if p.is_dir():
        raise SparkError(f"{option} names a file to write, but this is a folder", p)
    _check_parent(p.parent, p, option)
    remove_stale_temps(p.parent, p.name)  # left by an earlier run killed with -9
    return p


def stream_names(*files: str) -> re.Pattern:
    """What a streaming run owns in its folder: the per-frame clouds (frame_NNNNNN.ply / .npz) and `files`."""
    return re.compile(r"^(frame_\d{6,}\.(ply|npz)|" + "|".join(map(re.escape, files)) + r")$")


def claim_output_dir(path: str | Path, owned: re.Pattern, resume: bool = False, overwrite: bool = False, option: str = "--out",
                     can_resume: bool = True) -> Path:
    """Make `path` ready for a streaming run. `owned` matches the names an earlier run of the same command writes
    (frames, summary, manifest): --overwrite removes exactly those; other files are never touched."""
    p = check_output_dir(path, option)
    if resume and overwrite:
        raise SparkError("--resume and --overwrite exclude each other (continue the run, or start it again)", p)
    if not p.is_dir():
        return p
    entries = sorted(e.name for e in os.scandir(p) if not is_stale_temp(p / e.name))
    if not entries or resume:
        return p
    if overwrite:
        for name in entries:
            if owned.match(name):
                try:
                    os.unlink(p / name)
                except FileNotFoundError:
                    pass
                except OSError as e:
                    err = disk_error(e, p / name, (str(p),))
                    raise (err or SparkError(f"cannot remove ({e.strerror})", p / name)) from None
        return p
    ours = [n for n in entries if owned.match(n)]
    what = f"{len(entries)} entries, e.g. {(ours or entries)[0]}"
    how = "pass --resume to continue that run or --overwrite to replace it" if can_resume else "pass --overwrite to replace it"
    raise SparkError(f"{option} is not empty ({what}): {how}", p)
