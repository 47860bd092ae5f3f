"""Each metric on a constructed case whose answer is derived by hand (see docs/metrics.md)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spark_cli.geometry import se3
from spark_cli.metrics.extrinsics import extrinsic_errors
from spark_cli.metrics.geom import CameraObservations, camera_points, geometric_consistency
from spark_cli.metrics.surface import FrameSurface, _scene, sample_surface, surface_metrics, visible
from spark_cli.metrics.temporal import temporal_stability


def plane_grid(z: float, spacing: float = 0.002, half: float = 0.1) -> np.ndarray:
    g = np.arange(-half, half + 1e-12, spacing)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


# ---------------------------------------------------------------- E_geom (Eq. 17)


def test_egeom_two_views_of_a_plane_offset_by_3mm():
    # Camera A sees z=0, camera B sees z=3 mm; every output point has one observation in each,
    # 1.5 mm either side of their mean: E_geom = (1.5 mm)^2 = 2.25 mm^2, RMS 1.5 mm.
    a, b = plane_grid(0.0), plane_grid(0.003)
    r = geometric_consistency(np.concatenate([a, b]), CameraObservations([a, b]), radius=0.01, max_points=0)
    assert r.counted == r.queried == 2 * len(a)
    assert r.mm2 == pytest.approx(2.25, abs=1e-9)
    assert r.rms_mm == pytest.approx(1.5, abs=1e-9)


def test_egeom_three_views_and_single_observations_ignored():
    # Observations at 0, 0, 3 mm: mean 1 mm, squared deviations 1, 1, 4 mm^2 -> 2 mm^2.
    a, b = plane_grid(0.0), plane_grid(0.003)
    far = plane_grid(0.5)  # seen by one camera only: no second observation, does not count
    obs = CameraObservations([a, a.copy(), np.concatenate([b, far])])
    r = geometric_consistency(np.concatenate([a, far]), obs, radius=0.01, max_points=0)
    assert r.counted == len(a) and r.queried == len(a) + len(far)
    assert r.mm2 == pytest.approx(2.0, abs=1e-9)


def test_egeom_beyond_radius_is_not_an_observation():
    a, b = plane_grid(0.0), plane_grid(0.02)  # 2 cm apart, radius 1 cm: never two observations
    r = geometric_consistency(a, CameraObservations([a, b]), radius=0.01, max_points=0)
    assert r.counted == 0 and np.isnan(r.mse_m2)


def test_camera_points_backprojects_with_the_pose():
    K = np.array([[[100.0, 0, 2.0], [0, 100.0, 1.5], [0, 0, 1]]])
    depth = np.full((3, 4), 2.0, dtype=np.float32)
    depth[0, 0] = 0.0  # no measurement: dropped
    T = se3.make(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    pts = camera_points([depth], K, T[None])[0]
    assert pts.shape == (11, 3)
    # pixel (u=3, v=2) -> camera ((3-2)/100*2, (2-1.5)/100*2, 2) = (0.02, 0.01, 2); rotated by 90 deg about z
    assert np.allclose(pts[-1], [1.0 - 0.01, 2.0 + 0.02, 5.0])


# ---------------------------------------------------------------- E_temp (Eq. 18)


def test_etemp_known_shift_exact():
    # Every static point moves by (1, 2, 2) mm: ||d||^2 = 1 + 4 + 4 = 9 mm^2.
    p = plane_grid(0.0, spacing=0.02)
    r = temporal_stability(p, p + [0.001, 0.002, 0.002], radius=0.01, max_points=0)
    assert r.matched == len(p) and r.mm2 == pytest.approx(9.0, abs=1e-9)


def test_etemp_jitter_is_six_sigma_squared():
    # The same static points, each frame with independent N(0, sigma^2) noise per axis. The difference of two
    # frames has variance 2 sigma^2 per axis, summed over 3 axes: E_temp = 6 sigma^2 = 6 mm^2 for sigma = 1 mm.
    # Points are 5 cm apart, so the nearest neighbour (radius 1 cm > 7 sd of the difference) is the true partner.
    rng = np.random.default_rng(1)
    g = np.arange(20) * 0.05
    base = np.stack(np.meshgrid(g, g, g[:10]), axis=-1).reshape(-1, 3)
    sigma = 0.001
    a, b = base + rng.normal(0, sigma, base.shape), base + rng.normal(0, sigma, base.shape)
    r = temporal_stability(a, b, radius=0.01, max_points=0)
    assert r.matched == len(base)
    # sd of the estimate: sqrt(6)*2 sigma^2/sqrt(4000) = 0.08 sigma^2; allow 5 sd
    assert r.mm2 == pytest.approx(6.0, abs=0.4)


def test_etemp_excludes_dynamic_points_and_movers():
    p = plane_grid(0.0, spacing=0.02)
    q = p.copy()
    q[:, 2] += 0.001  # static jitter-free offset: 1 mm^2
    mover = p[:, 0] > 0.05
    q[mover, 2] += 0.5  # a moving object: no partner within the radius (the no-gt motion threshold)
    r = temporal_stability(p, q, radius=0.01, max_points=0)
    assert r.matched == (~mover).sum() and r.mm2 == pytest.approx(1.0, abs=1e-9)
    # gt filter: points declared dynamic are not examined at all
    r2 = temporal_stability(p, q, radius=0.01, max_points=0, is_static=lambda x: x[:, 0] <= 0.0)
    assert r2.static == (p[:, 0] <= 0.0).sum() and r2.matched == r2.static and r2.mm2 == pytest.approx(1.0, abs=1e-9)


# ---------------------------------------------------------------- extrinsics (Tables I/II)


def ring_rig(n: int = 4) -> np.ndarray:
    eyes = [[2 * np.cos(a), 2 * np.sin(a), 1.0] for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    return np.stack([se3.look_at(e, [0, 0, 0.5]) for e in eyes])


def test_extrinsic_errors_exact_and_gauge_free():
    gt = ring_rig()
    est = gt.copy()
    est[2, :3, :3] = Rotation.from_rotvec([0, np.radians(2.0), 0]).as_matrix() @ gt[2, :3, :3]  # 2 deg about its centre
    est[3, :3, 3] += [0.003, 0.0, 0.004]  # 5 mm
    G = se3.make(Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix(), [0.5, -1.0, 2.0])
    est = G[None] @ est  # another world frame: must not matter
    ids = ["cam00", "cam01", "cam02", "cam03"]
    r = extrinsic_errors(est[None].repeat(3, 0), gt[None].repeat(3, 0), ids, ref=0)
    pc = r["per_camera"]
    assert pc["cam01"]["rot_deg"]["max"] == pytest.approx(0.0, abs=1e-5) and pc["cam01"]["trans_mm"]["max"] == pytest.approx(0.0, abs=1e-5)
    assert pc["cam02"]["rot_deg"]["mean"] == pytest.approx(2.0, abs=1e-5) and pc["cam02"]["trans_mm"]["max"] == pytest.approx(0.0, abs=1e-5)
    assert pc["cam03"]["rot_deg"]["max"] == pytest.approx(0.0, abs=1e-5) and pc["cam03"]["trans_mm"]["mean"] == pytest.approx(5.0, abs=1e-5)
    assert r["rot_deg"]["max"] == pytest.approx(2.0, abs=1e-5) and r["rot_deg"]["mean"] == pytest.approx(2.0 / 3, abs=1e-5)
    assert r["trans_mm"]["median"] == pytest.approx(0.0, abs=1e-5) and r["trans_mm"]["mean"] == pytest.approx(5.0 / 3, abs=1e-5)
    assert r["stability_deg"]["max"] == pytest.approx(0.0, abs=1e-5)


def test_extrinsic_stability_frame_to_frame():
    # cam01's estimate alternates between two poses 0.5 deg and 2 mm apart, the others stay put:
    # per-step change over the 3 non-reference cameras averages 0.5/3 deg and 2/3 mm.
    base = ring_rig()
    alt = base.copy()
    alt[1, :3, :3] = Rotation.from_rotvec([np.radians(0.5), 0, 0]).as_matrix() @ base[1, :3, :3]
    alt[1, :3, 3] += [0.0, 0.002, 0.0]
    series = np.stack([base, alt, base, alt, base])
    r = extrinsic_errors(series, None, ["a", "b", "c", "d"], ref=0)
    assert "rot_deg" not in r  # no gt: stability only
    assert r["stability_deg"]["mean"] == pytest.approx(0.5 / 3, abs=1e-5) and r["stability_deg"]["max"] == pytest.approx(0.5, abs=1e-5)
    assert r["stability_mm"]["mean"] == pytest.approx(2.0 / 3, abs=1e-5)


# ---------------------------------------------------------------- surface accuracy / completeness / outliers


def square(z: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    V = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return V, np.array([[0, 1, 2], [0, 2, 3]])


def down_camera():
    # Camera 1 m above the floor looking straight down; 100x100 px, f = 100 px: it sees the 1 m x 1 m footprint.
    K = np.array([[[100.0, 0, 50.0], [0, 100.0, 50.0], [0, 0, 1]]])
    T = se3.look_at([0, 0, 1.0], [0, 0, 0], up=(0, 1, 0))
    return K, T[None]


def test_visibility_in_image_occlusion_and_sensor_holes():
    floor, occluder = square(0.0, 1.0), square(0.5, 0.1)
    scene = _scene([floor, occluder])
    K, T = down_camera()
    depth = np.ones((100, 100), dtype=np.float32)
    pts = np.array(
        [
            [0.3, 0.3, 0.0],  # in view, unoccluded
            [0.05, 0.05, 0.0],  # under the occluder (its shadow on the floor spans +-0.2 m)
            [0.05, 0.05, 0.5],  # the occluder's top: visible
            [0.8, 0.0, 0.0],  # outside the image
            [-0.3, -0.3, 0.0],  # in view, but the sensor returned no depth there
        ]
    )
    u, v = (K[0, :2, :2] @ se3.apply(se3.inverse(T[0]), pts[4:5])[0, :2] / 1.0 + K[0, :2, 2]).astype(int)
    depth[v, u] = 0.0
    assert visible(pts, scene, K, T, [depth], tol=0.02).tolist() == [True, False, True, False, False]


def test_surface_accuracy_outliers_completeness():
    floor = square(0.0, 1.0)
    K, T = down_camera()
    scene = _scene([floor])
    rng = np.random.default_rng(0)
    samples = sample_surface(*floor, 40000, rng)
    vis = samples[visible(samples, scene, K, T, [np.ones((100, 100), np.float32)], 0.02)]
    # the camera sees a quarter of the 2 m x 2 m floor
    assert len(vis) / len(samples) == pytest.approx(0.25, abs=0.01)
    fs = FrameSurface(scene, None, vis)
    good = plane_grid(0.005, spacing=0.005, half=0.5)
    good = good[good[:, 0] < 0.0]  # covers the half x < 0 of the footprint, 5 mm above the floor
    bad = good[:100] + [0, 0, 0.1]  # 10 cm off
    m = surface_metrics(np.concatenate([good, bad]), fs, outlier_dist=0.02, completeness_dist=0.01)
    assert m["acc_median_mm"] == pytest.approx(5.0, abs=1e-3)
    assert m["outlier_rate"] == pytest.approx(100 / (len(good) + 100), abs=1e-9)
    # covered: x < 0 plus the band within sqrt(1cm^2 - 5mm^2) = 8.7 mm beyond it -> 0.5087 of the footprint
    assert m["completeness"] == pytest.approx(0.5087, abs=0.012)
