"""Rig reader: exact round trip of known values, prefetching, and every validation error (file named + problem)."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from spark_cli.errors import SparkError
from spark_cli.rig.format import CameraSpec, Intrinsics, RigSpec, load_rig, save_rig
from spark_cli.rig.reader import RigReader, parse_frames
from spark_cli.rig.validation import validate_rig

REPO = Path(__file__).resolve().parents[1]
W, H, T = 32, 24, 4


def depth_raw(c: int, t: int) -> np.ndarray:
    """Known uint16 depth: a ramp unique to camera c and frame t, with a hole at (0, 0)."""
    d = (1000 + 7 * np.arange(H * W).reshape(H, W) + 100 * t + 1000 * c).astype(np.uint16)
    d[0, 0] = 0
    return d


def color_rgb(c: int, t: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 255  # pure red in RGB: a BGR/RGB mix-up reads back blue
    img[..., 1] = 10 * t
    img[..., 2] = 50 * c
    return img


def make_rig(root: Path, cams: int = 2, frames: int = T, fps: float = 10.0, scale: float = 1000.0) -> Path:
    specs = [
        CameraSpec(f"cam{c:02d}", W, H, Intrinsics(20.0 + c, 21.0, 15.5, 11.5), np.eye(4) if c == 0 else None) for c in range(cams)
    ]
    save_rig(RigSpec("tiny", fps, specs, scale, root), root)
    for c in range(cams):
        for t in range(frames):
            (root / f"cam{c:02d}" / "color").mkdir(parents=True, exist_ok=True)
            (root / f"cam{c:02d}" / "depth").mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(root / f"cam{c:02d}/color/{t:06d}.png"), cv2.cvtColor(color_rgb(c, t), cv2.COLOR_RGB2BGR))
            assert cv2.imwrite(str(root / f"cam{c:02d}/depth/{t:06d}.png"), depth_raw(c, t))
    return root


@pytest.fixture
def rig(tmp_path) -> Path:
    return make_rig(tmp_path / "rig")


# ---------------------------------------------------------------- round trip


def test_round_trip_exact_metres_and_rgb(rig):
    r = RigReader(rig)
    assert len(r) == T and r.rig.ids == ["cam00", "cam01"]
    for t in range(T):
        f = r[t]
        assert f.index == t and f.timestamp == pytest.approx(t / 10.0) and f.timestamps == [f.timestamp] * 2
        for c in range(2):
            assert f.color[c].dtype == np.uint8 and f.color[c].shape == (H, W, 3)
            np.testing.assert_array_equal(f.color[c], color_rgb(c, t))
            assert f.depth[c].dtype == np.float32
            np.testing.assert_array_equal(f.depth[c], depth_raw(c, t).astype(np.float32) / np.float32(1000))
    f = r[1]
    assert f.depth[0][0, 0] == 0.0  # hole stays "no measurement"
    assert f.depth[1][0, 1] == pytest.approx((1000 + 7 + 100 + 1000) / 1000.0)  # 2.107 m
    np.testing.assert_allclose(f.K[1], [[21.0, 0, 15.5], [0, 21.0, 11.5], [0, 0, 1]])
    assert r[-1].index == T - 1
    with pytest.raises(IndexError):
        r[T]


def test_depth_scale_is_applied(tmp_path):
    root = make_rig(tmp_path / "r", cams=1, frames=1, scale=5000.0)
    d = RigReader(root)[0].depth[0]
    np.testing.assert_allclose(d, depth_raw(0, 0) / 5000.0, rtol=1e-6)


def test_select_cams_and_frames(rig):
    r = RigReader(rig, cams="1", frames=parse_frames("1:3"))  # "1" = the first camera
    assert len(r) == 2 and r.rig.ids == ["cam00"]
    r = RigReader(rig, cams="cam01", frames=parse_frames("2:"))
    assert [f.index for f in r] == [2, 3]
    np.testing.assert_array_equal(r[0].color[0], color_rgb(1, 2))
    assert parse_frames("-1") == slice(-1, None) and parse_frames("3") == slice(3, 4)
    with pytest.raises(SparkError, match="A:B"):
        parse_frames("x:y")


def test_stream_prefetches_in_background_with_bounded_lookahead(rig):
    r = RigReader(rig, threads=2)
    calls, threads = [], set()
    orig = r.__getitem__

    def spy(i):
        calls.append(i)
        threads.add(threading.get_ident())
        return orig(i)

    r.__getitem__ = spy  # type: ignore[method-assign]
    prefetch = 2
    seen = []
    for k, f in enumerate(RigReader.stream(r, prefetch=prefetch)):
        # never more than `prefetch` frames decoded ahead of the consumer: memory stays flat
        assert len(calls) <= k + 1 + prefetch
        seen.append(f.index)
    assert seen == list(range(T))
    assert threading.get_ident() not in threads  # decoding happened in worker threads


# ---------------------------------------------------------------- validation errors


def error_of(root: Path, deep: bool = True) -> SparkError:
    with pytest.raises(SparkError) as e:
        validate_rig(root, deep=deep)
    return e.value


def test_camera_missing_frames(rig):
    (rig / "cam01/depth/000003.png").unlink()
    e = error_of(rig)
    assert e.path.endswith("cam01/depth") and "missing frame 000003" in e.message


def test_camera_missing_frame_in_the_middle(rig):
    (rig / "cam00/color/000001.png").unlink()
    e = error_of(rig)
    assert e.path.endswith("cam00/color") and "missing frame 000001" in e.message


def test_camera_with_extra_frames(tmp_path):
    rig = make_rig(tmp_path / "rig3", cams=3)
    for kind in ("color", "depth"):
        src = rig / f"cam01/{kind}/000000.png"
        (rig / f"cam01/{kind}/000004.png").write_bytes(src.read_bytes())
        (rig / f"cam01/{kind}/000005.png").write_bytes(src.read_bytes())
    e = error_of(rig)
    assert "cam01" in e.path and "extra frame 000004 (and 1 more, up to 000005)" in e.message
    assert "has frames 0..3" in e.message


def test_frame_stored_twice(rig):
    cv2.imwrite(str(rig / "cam00/color/000002.jpg"), color_rgb(0, 2))
    e = error_of(rig)
    assert e.path.endswith("cam00/color") and "000002" in e.message and "twice" in e.message


def test_missing_folder(rig):
    for p in (rig / "cam01/depth").iterdir():
        p.unlink()
    (rig / "cam01/depth").rmdir()
    e = error_of(rig)
    assert e.path.endswith("cam01/depth") and "missing folder" in e.message


def test_color_size_mismatch(rig):
    cv2.imwrite(str(rig / "cam01/color/000002.png"), np.zeros((H, W + 8, 3), np.uint8))
    e = error_of(rig)
    assert e.path.endswith("cam01/color/000002.png")
    assert f"{W + 8}x{H}" in e.message and f"rig.yaml says {W}x{H}" in e.message


def test_depth_size_mismatch(rig):
    cv2.imwrite(str(rig / "cam00/depth/000001.png"), np.ones((H + 2, W), np.uint16))
    e = error_of(rig)
    assert e.path.endswith("cam00/depth/000001.png") and f"{W}x{H + 2}" in e.message


@pytest.mark.parametrize("bad", [np.ones((H, W), np.uint8), np.ones((H, W, 3), np.uint16)], ids=["8bit", "3channel"])
def test_depth_not_16bit_single_channel(rig, bad):
    cv2.imwrite(str(rig / "cam00/depth/000002.png"), bad)
    e = error_of(rig)
    assert e.path.endswith("cam00/depth/000002.png") and "16-bit" in e.message


def test_truncated_depth_png(rig):
    p = rig / "cam01/depth/000001.png"
    p.write_bytes(p.read_bytes()[:-40])
    e = error_of(rig)
    assert e.path == str(p) and "truncated" in e.message


def test_truncated_color_jpeg(rig):
    # OpenCV decodes a cut JPEG without complaint (grey bottom): the reader must still refuse it.
    p = rig / "cam00/color/000003.png"
    p.unlink()
    j = p.with_suffix(".jpg")
    cv2.imwrite(str(j), (np.random.default_rng(0).random((H, W, 3)) * 255).astype(np.uint8))
    j.write_bytes(j.read_bytes()[: len(j.read_bytes()) // 2])
    e = error_of(rig)
    assert e.path == str(j) and "truncated" in e.message


@pytest.mark.parametrize("content,word", [(b"not an image at all", "unreadable"), (b"", "empty")])
def test_unreadable_or_empty_image(rig, content, word):
    p = rig / "cam00/depth/000000.png"
    p.write_bytes(content)
    e = error_of(rig, deep=False)
    assert e.path == str(p) and word in e.message


def test_shallow_validation_checks_lists_only(rig):
    (rig / "cam00/depth/000003.png").write_bytes(b"junk")
    assert validate_rig(rig, deep=False) == T  # frame 3 is not decoded
    assert "unreadable" in error_of(rig, deep=True).message


def edit_yaml(rig: Path, fn) -> None:
    doc = yaml.safe_load((rig / "rig.yaml").read_text())
    fn(doc)
    (rig / "rig.yaml").write_text(yaml.safe_dump(doc))


def test_bad_yaml(rig):
    (rig / "rig.yaml").write_text("name: x\ncameras: [\n  - id: a\n")
    e = error_of(rig)
    assert e.path.endswith("rig.yaml") and "invalid YAML at line" in e.message


def test_no_rig_yaml(rig):
    (rig / "rig.yaml").unlink()
    e = error_of(rig)
    assert e.path.endswith("rig.yaml") and "no rig.yaml" in e.message


def test_rig_yaml_not_a_mapping(rig):
    (rig / "rig.yaml").write_text("- 1\n- 2\n")
    assert "mapping" in error_of(rig).message


@pytest.mark.parametrize(
    "remove,where",
    [
        (lambda d: d.pop("cameras"), "'cameras' in rig.yaml"),
        (lambda d: d["cameras"][1].pop("id"), "'id' in cameras[1]"),
        (lambda d: d["cameras"][0].pop("width"), "'width' in cameras[0]"),
        (lambda d: d["cameras"][0].pop("intrinsics"), "'intrinsics' in cameras[0]"),
        (lambda d: d["cameras"][1]["intrinsics"].pop("fy"), "'fy' in cameras[1].intrinsics"),
        (lambda d: d["cameras"][0]["intrinsics"].pop("cx"), "'cx' in cameras[0].intrinsics"),
    ],
)
def test_missing_keys(rig, remove, where):
    edit_yaml(rig, remove)
    e = error_of(rig)
    assert e.path.endswith("rig.yaml") and f"missing key {where}" in e.message


@pytest.mark.parametrize(
    "key,value,word",
    [
        ("fx", float("nan"), "positive and finite"),
        ("fy", -500.0, "positive and finite"),
        ("fx", 0.0, "positive and finite"),
        ("cx", -1.0, "non-negative and finite"),
        ("cy", float("inf"), "non-negative and finite"),
        ("fx", "abc", "must be a number"),
    ],
)
def test_bad_intrinsics(rig, key, value, word):
    edit_yaml(rig, lambda d: d["cameras"][1]["intrinsics"].__setitem__(key, value))
    e = error_of(rig)
    assert e.path.endswith("rig.yaml") and f"cameras[1].intrinsics.{key}" in e.message and word in e.message


@pytest.mark.parametrize(
    "edit,word",
    [
        (lambda d: d["cameras"][0].__setitem__("width", 32.5), "whole number"),
        (lambda d: d["cameras"][0].__setitem__("height", -24), "positive"),
        (lambda d: d["cameras"][1].__setitem__("id", "cam00"), "duplicate camera id"),
        (lambda d: d["cameras"][1].__setitem__("id", "a/b"), "folder name"),
        (lambda d: d["cameras"][0]["intrinsics"].__setitem__("distortion", 0.1), "distortion"),
        (lambda d: d["cameras"][0]["intrinsics"].__setitem__("distortion", [0.1, float("nan"), 0, 0]), "distortion must be finite"),
        (lambda d: d["cameras"][0].__setitem__("T_world_cam", [[1, 0, 0], [0, 1, 0]]), "4x4"),
        (lambda d: d["cameras"][0].__setitem__("T_world_cam", (2 * np.eye(4)).tolist()), "not a rigid transform"),
        (lambda d: d.__setitem__("fps", 0), "fps"),
        (lambda d: d.__setitem__("depth_scale", -1), "depth_scale"),
        (lambda d: d.__setitem__("color_registered", "yes"), "color_registered"),
        (lambda d: d.__setitem__("cameras", []), "non-empty list"),
    ],
)
def test_other_bad_rig_yaml(rig, edit, word):
    edit_yaml(rig, edit)
    e = error_of(rig)
    assert e.path.endswith("rig.yaml") and word in e.message


def test_loaded_spec_matches_what_was_written(rig):
    spec = load_rig(rig)
    assert spec.name == "tiny" and spec.fps == 10.0 and spec.depth_scale == 1000.0 and spec.color_registered
    np.testing.assert_array_equal(spec.cameras[0].T_world_cam, np.eye(4))
    assert spec.cameras[1].T_world_cam is None and spec.cameras[0].intrinsics.fx == 20.0


# ---------------------------------------------------------------- command line


@pytest.mark.parametrize("damage", ["yaml", "truncated"])
def test_cli_bad_rig_exit_2_single_line(rig, damage):
    if damage == "yaml":
        (rig / "rig.yaml").write_text("cameras: {{{")
        culprit = rig / "rig.yaml"
    else:
        culprit = rig / "cam00/depth/000000.png"  # sampled by `spark info`
        culprit.write_bytes(culprit.read_bytes()[:-30])
    res = subprocess.run([sys.executable, "-m", "spark_cli.cli", "info", str(rig)], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("spark: error: ") and str(culprit) in lines[0]
    assert "Traceback" not in res.stderr and res.stdout == ""


def test_docs_worked_example_depth_pixel_to_world(tmp_path):
    """docs/dataset-format.md: depth 1850 at (u, v) = (400, 300) -> world (2.85, 2.21319, 0.21633)."""
    import torch

    from spark_cli.geometry.projection import backproject, transform

    root = tmp_path / "ex"
    T = np.array([[0, 0, 1, 1.0], [0, 1, 0, 2.0], [-1, 0, 0, 0.5], [0, 0, 0, 1]])
    save_rig(RigSpec("ex", 30.0, [CameraSpec("cam01", 640, 480, Intrinsics(525.0, 525.0, 319.5, 239.5), T)], 1000.0, root), root)
    d = np.zeros((480, 640), np.uint16)
    d[300, 400] = 1850
    (root / "cam01/depth").mkdir(parents=True)
    (root / "cam01/color").mkdir()
    cv2.imwrite(str(root / "cam01/depth/000000.png"), d)
    cv2.imwrite(str(root / "cam01/color/000000.png"), np.zeros((480, 640, 3), np.uint8))
    f = RigReader(root)[0]
    cam = f.cameras[0]
    p = transform(torch.from_numpy(cam.T_world_cam).float()[None], backproject(torch.from_numpy(f.depth[0])[None], torch.from_numpy(cam.intrinsics.K).float()[None]))
    np.testing.assert_allclose(p[0, 300, 400].numpy(), [2.85, 2.21319, 0.21633], atol=1e-5)
