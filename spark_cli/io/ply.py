"""Fused point clouds as binary little-endian PLY (and .npz), written atomically.

vertex: float x, y, z (metres, world); uchar red, green, blue; float confidence ([0,1]); uchar views.
Readable by open3d.t.io.read_point_cloud (custom attributes appear as point.confidence / point.views) and plyfile.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from spark_cli.errors import SparkError
from spark_cli.fusion.cloud import RECORD, FusedCloud
from spark_cli.io.atomic import atomic_file
from spark_cli.validate import regular_file

VERTEX = RECORD  # the vertex element's properties, in this order (fusion/cloud.py)
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2",
    "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4", "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
}
_HEADER_TYPES = {"x": "float", "y": "float", "z": "float", "red": "uchar", "green": "uchar", "blue": "uchar", "confidence": "float", "views": "uchar"}


def cloud_records(cloud: FusedCloud) -> np.ndarray:
    """(M,) VERTEX records of `cloud`: the ones the fusion wrote itself where it did (FusedCloud.records), else built."""
    if cloud.records is not None:
        return cloud.records
    n = len(cloud)
    rec = np.empty(n, VERTEX)
    p = np.asarray(cloud.points, np.float32).reshape(n, 3)
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    c = np.asarray(cloud.colors, np.uint8).reshape(n, 3)
    rec["red"], rec["green"], rec["blue"] = c[:, 0], c[:, 1], c[:, 2]
    rec["confidence"] = np.ones(n, np.float32) if cloud.confidence is None else np.asarray(cloud.confidence, np.float32)
    rec["views"] = np.ones(n, np.uint8) if cloud.views is None else np.asarray(cloud.views, np.uint8)
    return rec


def ply_header(n: int) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", "comment SPARK fused cloud: metres, world frame (T_world_cam poses)", f"element vertex {n}"]
    lines += [f"property {_HEADER_TYPES[name]} {name}" for name in VERTEX.names]
    return ("\n".join(lines) + "\nend_header\n").encode("ascii")


def ply_parts(cloud: FusedCloud) -> tuple[bytes, memoryview]:
    """Header and body of the PLY file of `cloud`; the body is the record buffer itself (no 13 MB copy at 8 x VGA)."""
    rec = cloud_records(cloud)
    return ply_header(len(rec)), memoryview(rec.view(np.uint8))


def ply_bytes(cloud: FusedCloud) -> bytes:
    return b"".join(ply_parts(cloud))


def npz_bytes(cloud: FusedCloud) -> bytes:
    """The same attributes as arrays in an (uncompressed) .npz."""
    rec = cloud_records(cloud)
    buf = io.BytesIO()
    np.savez(buf, points=np.stack([rec["x"], rec["y"], rec["z"]], 1), colors=np.stack([rec["red"], rec["green"], rec["blue"]], 1), confidence=rec["confidence"], views=rec["views"])
    return buf.getvalue()


def cloud_parts(cloud: FusedCloud, fmt: str) -> tuple:
    """The file content of `cloud` in format ply | npz, as buffers to write one after the other."""
    return (npz_bytes(cloud),) if fmt == "npz" else ply_parts(cloud)


def cloud_bytes(cloud: FusedCloud, fmt: str) -> bytes:
    """The file content of `cloud` in format ply | npz (what a worker sends back to the driver)."""
    return b"".join(cloud_parts(cloud, fmt))


def write_bytes(path: str | Path, *data) -> int:
    """Write the buffers `data` to `path` (temporary name + rename: an interrupted write leaves no file); returns
    the file size in bytes."""
    path = Path(path)
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as f:
            for d in data:
                f.write(d)
    return sum(memoryview(d).nbytes for d in data)


def write_ply(path: str | Path, cloud: FusedCloud) -> Path:
    """Write `cloud` to `path` atomically."""
    write_bytes(path, *ply_parts(cloud))
    return Path(path)


def parse_header(data: bytes, path) -> tuple[str | None, list[tuple[str, int, list]], int]:
    """(format, [(element, count, [(name, dtype | ("list", count dtype, item dtype))])], offset of the body)."""
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0 or data.find(b"\n", end) < 0:
        raise SparkError("not a PLY file (no 'ply' magic or end_header)", path)
    body = data.index(b"\n", end) + 1
    fmt, elements = None, []
    try:
        for line in data[:body].decode("ascii", "replace").splitlines():
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "format":
                fmt = parts[1]
            elif parts[0] == "element":
                elements.append((parts[1], int(parts[2]), []))
            elif parts[0] == "property" and elements:
                if parts[1] == "list":
                    elements[-1][2].append((parts[4], ("list", _PLY_TYPES[parts[2]], _PLY_TYPES[parts[3]])))
                else:
                    elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]] if parts[1] in _PLY_TYPES else None))
    except (IndexError, KeyError, ValueError):
        raise SparkError(f"malformed PLY header line {line.strip()!r}", path) from None
    return fmt, elements, body


def check_ply_complete(path: str | Path, what: str = "PLY file") -> dict[str, int]:
    """A binary PLY must hold at least the bytes its header announces (list properties counted as triangles:
    3 items, what a triangle mesh needs): a cut file is an error before a reader that would load part of it.
    Returns the announced count of each element ({"vertex": V, "face": F}) for the caller to compare."""
    path = regular_file(path, what)
    with open(path, "rb") as f:
        fmt, elements, body = parse_header(f.read(1 << 16), path)
    counts = {name: count for name, count, _ in elements}
    if not (fmt or "").startswith("binary"):
        return counts
    need = 0
    for name, count, props in elements:
        size = 0
        for prop, t in props:
            if t is None:
                raise SparkError(f"unknown property type in element '{name}' ({prop})", path)
            size += np.dtype(t[1]).itemsize + 3 * np.dtype(t[2]).itemsize if isinstance(t, tuple) else np.dtype(t).itemsize
        need += count * size
    have = path.stat().st_size - body
    if have < need:
        announced = ", ".join(f"{n} {c}" for n, c in counts.items()) or "no elements"
        raise SparkError(f"truncated {what}: its header announces {announced} ({need} bytes of data), the file holds {have}", path)
    return counts


def read_ply(path: str | Path) -> FusedCloud:
    """Read a binary little-endian vertex PLY (ours or any with x,y,z[,red,green,blue][,confidence][,views])."""
    path = regular_file(path, "PLY file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SparkError(f"cannot read PLY file ({e.strerror or type(e).__name__})", path) from None
    fmt, elements, body = parse_header(data, path)
    vertex = next((e for e in elements if e[0] == "vertex"), None)
    n = None if vertex is None else vertex[1]
    props = []
    for name, t in (vertex[2] if vertex else []):  # elements after the vertices (faces) are ignored
        if t is None or isinstance(t, tuple):
            raise SparkError(f"unsupported vertex property '{name}'", path)
        props.append((name, t))
    if fmt != "binary_little_endian":
        raise SparkError(f"only binary_little_endian PLY is supported, got {fmt!r}", path)
    names = [p[0] for p in props]
    if n is None or not {"x", "y", "z"} <= set(names):
        raise SparkError("PLY has no vertex element with x, y, z", path)
    dt = np.dtype(props)
    if len(data) - body < n * dt.itemsize:
        raise SparkError(f"truncated PLY: {n} vertices announced, {(len(data) - body) // dt.itemsize} present", path)
    rec = np.frombuffer(data, dt, count=n, offset=body)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float32)
    cols = np.stack([rec[c] for c in ("red", "green", "blue")], 1).astype(np.uint8) if {"red", "green", "blue"} <= set(names) else np.zeros((n, 3), np.uint8)
    conf = rec["confidence"].astype(np.float32) if "confidence" in names else None
    views = rec["views"].astype(np.uint8) if "views" in names else None
    return FusedCloud(pts, cols, conf, views)


def write_npz(path: str | Path, cloud: FusedCloud) -> Path:
    """`cloud` as .npz (see npz_bytes), atomically."""
    write_bytes(path, npz_bytes(cloud))
    return Path(path)


def read_npz(path: str | Path) -> FusedCloud:
    path = regular_file(path, "npz file")
    try:
        with np.load(path) as z:
            return FusedCloud(z["points"].astype(np.float32), z["colors"].astype(np.uint8), z["confidence"].astype(np.float32), z["views"].astype(np.uint8))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise SparkError(f"not a SPARK fused-cloud npz ({e})", path) from None


def write_cloud(path: str | Path, cloud: FusedCloud) -> Path:
    """By extension: .ply or .npz."""
    return write_npz(path, cloud) if str(path).endswith(".npz") else write_ply(path, cloud)


def read_cloud(path: str | Path) -> FusedCloud:
    return read_npz(path) if str(path).endswith(".npz") else read_ply(path)
