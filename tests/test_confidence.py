"""Measurement confidence (Eq. 10): edges and flying pixels fall below tau, flat and 60-degree slanted planes stay above."""

import numpy as np
import torch

from spark_cli.config import FuseConfig
from spark_cli.fusion.confidence import depth_statistics, measurement_confidence, sigma_z
from spark_cli.synth.noise import apply_noise

H, W, F = 120, 160, 131.25
K = torch.tensor([[[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]]])
CFG = FuseConfig()


def slanted_plane(theta_deg: float, z0: float) -> np.ndarray:
    """Depth of a plane through (0,0,z0) whose normal is tilted by theta about the camera y axis, cut to 0.4-4.5 m."""
    th = np.radians(theta_deg)
    x = (np.arange(W) - (W / 2 - 0.5)) / F
    with np.errstate(divide="ignore"):
        z = z0 * np.cos(th) / (np.sin(th) * x + np.cos(th))
    z = np.where((z > 0.4) & (z < 4.5), z, 0.0)
    return np.tile(z, (H, 1)).astype(np.float32)


def conf(depth: np.ndarray) -> np.ndarray:
    C, _ = measurement_confidence(torch.from_numpy(depth)[None], K, CFG)
    return C[0].numpy()


def test_flat_noise_free_is_one_and_range_is_unit():
    C = conf(np.full((H, W), 2.0, np.float32))
    assert np.allclose(C, 1.0)
    C = conf(apply_noise(slanted_plane(45, 2.0), "kinect", 0, flying=0.0))
    assert C.min() >= 0.0 and C.max() <= 1.0


def test_depth_step_edge_below_tau_flat_parts_above():
    d = np.full((H, W), 1.5, np.float32)
    d[:, W // 2 :] = 2.5
    for noise in ("none", "kinect"):
        dn = apply_noise(d, noise, 1, flying=0.3)
        C = conf(dn)
        inner = slice(2, H - 2)
        assert (C[inner, W // 2 - 1 : W // 2 + 1] < CFG.tau).all(), noise  # the two edge columns
        assert (C[inner, : W // 2 - 4] > CFG.tau).mean() > 0.99, noise  # flat foreground
        assert (C[inner, W // 2 + 4 :] > CFG.tau).mean() > 0.99, noise  # flat background


def test_flying_pixels_between_surfaces_below_tau():
    d = np.full((H, W), 1.0, np.float32)
    d[:, W // 2 + 1 :] = 2.0
    d[:, W // 2] = 1.5  # a column of flying pixels halfway between foreground and background
    C = conf(d)
    assert (C[2:-2, W // 2] < CFG.tau).all()


def test_slanted_60_degree_plane_stays_above_tau():
    d = slanted_plane(60, 2.0)
    G, sigma, _, bad = depth_statistics(torch.from_numpy(d)[None], K[:, 0, 0], K[:, 1, 1], CFG)
    c = W // 2
    assert abs(float(G[0, H // 2, c]) - np.tan(np.radians(60))) < 0.05  # G = tan(slant), hand-derived
    C = conf(d)
    inner = (d > 0) & (np.roll(d, 1, 1) > 0) & (np.roll(d, -1, 1) > 0)
    inner[:2], inner[-2:], inner[:, :2], inner[:, -2:] = False, False, False, False
    assert inner.sum() > 0.3 * H * W
    assert (C[inner & (d <= 3.0)] > CFG.tau).all()  # beyond, the far side is seen at grazing ~70-75 deg
    # With Kinect noise (quantized disparity; sigma_z = 6 mm at 2 m) nearly every valid pixel still passes where
    # the plane is at ~2 m. (Its far side, 3-4.5 m away and seen at grazing ~75 deg, is unreliable and may fail.)
    dn = apply_noise(d, "kinect", 2, flying=0.0)
    C = conf(dn)
    ok = inner & (dn > 0) & (np.abs(d - 2.0) < 0.4)
    assert ok.sum() > 0.1 * H * W
    assert (C[ok] > CFG.tau).mean() > 0.95


def test_far_noisy_flat_wall_is_gated_near_one_kept():
    """Absolute reliability: Kinect scatter at 4 m (sigma_z = 2.6 cm) is gated out, at 1.5 m (3.5 mm) kept."""
    far = conf(apply_noise(np.full((H, W), 4.0, np.float32), "kinect", 3, flying=0.0))[2:-2, 2:-2]
    near = conf(apply_noise(np.full((H, W), 1.5, np.float32), "kinect", 4, flying=0.0))[2:-2, 2:-2]
    assert (far > CFG.tau).mean() < 0.3
    assert (near > CFG.tau).mean() > 0.99 and near.mean() > far.mean() + 0.1


def test_invalid_neighbours_count_as_discontinuity():
    d = np.full((H, W), 2.0, np.float32)
    d[60, 80] = 0.0  # one missing measurement
    C = conf(d)
    assert C[60, 80] == 0.0
    assert (C[59:62, 79:82] < CFG.tau).all()  # the hole and its 8 neighbours
    assert C[60, 83] > CFG.tau and C[63, 80] > CFG.tau  # farther pixels are untouched
    assert (conf(np.full((H, W), 2.0, np.float32))[0, :] == 1.0).all()  # the image border is not a hole


def test_sensor_noise_model_grows_quadratically():
    z = torch.tensor([0.4, 1.0, 2.0, 4.0])
    s = sigma_z(z, CFG).numpy()
    assert np.allclose(s, 0.0012 + 0.0019 * (z.numpy() - 0.4) ** 2)
    assert np.all(np.diff(s) > 0)
