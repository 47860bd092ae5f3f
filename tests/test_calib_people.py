"""Moving people as texture-free correspondences (calib/people.py) and what they decide in calib/place.py.

Numbers against hand-built tracks and the exact gt poses of a small plain room with walkers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spark_cli.calib import people, verify
from spark_cli.calib.place import Placer
from spark_cli.config import CalibConfig, SynthConfig
from spark_cli.geometry import se3
from spark_cli.rig.groundtruth import GroundTruth
from spark_cli.rig.reader import RigReader
from spark_cli.synth import generate


def _walk(T_pk: np.ndarray, rng: np.random.Generator, frames: int = 8):
    """Blobs of two people walking straight lines, seen by p and (through T_pk) by k: each camera's centroid is
    off by 10 cm (a person seen from two sides) and k sees one extra clutter blob per frame."""
    bp, bk = [], []
    A = [np.array([-1.0, 0.3, 3.0]), np.array([0.8, 0.2, 4.0])]
    V = [np.array([0.25, 0.0, 0.05]), np.array([-0.1, 0.0, -0.2])]
    Tkp = se3.inverse(T_pk)
    for f in range(frames):
        fp, fk = [], []
        for a, v in zip(A, V):
            c = a + f * v
            up = c + np.array([0.0, -people._UP, 0.0])  # camera -y: the person's top
            fp.append((c, up))
            off = rng.normal(size=3)
            off *= 0.1 / np.linalg.norm(off)
            ck, uk = se3.apply(Tkp, (c + off)[None])[0], se3.apply(Tkp, (up + off)[None])[0]
            fk.append((ck, uk))
        fk.append((rng.uniform(-2, 2, 3) + [0, 0, 4], rng.uniform(-2, 2, 3) + [0, 0, 4]))
        bp.append(fp)
        bk.append(fk)
    return bk, bp


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_track_hypotheses_recover_the_pose_from_two_walkers(seed):
    """RANSAC over same-frame blob pairs (all assignments tried, clutter included): the best hypothesis is the true
    T_pk to within what 10 cm centroid offsets allow (measured 2.3 deg / 12 cm at 3-4 m: a coarse start for the ICP)."""
    rng = np.random.default_rng(seed)
    T_pk = se3.make(Rotation.from_rotvec(rng.normal(size=3) * 0.8).as_matrix(), rng.uniform(-2, 2, 3))
    bk, bp = _walk(T_pk, rng)
    hyps = people.track_hypotheses(bk, bp, CalibConfig())
    assert hyps, "no hypothesis"
    r, t = se3.pose_error(hyps[0], T_pk)
    assert r < 5.0 and t < 0.2, (float(r), float(t))


@pytest.fixture(scope="module")
def facing(tmp_path_factory):
    """A bare plain box (symmetric draw), two cameras on each of two facing walls, people walking, 320x240."""
    out = tmp_path_factory.mktemp("people") / "rig"
    generate(out, SynthConfig(scene="random", cams=4, frames=10, fps=10, width=320, height=240, seed=5, random_cams=4,
                              random_texture="plain", random_people="walking", random_layout="facing", random_symmetric="yes",
                              random_shape="box"), progress=False)
    r = RigReader(out, color=False)
    frames = [r[p] for p in range(0, 10, 2)]
    G = GroundTruth(out).poses(r.rig.ids)[0]
    return Placer([f.depth for f in frames], frames[0].K, CalibConfig()), se3.inverse(G[0])[None] @ G


def test_people_reject_a_pose_slid_along_the_walls(facing):
    """Each camera slid 40 cm along its optical axis (towards the facing wall): the moving people it sees land in
    space its partners saw empty in the same frame (45-78 % measured) -- the truth puts 3-7 % there -- so the slid
    pose fails the verification; offered as a rig.yaml pose it is never accepted where it was put."""
    placer, G = facing
    cfg = placer.cfg
    for k in (1, 2, 3):
        ps = [j for j in range(4) if j != k]
        slid = G[k].copy()
        slid[:3, 3] += 0.4 * G[k][:3, 2]
        W = G.copy()
        truth = verify.score(placer.views, W, k, ps, cfg)
        W[k] = slid
        bad = verify.score(placer.views, W, k, ps, cfg)
        assert truth.dyn_landed >= cfg.verify_min_dyn_points and truth.dyn_front < cfg.verify_max_dyn_front, (k, truth)
        assert bad.dyn_front > cfg.verify_max_dyn_front and not bad.passed, (k, bad)
        d = placer.decide(k, G, ps, [verify.Candidate(slid, "rig")], [], False)
        if d.accepted:  # corrected by the ICP polish, or not at all
            r, t = se3.pose_error(d.T, G[k])
            assert r < 0.5 and t < 0.02, (k, float(r), float(t))


def test_pin_test_reports_what_the_walls_do_not_fix(facing):
    """The pin test (place.Placer.pinned): refined from 30 cm around the true pose, the cameras of a bare box seen
    face-on end 2-14 cm apart (measured 2.2, 12.4, 14.2 cm): more than pin_tol for at least one, so a depth-only or
    people placement there is reported "not pinned down" instead of trusted to centimetres."""
    placer, G = facing
    spreads = [placer.pinned(k, G[k], G, [j for j in range(4) if j != k]) for k in (1, 2, 3)]
    assert max(spreads) > placer.cfg.pin_tol, spreads
