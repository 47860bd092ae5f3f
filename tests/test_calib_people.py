"""Moving people as texture-free correspondences (calib/people.py) and what they decide in calib/place.py.

Numbers against hand-built tracks and the exact gt poses of a small plain room with walkers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from spark_cli.calib import people, verify
from spark_cli.calib import planes as PL
from spark_cli.calib.place import Placer, static_depth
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
    """The pin test (place.Placer.pinned): refined from 30 cm around the true pose by the static depth alone, the
    cameras of a bare box seen face-on end apart by more than pin_tol for at least one (measured 0.2, 4.2, 35 cm),
    so a depth-only placement there is reported "not pinned down"; with the people seen in the same frames (these
    pairs are not opposed) the ICP ends at one pose from every start, within 3 cm of the truth (measured 0.3-2.2 cm:
    the people pin a slide to centimetres, not millimetres; the joint refinement follows)."""
    placer, G = facing
    cfg = placer.cfg
    static = [placer.pinned(k, G[k], G, [j for j in range(4) if j != k], use_people=False) for k in (1, 2, 3)]
    assert max(static) > cfg.pin_tol, static
    for k in (1, 2, 3):
        ps = [j for j in range(4) if j != k]
        assert placer.pinned(k, G[k], G, ps) <= cfg.pin_tol
        assert se3.pose_error(placer.tracks.track_icp(k, G[k], G, ps), G[k])[1] < 0.03


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_static_depth_keeps_the_room_not_a_slow_walker(seed):
    """place.static_depth over a short take: a noisy wall at 3 m (Kinect sigma ~1.4 cm) and a 'person' 1 m nearer
    that drifts 2 px a frame, so it covers its middle columns in most frames (a per-pixel median keeps it there).
    The wall comes out within noise wherever it was seen in >= a third of the frames, the person nowhere (but
    where the wall was never read: as static as furniture), and pixels uncovered too rarely are left without depth."""
    rng = np.random.default_rng(seed)
    F, H, W = 8, 20, 60
    D = 3.0 + rng.normal(0, 0.014, (F, H, W))
    D[rng.random((F, H, W)) < 0.05] = 0.0  # dropouts
    for f in range(F):
        D[f, 5:15, 20 + 2 * f : 36 + 2 * f] = 2.0 + rng.normal(0, 0.006, (10, 16))
    bg = static_depth(D)
    covered = np.zeros((F, H, W), bool)
    for f in range(F):
        covered[f, 5:15, 20 + 2 * f : 36 + 2 * f] = True
    seen = ((~covered) & (D > 0)).sum(0)
    assert np.all(bg[seen * 3 >= F] > 2.9) and np.all(np.abs(bg[seen * 3 >= F] - 3.0) < 0.06)
    hidden = seen == 0  # the wall never read there: the walker is all that pixel saw, as static as furniture
    assert hidden.sum() >= 20 and np.all((bg[hidden] == 0) | (np.abs(bg[hidden] - 2.0) < 0.03))
    assert not np.any((bg > 0) & (bg < 2.5) & ~hidden), "a walker pixel kept as room"
    assert np.all(bg[(seen * 3 < F) & ~hidden] == 0)
    assert np.median(np.abs(np.median(D, 0)[5:15, 36:38] - 2.0)) < 0.05  # what a plain median would have kept


def test_slide_search_puts_a_plane_fit_where_the_people_fit(facing):
    """A plane fit's free coordinate 40 cm off along the partner's image x (a slide a wall and the floor leave free):
    the search along it (place.Placer._slide over verify.dyn_line) ends within 5 cm of the truth (measured 1-4 cm:
    the least-violation stretch is not centred on the truth to the centimetre) where the people bound it tightly
    from both sides (3 of the 4 pairs), and leaves it at the blob estimate where they bound it loosely (the fourth: violations
    1-3 % over 50 cm); dyn_line's counts are
    _dyn_pair's, both ways, at every step."""
    placer, G = facing
    cfg = placer.cfg
    done = 0
    for p, k in ((0, 1), (1, 0), (2, 3), (0, 2)):
        truth = se3.inverse(G[p]) @ G[k]
        e = np.array([1.0, 0.0, 0.0])
        off = truth.copy()
        off[:3, 3] += 0.4 * e
        steps = np.array([-0.4, -0.1, 0.0, 0.25])
        n = verify.dyn_line(placer.views, k, p, off, e, steps, cfg)
        for s, (landed, front) in zip(steps, n):
            X = off.copy()
            X[:3, 3] += s * e
            a = verify._dyn_pair(placer.views, k, p, torch.as_tensor(X, dtype=torch.float32), cfg)
            b = verify._dyn_pair(placer.views, p, k, torch.as_tensor(se3.inverse(X), dtype=torch.float32), cfg)
            assert abs(landed - a[0] - b[0]) <= 2 and abs(front - a[1] - b[1]) <= 2, (s, landed, front, a, b)
        if n[0, 0] < cfg.verify_min_dyn_points:
            continue
        h = PL.Hypothesis(off, e, 1.0)
        Y = placer._slide(p, k, h)
        if np.array_equal(Y, PL.slide(h, placer.tracks.blobs(p), placer.tracks.blobs(k), cfg)):
            # the people bound it from one side only or loosely: left at the blob estimate
            continue
        assert np.linalg.norm(Y[:3, 3] - truth[:3, 3]) < 0.05, (p, k, Y[:3, 3] - truth[:3, 3])
        done += 1
    assert done >= 3


def test_people_coincide_at_the_truth_not_under_a_turn_or_a_slide(facing):
    """Score.dyn_agree, the moving points landing on a partner's moving points of the same frame at their depth: at
    the truth at least verify_min_dyn_points for every camera, at least verify_people_ratio times what the room's
    180-deg turn about its vertical centre line leaves (the people land on the walls or nowhere), and more than a
    40 cm slide along the image x leaves."""
    placer, G = facing
    cfg = placer.cfg
    up = -G[:, :3, 1].mean(0)
    up /= np.linalg.norm(up)
    c = G[:, :3, 3].mean(0)  # two facing walls of cameras: their centres' mean is over the room's centre
    S = np.eye(4)
    S[:3, :3] = Rotation.from_rotvec(np.pi * up).as_matrix()
    S[:3, 3] = c - S[:3, :3] @ c
    for k in (1, 2, 3):
        ps = [j for j in range(4) if j != k]
        slid = G[k].copy()
        slid[:3, 3] += 0.4 * G[k][:3, 0]
        truth = verify.score(placer.views, G, k, ps, cfg).dyn_agree
        assert truth >= cfg.verify_min_dyn_points, (k, truth)
        W = G.copy()
        W[k] = S @ G[k]
        turned = verify.score(placer.views, W, k, ps, cfg).dyn_agree
        W[k] = slid
        shifted = verify.score(placer.views, W, k, ps, cfg).dyn_agree
        # measured: 0 under the turn; 34-1484 under the slide (people are ~0.5 m wide, and two walk): a slide is the
        # pin test's to find, a tie between turns the people's
        assert truth >= cfg.verify_people_ratio * turned and truth > shifted, (k, truth, turned, shifted)


def _scored(score: float, dyn_agree: int, passed: bool = True) -> verify.Score:
    return verify.Score(score, 0.9, 0.0, 0.9, 5000, 2, passed, "" if passed else "fails", 0.01, 20000, dyn_agree)


@pytest.mark.parametrize("agree_a, agree_b, winner", [
    (0, 19016, "b"),  # plain-people seed 9's cam04: its 180-deg turn (a) vs the truth (b)
    (400, 1600, "b"),  # exactly the ratio (4)
    (401, 1600, None),  # just under it: ambiguous
    (0, 99, None),  # fewer than verify_min_dyn_points coincide: no evidence
    (5000, 0, "a"),  # the better score and the people: placed, with the note
])
def test_a_tie_within_the_margin_goes_to_the_pose_the_people_confirm(agree_a, agree_b, winner):
    """verify.choose on two distinct candidates 0.004 of score apart (within verify_margin 0.05): ambiguous unless
    the people settle it (verify._people_tie); scores given through choose's cache, so the numbers are hand-set."""
    cfg = CalibConfig()
    T = np.tile(np.eye(4), (3, 1, 1))
    a = verify.Candidate(se3.make(Rotation.from_rotvec([0, np.pi, 0]).as_matrix(), np.array([0.0, 0, 4.0])), "a")
    b = verify.Candidate(np.eye(4), "b")
    cache = {(1, a.T.tobytes(), (0, 2)): _scored(0.993, agree_a), (1, b.T.tobytes(), (0, 2)): _scored(0.989, agree_b)}
    d = verify.choose(None, T, 1, [0, 2], [a, b], cfg, cache)
    if winner is None:
        assert not d.accepted and d.reason.startswith("ambiguous: two registrations") and not d.note, d
    else:
        assert d.accepted and d.source == winner and d.note.startswith("a tie within the margin settled by the people"), d
        assert f"under {winner} {max(agree_a, agree_b)} of their points coincide" in d.note
    # a failing candidate is never the one the people pick
    cache[(1, b.T.tobytes(), (0, 2))] = _scored(0.989, 19016, passed=False)
    d = verify.choose(None, T, 1, [0, 2], [a, b], cfg, cache)
    assert d.source == "a" and not d.note


@pytest.mark.parametrize("seed", [0, 1])
def test_icp_rows_are_the_stacked_jacobian(seed):
    """people._rows builds the time-constrained ICP's rows block by block: the same bits as stacking points, axes and
    signs first and taking sign * (p x a, a) (what track_icp solved before), and the cross product is p x a."""
    from spark_cli.calib.solver import cross

    rng = np.random.default_rng(seed)
    blocks = [(rng.normal(size=(50, 3)), rng.normal(size=(50, 3)), rng.normal(size=50), 1.0)]
    for m, sign in ((7, 1.0), (0, -1.0), (13, -1.0)):
        blocks.append((rng.normal(size=(m, 3)), rng.normal(size=3), rng.normal(size=m), sign))
    J, r = people._rows(blocks)
    P = np.concatenate([b[0] for b in blocks])
    A = np.concatenate([np.broadcast_to(b[1], (len(b[2]), 3)) for b in blocks])
    sg = np.concatenate([np.full(len(b[2]), b[3]) for b in blocks])
    assert np.array_equal(J, sg[:, None] * np.c_[cross(P, A), A]) and np.array_equal(r, np.concatenate([b[2] for b in blocks]))
    np.testing.assert_allclose(J[:, :3], sg[:, None] * np.cross(P, A), atol=1e-12)
    x, t = rng.normal(size=(9, 3)), rng.normal(size=3)
    assert np.array_equal(people._shifted(x, t), x + t) and np.array_equal(people._shifted(x, t, -1.0), x - t)


def test_the_report_says_which_tie_the_people_settled():
    """format_report prints the placement note of a camera a people tie placed, and nothing for the others."""
    from spark_cli.calib.runner import format_report
    from spark_cli.io.extrinsics import Extrinsics

    note = "a tie within the margin settled by the people: under people:3 19016 of their points coincide"
    rep = {"reference": "cam00", "world": "w", "prior": "auto", "variant": "full", "cameras": {},
           "placement": {"cam04": {"winner": "people:3", "accepted": True, "note": note},
                         "cam05": {"winner": "depth:4", "accepted": True, "note": ""}}}
    text = format_report(Extrinsics([], np.zeros((0, 4, 4)), None, None, rep))
    assert f"placement: cam04 people:3: {note}" in text.splitlines() and "cam05" not in text


def test_a_coarse_people_hypothesis_is_polished_like_any_proposal(facing, monkeypatch):
    """A track hypothesis 2 deg off (they are coarse: a few deg / cm) puts its points in front of the partners'
    walls and fails as proposed; Placer.people polishes it with the static ICP, as every other proposal, and the
    polished pose passes within 0.3 deg of the truth (plain-people seed 0's cam06: 1.8 deg, 15.9 % in free space,
    before; 0.02 deg after)."""
    placer, G = facing
    cfg = placer.cfg
    k, ps = 1, [0, 2, 3]
    off = G[k] @ se3.make(Rotation.from_rotvec(np.radians(2.0) * np.array([1.0, 0.0, 0.0])).as_matrix(), np.zeros(3))
    W = G.copy()
    W[k] = off
    raw = verify.score(placer.views, W, k, ps, cfg)
    assert not raw.passed, raw
    monkeypatch.setattr(placer.tracks, "propose", lambda *a, **kw: [off])
    monkeypatch.setattr(placer.tracks, "moving", lambda *a, **kw: cfg.people_min_frames)
    monkeypatch.setattr(placer, "on_floor", lambda k, X, T, partners: X)
    out = [c for c in placer.people(k, G, ps, 0, []) if c.source == "people:0"]
    assert len(out) == 1
    W[k] = out[0].T
    s = verify.score(placer.views, W, k, ps, cfg)
    assert s.passed and se3.pose_error(out[0].T, G[k])[0] < 0.3, (s, se3.pose_error(out[0].T, G[k]))
