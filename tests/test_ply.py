"""PLY output: binary little-endian, all attributes through open3d and plyfile, atomic writes, the writer thread."""

import numpy as np
import open3d as o3d
import plyfile
import pytest

import spark_cli.io.ply as ply
from spark_cli.errors import SparkError
from spark_cli.fusion.cloud import FusedCloud
from spark_cli.io.writer import AsyncWriter


def cloud(n=1000, seed=0):
    r = np.random.default_rng(seed)
    return FusedCloud(
        r.normal(size=(n, 3)).astype(np.float32),
        r.integers(0, 256, (n, 3)).astype(np.uint8),
        r.uniform(0.6, 1, n).astype(np.float32),
        r.integers(1, 9, n).astype(np.uint8),
    )


def test_roundtrip_open3d_plyfile_and_ours(tmp_path):
    c = cloud()
    p = ply.write_ply(tmp_path / "frame_000000.ply", c)
    assert p.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert p.stat().st_size == len(ply.ply_header(len(c))) + 20 * len(c)  # 3*4 + 3 + 4 + 1 bytes per point
    t = o3d.t.io.read_point_cloud(str(p))
    assert np.array_equal(t.point.positions.numpy(), c.points)
    assert np.array_equal(t.point.colors.numpy(), c.colors)
    assert np.array_equal(t.point.confidence.numpy().ravel(), c.confidence)
    assert np.array_equal(t.point.views.numpy().ravel(), c.views)
    v = plyfile.PlyData.read(str(p))["vertex"].data
    assert np.array_equal(v["x"], c.points[:, 0]) and np.array_equal(v["blue"], c.colors[:, 2])
    assert np.array_equal(v["confidence"], c.confidence) and np.array_equal(v["views"], c.views)
    back = ply.read_ply(p)
    for a in ("points", "colors", "confidence", "views"):
        assert np.array_equal(getattr(back, a), getattr(c, a))


def test_npz_roundtrip_and_empty_cloud(tmp_path):
    c = cloud(10)
    back = ply.read_cloud(ply.write_cloud(tmp_path / "f.npz", c))
    assert np.array_equal(back.points, c.points) and np.array_equal(back.views, c.views)
    empty = FusedCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), np.zeros(0, np.uint8))
    assert len(ply.read_ply(ply.write_ply(tmp_path / "e.ply", empty))) == 0
    assert len(plyfile.PlyData.read(str(tmp_path / "e.ply"))["vertex"].data) == 0


def test_interrupted_write_leaves_no_ply(tmp_path, monkeypatch):
    real_open = open

    class Breaks:
        def __init__(self, f):
            self.f, self.n = f, 0

        def write(self, b):
            self.n += 1
            if self.n == 1:  # interrupted a third of the way through the file's bytes
                self.f.write(b[: len(b) // 3])
                raise KeyboardInterrupt
            return self.f.write(b)

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

    monkeypatch.setattr(ply, "open", lambda path, mode: Breaks(real_open(path, mode)), raising=False)
    with pytest.raises(KeyboardInterrupt):
        ply.write_ply(tmp_path / "frame_000001.ply", cloud())
    assert list(tmp_path.iterdir()) == []  # neither the .ply nor its temporary


def test_truncated_or_foreign_files_are_one_line_errors(tmp_path):
    p = ply.write_ply(tmp_path / "a.ply", cloud(100))
    (tmp_path / "cut.ply").write_bytes(p.read_bytes()[:-50])
    with pytest.raises(SparkError, match="truncated"):
        ply.read_ply(tmp_path / "cut.ply")
    (tmp_path / "x.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    with pytest.raises(SparkError, match="binary_little_endian"):
        ply.read_ply(tmp_path / "x.ply")
    with pytest.raises(SparkError, match="not found"):
        ply.read_ply(tmp_path / "missing.ply")


def test_writer_thread_writes_in_order_and_reraises(tmp_path):
    with AsyncWriter(max_pending=2) as w:
        for i in range(5):
            w.submit(ply.write_ply, tmp_path / f"frame_{i:06d}.ply", cloud(50, i))
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"frame_{i:06d}.ply" for i in range(5)]
    assert np.array_equal(ply.read_ply(tmp_path / "frame_000003.ply").points, cloud(50, 3).points)

    def boom():
        raise OSError("disk full")

    w = AsyncWriter()
    w.submit(boom)
    with pytest.raises(OSError, match="disk full"):
        w.close()


def attributes_of(n, seed):
    """attributes()'s planes [x, y, z, r, g, b, confidence, views] (float32) with the edge values: colours 0 / 255,
    confidence 0 / 1 and low bytes >= 128 (the packed words' sign bits), views 1 ... 300 (clamped to 255)."""
    r = np.random.default_rng(seed)
    q = [r.normal(0, 3, n) for _ in range(3)] + [r.integers(0, 256, n) for _ in range(3)] + [r.uniform(0, 1, n), r.integers(1, 301, n)]
    q = [x.astype(np.float32) for x in q]
    q[3][:2], q[6][:2] = (0, 255), (0.0, 1.0)
    return q


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_records_written_by_the_fusion_give_the_same_ply_bytes_as_the_writer(seed):
    import torch

    from spark_cli.fusion.fuseflow import compact, compiled_kernel, records

    n = 5000
    q = attributes_of(n, seed)
    ref = FusedCloud(np.stack(q[:3], 1), np.stack(q[3:6], 1).astype(np.uint8), q[6], np.minimum(q[7], 255).astype(np.uint8))
    expected = ply.ply_bytes(ref)  # the writer's own records (cloud_records), field by field
    sel = torch.from_numpy(np.random.default_rng(seed).permutation(2 * n)[:n])
    dense = torch.zeros((9, 2 * n))
    dense[:8, sel] = torch.from_numpy(np.stack(q))  # compact gathers the owners' entries of finish's planes
    for rec, views in (records([torch.from_numpy(x) for x in q]), compact(sel, dense), compiled_kernel(compact)(sel, dense)):
        for c in (FusedCloud.from_records(rec.numpy()), FusedCloud.from_records(rec.numpy(), views.numpy())):
            assert ply.ply_bytes(c) == expected
            for a in ("points", "colors", "confidence", "views"):
                assert np.array_equal(getattr(c, a), getattr(ref, a))
    assert len(ply.ply_bytes(FusedCloud.from_records(records([torch.zeros(0)] * 8)[0].numpy()))) == len(ply.ply_header(0))
