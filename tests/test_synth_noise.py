"""Depth noise models against their formulas: flat-wall std, quantization, flying pixels, dropouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from spark_cli.errors import SparkError
from spark_cli.synth.noise import (
    KINECT_BASELINE_M,
    KINECT_FOCAL_PX,
    KINECT_SUBPIXEL,
    apply_noise,
    kinect_sigma_z,
    realsense_sigma_z,
    to_uint16,
)

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])


def _wall(z: float) -> np.ndarray:
    """A flat frontal wall: every pixel at depth z."""
    return np.full((240, 320), z, dtype=np.float32)


def test_sigma_formulas():
    assert kinect_sigma_z(0.4) == pytest.approx(0.0012)
    assert kinect_sigma_z(2.4) == pytest.approx(0.0012 + 0.0019 * 4)
    assert realsense_sigma_z(2.0, 525.0) == pytest.approx(4 * 0.08 / (525 * 0.05))


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_kinect_flat_wall_std_matches_model(z):
    noisy = apply_noise(_wall(z), "kinect", np.random.default_rng(1), cos_incidence=np.ones((240, 320)), K=K)
    err = noisy[noisy > 0] - z
    assert (noisy > 0).mean() > 0.99  # frontal and in range: no dropouts
    assert err.std() == pytest.approx(kinect_sigma_z(z), rel=0.15)
    assert abs(err.mean()) < 0.2 * kinect_sigma_z(z)
    # What the PNG stores (1 mm rounding) keeps the same spread.
    saved = to_uint16(noisy).astype(np.float64) / 1000.0
    assert (saved[noisy > 0] - z).std() == pytest.approx(kinect_sigma_z(z), rel=0.15)


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_kinect_depths_are_disparity_quantized(z):
    noisy = apply_noise(_wall(z), "kinect", 7)
    fb = KINECT_FOCAL_PX * KINECT_BASELINE_M
    steps = fb / noisy[noisy > 0] / KINECT_SUBPIXEL
    assert np.abs(steps - np.round(steps)).max() < 1e-2
    assert len(np.unique(noisy[noisy > 0])) > 3  # several levels: the Gaussian spans the quantization step


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_realsense_flat_wall_std_matches_model(z):
    noisy = apply_noise(torch.from_numpy(_wall(z)), "realsense", torch.Generator().manual_seed(3), K=K)
    assert isinstance(noisy, torch.Tensor)
    err = noisy[noisy > 0].double() - z
    assert float(err.std()) == pytest.approx(realsense_sigma_z(z, 525.0), rel=0.15)


def test_none_is_exact_and_unknown_model_is_an_error():
    d = _wall(2.0)
    assert np.array_equal(apply_noise(d, "none", 0), d)
    with pytest.raises(SparkError):
        apply_noise(d, "lidar", 0)


def test_flying_pixels_at_depth_edges():
    """A step from 1.5 m to 3 m: some edge pixels float in between, and only near the edge."""
    d = _wall(3.0)
    d[:, :160] = 1.5
    noisy = apply_noise(d, "kinect", 5, flying=0.5)
    between = (noisy > 1.6) & (noisy < 2.85)
    cols = np.nonzero(between)[1]
    assert between.sum() > 0.2 * 240  # ~half of the 2x240 edge pixels
    assert cols.min() >= 158 and cols.max() <= 161
    assert apply_noise(d, "kinect", 5, flying=0.0)[:, 150:170].max() < 3.2  # no flying pixels when disabled
    assert ((apply_noise(d, "kinect", 5, flying=0.0) > 1.6) & (apply_noise(d, "kinect", 5, flying=0.0) < 2.85)).sum() == 0


def test_dropouts_out_of_range_and_grazing():
    assert not apply_noise(_wall(6.0), "kinect", 0).any()  # beyond 5 m
    assert not apply_noise(_wall(0.3), "kinect", 0).any()  # nearer than 0.4 m
    graze = np.full((240, 320), np.cos(np.radians(89.0)))
    assert not apply_noise(_wall(2.0), "kinect", 0, cos_incidence=graze).any()
    mid = np.full((240, 320), np.cos(np.radians(80.0)))  # halfway through the 72-88 deg ramp
    kept = (apply_noise(_wall(2.0), "kinect", 0, cos_incidence=mid) > 0).mean()
    assert 0.4 < kept < 0.6
    zero = _wall(2.0)
    zero[100:120] = 0
    assert not apply_noise(zero, "realsense", 0)[100:120].any()  # no measurement stays no measurement


def test_same_rng_same_noise():
    a = apply_noise(_wall(2.0), "kinect", np.random.default_rng(4))
    b = apply_noise(_wall(2.0), "kinect", np.random.default_rng(4))
    c = apply_noise(_wall(2.0), "kinect", np.random.default_rng(5))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
