"""Depth estimate D^r and measurement confidence (Eq. 10, 13): readings the sensor model explains are kept and
averaged however far, mixed and flying pixels fall below tau, both sides of a clean depth edge stay."""

import numpy as np
import torch

from spark_cli.config import FuseConfig
from spark_cli.fusion.confidence import estimate, measurement_confidence, sigma_z
from spark_cli.synth.noise import apply_noise, kinect_sigma_z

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


def run(depth: np.ndarray):
    """(D^r, C, slope, standard error, window radius) of one depth map, numpy."""
    return [x[0].numpy() for x in estimate(torch.from_numpy(np.ascontiguousarray(depth, np.float32))[None], K, CFG)]


def conf(depth: np.ndarray) -> np.ndarray:
    C, _ = measurement_confidence(torch.from_numpy(depth)[None], K, CFG)
    return C[0].numpy()


def test_flat_noise_free_is_one_and_range_is_unit():
    C = conf(np.full((H, W), 2.0, np.float32))
    assert np.allclose(C[1:-1, 1:-1], 1.0)
    assert (C > CFG.tau).all()  # the image border too: it is not a hole (its own raw reading, sigma_z(2 m) = 6 mm)
    C = conf(apply_noise(slanted_plane(45, 2.0), "kinect", 0, flying=0.0))
    assert C.min() >= 0.0 and C.max() <= 1.0


def test_far_wall_kept_and_averaged_mixed_pixels_at_its_step_removed():
    """A wall at 4 m (Kinect v1: sigma_z = 2.6 cm) behind a box at 2.5 m, every edge pixel a mixed reading: >= 90 % of
    the wall's pixels are kept, its estimate has the noise of a window (sigma_z / 5 or less, and the standard error
    says so), and every mixed pixel (> 5 sigma from both surfaces) is gated."""
    d = np.full((H, W), 4.0, np.float32)
    d[30:90, 40:100] = 2.5
    dn = apply_noise(d, "kinect", 5, flying=1.0)
    Dr, C, _, se, rad = run(dn)
    wall = (d == 4.0) & (dn > 0)
    mixed = (np.abs(dn - 4.0) > 5 * kinect_sigma_z(4.0)) & (np.abs(dn - 2.5) > 5 * kinect_sigma_z(2.5)) & (dn > 0)
    assert mixed.sum() > 20
    assert (C[wall] > CFG.tau).mean() >= 0.9, (C[wall] > CFG.tau).mean()
    assert (C[mixed] <= CFG.tau).all()
    inner = wall & (rad == CFG.filter_radius)
    err = Dr[inner] - 4.0
    assert inner.sum() > 0.5 * wall.sum() and err.std() < kinect_sigma_z(4.0) / 5, err.std()
    assert 0.7 < np.median(se[inner]) / err.std() < 1.3, (np.median(se[inner]), err.std())
    # The box's front (near side of the step) is kept to its edge.
    box = d == 2.5
    assert (C[box] > CFG.tau).mean() > 0.9


def test_depth_step_keeps_both_sides_and_drops_mixed_pixels():
    """A 1.5 m / 2.5 m step: noise-free, both edge columns are kept with their exact depths (no mixed pixel there); with
    Kinect noise and flying pixels, the flying ones are gated and > 99 % of the flat pixels 4+ px away are kept."""
    d = np.full((H, W), 1.5, np.float32)
    d[:, W // 2 :] = 2.5
    Dr, C, *_ = run(d)
    assert (C > CFG.tau).all() and np.abs(Dr - d).max() < 1e-5
    dn = apply_noise(d, "kinect", 1, flying=0.3)
    C = conf(dn)
    inner = slice(2, H - 2)
    flying = (np.abs(dn - 1.5) > 0.05) & (np.abs(dn - 2.5) > 0.05) & (dn > 0)
    assert flying.sum() > 10 and (C[flying] <= CFG.tau).all()
    assert (C[inner, : W // 2 - 4] > CFG.tau).mean() > 0.99
    assert (C[inner, W // 2 + 4 :] > CFG.tau).mean() > 0.99


def test_flying_pixels_between_surfaces_below_tau():
    d = np.full((H, W), 1.0, np.float32)
    d[:, W // 2 + 1 :] = 2.0
    d[:, W // 2] = 1.5  # a column of flying pixels halfway between foreground and background
    C = conf(d)
    assert (C[2:-2, W // 2] < CFG.tau).all()


def test_thin_rod_kept():
    """A rod 2 px wide at 1.5 m in front of a wall at 3 m (no 3x3 window lies on it): kept, at its depth."""
    d = np.full((H, W), 3.0, np.float32)
    d[:, 80:82] = 1.5
    dn = apply_noise(d, "kinect", 6, flying=0.0)
    Dr, C, *_ = run(dn)
    rod = (d == 1.5) & (dn > 0) & (np.abs(dn - 1.5) < 0.05)
    assert (C[rod] > CFG.tau).mean() > 0.9 and np.abs(Dr[rod] - 1.5).max() < 0.05


def test_slanted_60_degree_plane_stays_above_tau():
    d = slanted_plane(60, 2.0)
    _, C, slope, _, _ = run(d)
    c = W // 2
    assert abs(float(slope[H // 2, c]) * F / 2.0 - np.tan(np.radians(60))) < 0.05  # G = slope f / z = tan(slant)
    inner = (d > 0) & (np.roll(d, 1, 1) > 0) & (np.roll(d, -1, 1) > 0)
    inner[:2], inner[-2:], inner[:, :2], inner[:, -2:] = False, False, False, False
    assert inner.sum() > 0.3 * H * W
    assert (C[inner & (d <= 3.0)] > CFG.tau).all()
    # With Kinect noise (quantized disparity; sigma_z = 6 mm at 2 m) nearly every valid pixel passes near 2 m.
    dn = apply_noise(d, "kinect", 2, flying=0.0)
    C = conf(dn)
    ok = inner & (dn > 0) & (np.abs(d - 2.0) < 0.4)
    assert ok.sum() > 0.1 * H * W
    assert (C[ok] > CFG.tau).mean() > 0.95


def test_holes_cost_only_themselves_isolated_readings_are_dropped():
    """Kinect drops readings at random at grazing incidence: a missing reading in a surface does not take its
    neighbours with it; a reading with no valid neighbour (a speckle) is dropped."""
    d = np.full((H, W), 2.0, np.float32)
    d[60, 80] = 0.0
    C = conf(d)
    assert C[60, 80] == 0.0
    assert (C[59:62, 79:82][d[59:62, 79:82] > 0] > CFG.tau).all()
    rng = np.random.default_rng(0)
    holes = apply_noise(np.full((H, W), 2.0, np.float32), "kinect", 7, flying=0.0) * (rng.random((H, W)) > 0.4)
    C = conf(holes.astype(np.float32))
    assert (C[holes > 0] > CFG.tau).mean() > 0.9  # 40 % of the readings missing
    speck = np.zeros((H, W), np.float32)
    speck[60, 80] = 2.0
    assert conf(speck)[60, 80] == 0.0


def test_model_the_sensor_does_not_follow_falls_back_to_absolute_scatter():
    """Noise 3x what the model says (another sensor): no window is explained, and the readings are judged by their
    absolute local scatter as before (kept near, gated far) instead of being averaged as if the model held."""
    rng = np.random.default_rng(1)
    for z, kept in ((1.5, True), (3.5, False)):
        d = (z + rng.normal(0, 3 * kinect_sigma_z(z), (H, W))).astype(np.float32)
        _, C, _, _, rad = run(d)
        assert (rad == 0).mean() > 0.9
        assert ((C > CFG.tau).mean() > 0.9) == kept, (z, (C > CFG.tau).mean())


def test_sensor_noise_model_grows_quadratically():
    z = torch.tensor([0.4, 1.0, 2.0, 4.0])
    s = sigma_z(z, CFG).numpy()
    assert np.allclose(s, 0.0012 + 0.0019 * (z.numpy() - 0.4) ** 2)
    assert np.all(np.diff(s) > 0)


def test_supported_on_candidates_matches_dense():
    """Eager supported() on gathered candidate pixels gives exactly the dense answer there (seeds 0-3: noisy
    depth with holes and steps)."""
    from spark_cli.fusion.confidence import supported

    for seed in range(4):
        rng = np.random.default_rng(seed)
        d = rng.uniform(1.0, 3.0, (2, 42, 50)).astype(np.float32)
        d[rng.random(d.shape) < 0.2] = 0.0
        d[:, :, 25:] += 0.5  # a step
        P1 = torch.from_numpy(d)
        tol = torch.full((2, 40, 48), 0.3)
        only = torch.from_numpy(rng.random((2, 40, 48)) < 0.4)
        dense = supported(P1, tol)
        sparse = supported(P1, tol, only)
        assert sparse[0].sum() > 0 and not sparse[0][~only].any()
        for a, b in zip(dense, sparse):
            assert torch.equal(a[only], b[only])
