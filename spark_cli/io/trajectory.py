"""Camera trajectories in the two text formats users bring: Open3D/Redwood `.log` and TUM `groundtruth.txt`.

Both store camera-to-world poses (T_world_cam, metres), so no inversion happens here.

.log (Open3D / Redwood): per pose a metadata line `i i i+1` (frame id, frame id, next id), then the 4x4
    matrix as 4 lines of 4 numbers.
TUM: one pose per line, `timestamp tx ty tz qx qy qz qw` (quaternion scalar-last), `#` comments.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from spark_cli.errors import SparkError
from spark_cli.io.atomic import atomic_file


def _lines(path: Path) -> list[str]:
    try:
        return Path(path).read_text().splitlines()
    except FileNotFoundError:
        raise SparkError("trajectory file not found", path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise SparkError(f"cannot read trajectory ({type(e).__name__})", path) from None


def _floats(line: str, n: int, path: Path, lineno: int, what: str) -> list[float]:
    parts = line.split()
    if len(parts) != n:
        raise SparkError(f"line {lineno}: expected {n} numbers ({what}), got {len(parts)}", path)
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise SparkError(f"line {lineno}: not a number in {line.strip()!r}", path) from None
    if not all(np.isfinite(vals)):
        raise SparkError(f"line {lineno}: non-finite value in {line.strip()!r}", path)
    return vals


def _check_rigid(T: np.ndarray, path: Path, lineno: int) -> None:
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1], atol=1e-6):
        raise SparkError(f"line {lineno}: pose is not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)", path)


def read_log_with_ids(path: str | Path) -> tuple[list[int], np.ndarray]:
    """Frame ids (first number of each metadata line) and poses (T,4,4) of a .log file."""
    path = Path(path)
    lines = [(i + 1, ln) for i, ln in enumerate(_lines(path)) if ln.strip()]
    if not lines:
        raise SparkError("empty trajectory", path)
    if len(lines) % 5:
        raise SparkError(f"a .log trajectory has 5 lines per pose (metadata + 4x4), got {len(lines)} non-empty lines", path)
    ids, poses = [], []
    for k in range(0, len(lines), 5):
        lineno, meta = lines[k]
        m = meta.split()
        if len(m) != 3 or not all(p.lstrip("-").isdigit() for p in m):
            raise SparkError(f"line {lineno}: expected metadata 'id id next' (3 integers), got {meta.strip()!r}", path)
        rows = [_floats(ln, 4, path, no, "a matrix row") for no, ln in lines[k + 1 : k + 5]]
        T = np.array(rows, dtype=np.float64)
        _check_rigid(T, path, lines[k + 1][0])
        ids.append(int(m[0]))
        poses.append(T)
    return ids, np.stack(poses)


def read_log(path: str | Path) -> np.ndarray:
    """Poses (T,4,4) camera-to-world, in file order."""
    return read_log_with_ids(path)[1]


def write_log(path: str | Path, poses: np.ndarray, ids: list[int] | None = None) -> None:
    """Write poses (T,4,4) as a .log trajectory (atomically). `ids` default to 0..T-1."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must be (T,4,4), got {poses.shape}")
    ids = list(range(len(poses))) if ids is None else [int(i) for i in ids]
    out = []
    for i, T in zip(ids, poses):
        out.append(f"{i} {i} {i + 1}")
        # repr-precision floats so write -> read is exact.
        out.extend(" ".join(repr(float(v)) for v in row) for row in T)
    with atomic_file(path) as tmp:
        tmp.write_text("\n".join(out) + "\n")


def quat_to_pose(t: np.ndarray, q_xyzw: np.ndarray) -> np.ndarray:
    """Translations (T,3) + unit quaternions (T,4) in x y z w order -> (T,4,4)."""
    t, q = np.asarray(t, dtype=np.float64), np.asarray(q_xyzw, dtype=np.float64)
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q).as_matrix()  # scipy normalizes; scalar-last like TUM
    T[:, :3, 3] = t
    return T


def read_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM `timestamp tx ty tz qx qy qz qw` lines -> timestamps (T,) seconds, poses (T,4,4) camera-to-world."""
    path = Path(path)
    stamps, rows = [], []
    for i, ln in enumerate(_lines(path)):
        s = ln.strip()
        if not s or s.startswith("#"):
            continue
        v = _floats(s, 8, path, i + 1, "timestamp tx ty tz qx qy qz qw")
        q = np.array(v[4:])
        if not 0.9 < np.linalg.norm(q) < 1.1:
            raise SparkError(f"line {i + 1}: quaternion is not unit length (|q| = {np.linalg.norm(q):.3g})", path)
        stamps.append(v[0])
        rows.append(v[1:])
    if not rows:
        raise SparkError("no poses in TUM trajectory", path)
    a = np.array(rows)
    return np.array(stamps), quat_to_pose(a[:, :3], a[:, 3:])


def write_tum_trajectory(path: str | Path, timestamps: np.ndarray, poses: np.ndarray) -> None:
    """Write TUM `timestamp tx ty tz qx qy qz qw` lines (atomically)."""
    poses = np.asarray(poses, dtype=np.float64)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    out = ["# timestamp tx ty tz qx qy qz qw"]
    for s, T, qq in zip(timestamps, poses, q):
        out.append(" ".join(repr(float(x)) for x in [s, *T[:3, 3], *qq]))
    with atomic_file(path) as tmp:
        tmp.write_text("\n".join(out) + "\n")
