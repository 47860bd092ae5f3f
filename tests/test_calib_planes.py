"""Plane proposals (calib/planes.py) and the floor check of the verification, against hand-built rooms.

A box room's planes in world coordinates (floor z = 0, walls x = +-2, y = +-2.5, ceiling z = 2.7) are moved into
cameras at known poses: the hypotheses must contain the true T_ij, the floor under the people must be found, and
a pose that lays the floor onto a wall (which the planes alone fit as well) must fail the verification."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spark_cli.calib import planes as PL
from spark_cli.calib import verify
from spark_cli.calib.priors import Cloud
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3

ROOM = [((0, 0, 1.0), 0.0), ((1.0, 0, 0), 2.0), ((-1.0, 0, 0), 2.0), ((0, 1.0, 0), 2.5), ((0, -1.0, 0), 2.5), ((0, 0, -1.0), 2.7)]


def _camera(rng, centre) -> np.ndarray:
    """T_world_cam looking roughly horizontal (OpenCV axes: y down), a random heading and 10-35 deg down."""
    yaw, pitch, roll = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(10, 35)), np.radians(rng.uniform(-5, 5))
    base = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float).T  # camera z -> world x, camera y -> world -z
    R = Rotation.from_euler("z", yaw).as_matrix() @ Rotation.from_euler("y", pitch).as_matrix() @ Rotation.from_euler("x", roll).as_matrix() @ base
    return se3.make(R, np.asarray(centre, float))


def _planes(T: np.ndarray, which) -> list[PL.Plane]:
    """The room planes `which` (indices into ROOM, inward normals n . x + d = 0 with d = offset) in camera T."""
    out = []
    for i in which:
        n, off = np.asarray(ROOM[i][0]), ROOM[i][1]
        # world plane n . x + off = 0 with the room inside (n . x + off > 0 there): in the camera, n_c = R^T n
        nc = T[:3, :3].T @ n
        dc = n @ T[:3, 3] + off
        out.append(PL.Plane(nc, float(dc), 0.2))
    return out


@pytest.mark.parametrize("seed", range(5))
def test_hypotheses_contain_the_true_pose_from_three_shared_planes(seed):
    """Two cameras that both see the floor and two walls (a corner): one hypothesis is T_ij exactly, no free slide."""
    rng = np.random.default_rng(seed)
    Ti, Tj = _camera(rng, rng.uniform([-1.5, -2, 1.0], [1.5, 2, 2.2])), _camera(rng, rng.uniform([-1.5, -2, 1.0], [1.5, 2, 2.2]))
    truth = se3.inverse(Ti) @ Tj
    hyps = PL.hypotheses(_planes(Ti, [0, 1, 3]), _planes(Tj, [0, 3, 1]), CalibConfig())
    errs = [se3.pose_error(h.T, truth) for h in hyps]
    best = int(np.argmin([e[0] + 100 * e[1] for e in errs]))
    assert errs[best][0] < 1e-4 and errs[best][1] < 1e-6, errs
    assert hyps[best].free is None


@pytest.mark.parametrize("seed", range(5))
def test_a_cabinet_front_parallel_to_a_wall_is_a_pairing_of_its_own(seed):
    """Camera i sees the floor, two walls and a cabinet front 32 cm before wall y = 2.5 (parallel to it, as large);
    camera j sees the floor and the same two walls. Matching each of j's planes to i's best-aligned one alone picks
    the wall or the cabinet by a fraction of a degree: every pairing is a hypothesis, so one of them is T_ij exactly
    and one puts j 32 cm off along the wall normal (the verification tells them apart)."""
    rng = np.random.default_rng(40 + seed)
    Ti, Tj = _camera(rng, rng.uniform([-1.5, -2, 1.0], [1.5, 1.5, 2.2])), _camera(rng, rng.uniform([-1.5, -2, 1.0], [1.5, 1.5, 2.2]))
    truth = se3.inverse(Ti) @ Tj
    Pi = _planes(Ti, [0, 1, 3])
    wall = Pi[2]
    Pi.append(PL.Plane(Ti[:3, :3].T @ Rotation.from_rotvec([0, 0, 0.003]).as_matrix() @ (Ti[:3, :3] @ wall.n), wall.d - 0.32, 0.2))
    hyps = PL.hypotheses(Pi, _planes(Tj, [0, 3, 1]), CalibConfig())
    errs = [se3.pose_error(h.T, truth) for h in hyps]
    assert min(e[1] for e in errs if e[0] < 0.5) < 1e-3, errs  # the wall to the wall (the cabinet 0.17 deg off aside)
    assert any(e[0] < 0.5 and abs(e[1] - 0.32) < 0.01 for e in errs), errs  # and the cabinet's pairing


@pytest.mark.parametrize("seed", range(5))
def test_two_shared_planes_leave_the_slide_that_people_fix(seed):
    """Floor and one wall shared: the rotation is exact, the translation exact across the free direction (the wall's
    horizontal), and `slide` sets the free coordinate from same-frame blob centroids (each camera's centroid off by up to
    10 cm: a person seen from two sides) to within 10 cm; with the floors given, no hypothesis lays
    the floor onto the wall."""
    rng = np.random.default_rng(10 + seed)
    Ti, Tj = _camera(rng, rng.uniform([-1.5, -2, 1.0], [1.5, 2, 2.2])), _camera(rng, rng.uniform([-1.5, -2, 1.0], [1.5, 2, 2.2]))
    truth = se3.inverse(Ti) @ Tj
    Pi, Pj = _planes(Ti, [0, 1]), _planes(Tj, [1, 0])
    cfg = CalibConfig()
    hyps = PL.hypotheses(Pi, Pj, cfg, Pi[0], Pj[1])
    assert hyps and all(abs((h.T[:3, :3] @ Pj[1].n) @ Pi[0].n - 1) < 1e-9 for h in hyps)  # floor onto floor only
    h = min(hyps, key=lambda h: se3.pose_error(h.T, truth)[0])
    assert se3.pose_error(h.T, truth)[0] < 1e-4 and h.free is not None
    e = h.free
    across = (h.T[:3, 3] - truth[:3, 3]) - ((h.T[:3, 3] - truth[:3, 3]) @ e) * e
    assert np.linalg.norm(across) < 1e-6
    bi, bj = [], []
    for f in range(6):  # one walker, world positions along a line, 0.9 m above the floor
        x = np.array([-1.0 + 0.3 * f, 0.5 * np.sin(f), 0.9])
        up = x + [0, 0, 0.5]
        for T, out in ((Ti, bi), (Tj, bj)):
            off = rng.normal(size=3)
            off *= rng.uniform(0, 0.1) / np.linalg.norm(off)
            c, u = se3.apply(se3.inverse(T), np.stack([x + off, up + off]))
            out.append([(c, u)])
    T = PL.slide(h, bi, bj, cfg)
    # a coarse start for the people ICP (its gate: 30 cm): the median of offsets each below 2 x 10 cm
    assert se3.pose_error(T, truth)[1] < 0.1, se3.pose_error(T, truth)


def test_extract_finds_a_corner_and_floor_finds_the_floor():
    """A noisy corner (floor and two walls, 1 cm noise) seen from a camera: three planes within 1 deg / 1 cm; the
    blobs of a person 0.9 m above the floor pick the floor, not a wall; without people there is no floor."""
    import open3d as o3d

    rng = np.random.default_rng(3)
    T = _camera(rng, [0.5, 0.5, 1.6])
    pts = []
    for span in (([-2, -2.5, 0], [2, 2.5, 0]), ([-2, -2.5, 0], [-2, 2.5, 2.7]), ([-2, -2.5, 0], [2, -2.5, 2.7])):  # ROOM 0, 1, 3
        p = rng.uniform(*span, size=(4000, 3))
        pts.append(p)
    P = se3.apply(se3.inverse(T), np.concatenate(pts)) + rng.normal(scale=0.01, size=(12000, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    found = PL.extract(Cloud(pc, P, 0.08), CalibConfig())
    truth = _planes(T, [0, 1, 3])
    for t in truth:
        m = max(found, key=lambda p: p.n @ t.n)
        assert np.degrees(np.arccos(min(1.0, m.n @ t.n))) < 1.0 and abs(m.d - t.d) < 0.01
    up_cam = T[:3, :3].T @ [0, 0, 1.0]
    blobs = [[(c, c + 0.5 * (up_cam + rng.normal(scale=0.3, size=3)))] for c in se3.apply(se3.inverse(T), rng.uniform([-1, -1, 0.8], [1, 1, 1.0], (5, 3)))]
    fl = PL.floor(found, blobs, CalibConfig())
    assert fl is not None and np.degrees(np.arccos(min(1.0, fl.n @ truth[0].n))) < 1.0
    assert PL.floor(found, [[] for _ in range(5)], CalibConfig()) is None


def test_plane_fits_are_reproducible_whatever_the_thread_setting():
    """planes.segment: the same cloud gives the same planes bit for bit, whatever Open3D's thread count was and
    whatever other Open3D random draws came before, and the caller's thread count is restored (the RANSAC runs on
    one thread, seeded: with several, plain-people seed 0's planes differed run to run by 0.3 deg)."""
    import open3d as o3d

    rng = np.random.default_rng(5)
    P = np.concatenate([rng.uniform([-2, -2, 0], [2, 2, 0], (6000, 3)), rng.uniform([-2, -2, 0], [-2, 2, 2.5], (6000, 3)),
                        rng.uniform(-2, 2, (2000, 3))]) + rng.normal(scale=0.01, size=(14000, 3))
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    before = o3d.utility.get_max_threads()
    runs = []
    for threads in (1, 2, before):
        o3d.utility.set_max_threads(threads)
        o3d.utility.random.seed(123 + threads)  # other draws from the shared generator before the fit
        runs.append([(p.n.tobytes(), p.d, p.share) for p in PL.extract(Cloud(pc, P, 0.05), CalibConfig())])
        assert o3d.utility.get_max_threads() == threads
    o3d.utility.set_max_threads(before)
    assert len(runs[0]) == 2 and runs[0] == runs[1] == runs[2]


def test_verification_rejects_a_pose_that_lays_the_floor_onto_a_wall():
    """verify._floor_error: the true pose keeps both cameras' floors together; the same pose turned 90 deg about a
    horizontal axis (a box room's planes still line up) is reported with the floor reason."""
    rng = np.random.default_rng(7)
    Ti, Tj = _camera(rng, [-1, 0, 1.5]), _camera(rng, [1, 0.5, 1.8])
    cfg = CalibConfig()
    fi, fj = _planes(Ti, [0])[0], _planes(Tj, [0])[0]
    V = verify.Views(*([None] * 6), floor={0: (fi.n, fi.d), 1: (fj.n, fj.d)})
    T = np.stack([Ti, Tj])
    assert verify._floor_error(V, T, 1, [0], cfg)[0] == ""
    turned = T.copy()
    turned[1] = se3.make(Rotation.from_euler("x", 90, degrees=True).as_matrix(), np.zeros(3)) @ Tj
    why, deg = verify._floor_error(V, turned, 1, [0], cfg)
    assert "floor" in why and "90.0 deg" in why and abs(deg - 90) < 1e-6, why
    lifted = T.copy()
    lifted[1][:3, 3] += [0, 0, 0.2]  # 20 cm up: the floor 20 cm off
    assert "20 cm" in verify._floor_error(V, lifted, 1, [0], cfg)[0]


@pytest.mark.parametrize("seed", range(3))
def test_snap_lays_a_tilted_pose_onto_the_partners_floor(seed):
    """A pose 4 deg tilted and 10 cm too high: after planes.snap both floors coincide (normal and height exactly);
    the true pose is left as it is."""
    rng = np.random.default_rng(20 + seed)
    Ti, Tj = _camera(rng, [-1, 0, 1.5]), _camera(rng, [1, 0.5, 1.8])
    fi, fj = _planes(Ti, [0])[0], _planes(Tj, [0])[0]
    assert se3.pose_error(PL.snap(Tj, fj, Ti, fi), Tj)[1] < 1e-9
    bad = se3.make(Rotation.from_rotvec(np.radians(4) * np.r_[rng.normal(size=2), 0] / 1.5).as_matrix(), [0, 0, 0.1]) @ Tj
    Y = PL.snap(bad, fj, Ti, fi)
    n_world = Y[:3, :3] @ fj.n
    assert np.linalg.norm(n_world - [0, 0, 1.0]) < 1e-9
    height = fj.d - n_world @ Y[:3, 3]  # k's floor in the world: n . x + height = 0, the world floor is z = 0
    assert abs(height) < 1e-9


def test_plain_walls_and_a_walker_from_nothing_small_rigs(tmp_path):
    """Four small random rigs (4 cameras on an arc, 320x240, plain walls, 1-2 walkers, no rig poses): every camera
    placed is within 0.2 deg / 1 cm, every other one is reported with its reason, and at least 2 of the 4 rigs are
    placed whole (measured: 2, within 0.084 deg / 5.2 mm; 3 with people_opposed_deg 120, which left seed 22 of the
    sweep's facing rooms 4.8 deg off, flagged only uncertain; the code before the plane proposals and the floor: 2)."""
    from spark_cli.calib.runner import calibrate
    from spark_cli.config import SynthConfig
    from spark_cli.rig.format import load_rig, save_rig
    from spark_cli.rig.groundtruth import GroundTruth
    from spark_cli.rig.reader import RigReader
    from spark_cli.synth import generate

    whole = 0
    for seed in range(4):
        out = tmp_path / f"rig{seed}"
        generate(out, SynthConfig(scene="random", cams=4, frames=10, fps=10, width=320, height=240, seed=seed, random_cams=4, random_texture="plain",
                                  random_people="walking", random_layout="arc", random_symmetric="no"), progress=False)
        spec = load_rig(out)
        for c in spec.cameras:
            c.T_world_cam = None
        save_rig(spec, out)
        ex = calibrate(RigReader(out), CalibConfig(), progress=False)
        gt = GroundTruth(out).poses(ex.cam_ids)[0]
        r, d = se3.pose_error(se3.relative_to(ex.poses, 0), se3.relative_to(gt, 0))
        assert (r < 0.2).all() and (d < 0.01).all(), (seed, ex.cam_ids, r, d)
        assert sorted(ex.cam_ids + list(ex.report["failed"])) == [f"cam{i:02d}" for i in range(4)]
        assert all(why for why in ex.report["failed"].values())
        whole += not ex.report["failed"]
    assert whole >= 2, whole
