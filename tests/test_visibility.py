"""Visibility (Eq. 11-12): field of view, occlusion by a nearer surface, free space, depth-dependent tolerance."""

import numpy as np
import torch

from fusion_synth import F, H, W, plane_depth
from spark_cli.config import FuseConfig
from spark_cli.fusion.confidence import sigma_z
from spark_cli.fusion.visibility import classify, pack_tolerance, table_words, tile_index, tolerance, visibility, word_inverse_variance, word_tolerance
from spark_cli.geometry import se3

CFG = FuseConfig()
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])


def setup():
    """Camera j at (2,0,1) looking at -x onto the wall x = 0.5 (1.5 m away)."""
    T = se3.look_at(np.array([2.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    depth = plane_depth(T, np.array([1.0, 0.0, 0.0]), 0.5, K)
    return T, depth


def run(points):
    T, depth = setup()
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    V, free = visibility(t(points), t(T), t(K), t(depth), CFG)
    return V.numpy(), free.numpy()


def test_point_behind_nearer_surface_is_not_visible():
    V, free = run([[0.0, 0.0, 1.0], [-1.0, 0.1, 1.1]])  # behind the wall, on camera j's optical axis
    assert not V.any() and not free.any()


def test_point_on_the_surface_is_visible():
    V, free = run([[0.5, 0.0, 1.0], [0.5, 0.2, 0.9]])
    assert V.all() and not free.any()


def test_point_in_free_space_is_flagged():
    V, free = run([[1.2, 0.0, 1.0]])  # 0.8 m in front of the wall: j looks through it
    assert free.all() and V.all()  # Eq. 12 calls it visible (Z < D); the free-space flag is the evidence against it


def test_outside_field_of_view_or_behind_camera():
    V, free = run([[0.5, 3.0, 1.0], [3.0, 0.0, 1.0]])  # far to the side; behind the camera
    assert not V.any() and not free.any()


def test_no_measurement_means_no_visibility():
    T, depth = setup()
    depth[:] = 0.0
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    V, free = visibility(t([[0.5, 0.0, 1.0]]), t(T), t(K), t(depth), CFG)
    assert not V.any() and not free.any()


def test_tolerance_grows_with_depth_and_classify():
    d = torch.tensor([1.0, 4.0])
    tol = tolerance(sigma_z(d, CFG), torch.zeros(2), CFG)
    assert tol[1] > 3 * tol[0]  # sensor noise ~ z^2
    z = torch.tensor([1.0 + 0.5 * float(tol[0]), 4.0 - 2.0 * float(tol[1])])
    vis, agree, free = classify(z, d, tol, torch.ones(2, dtype=torch.bool))
    assert agree.tolist() == [True, False] and free.tolist() == [False, True] and vis.all()


def test_tile_index_is_tile_major():
    """16-px tiles, 3 per image row: (u, v) = (17, 2) is tile 1, local row 2, column 1 -> 256 + 2 * 16 + 1."""
    u = torch.tensor([17.0, 0.0, 47.0, 5.0])
    v = torch.tensor([2.0, 16.0, 31.0, 3.0])
    ok = torch.tensor([True, True, True, False])
    assert tile_index(u, v, ok, 16, 3).tolist() == [256 + 2 * 16 + 1, 3 * 256, 5 * 256 + 15 * 16 + 15, 0]


def test_packed_tolerance_and_standard_error_round_trip():
    """tol 2.345 cm, se 1.25 mm -> 235 * 256 + 12 (exact in float32); in the table words (with confidence steps and a
    colour): back 2.35 cm (ceil to 0.1 mm) and 1 / (0.125 cm)^2 = 64 per cm^2 (se at the middle of its 0.1 mm step);
    se beyond 2.55 cm saturates. The words hold the confidence steps and the colour unchanged, also where the
    standard-error byte is >= 128 (the word's sign bit)."""
    x = pack_tolerance(torch.tensor([0.02345, 0.05, 6.6]), torch.tensor([0.00125, 0.1, 0.0129]))
    assert x.tolist() == [235 * 256 + 12, 500 * 256 + 255, 65535 * 256 + 129]
    q = torch.tensor([16384.0, 0.0, 9831.0])
    rgb = torch.tensor([0, 255 + 256 * 7 + 65536 * 255, 2**24 - 1], dtype=torch.int32)
    w1, w2 = table_words(x, q, rgb)
    assert torch.allclose(word_tolerance(w1), torch.tensor([0.0235, 0.05, 6.5535]))
    assert torch.allclose(word_inverse_variance(w2), torch.tensor([64.0, 1 / 2.555**2, 1 / 1.295**2]))
    assert (w1 >> 16).tolist() == q.tolist() and (w2 & (2**24 - 1)).tolist() == rgb.tolist()
