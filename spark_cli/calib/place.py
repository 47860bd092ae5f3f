"""Placing cameras: priors propose candidate poses, the verification (calib/verify.py) decides.

Used for the first calibration (from nothing, rig.yaml or a prior file) and for online re-initialization:
the same code scores every candidate of a camera against the depth of the cameras placed so far.

Greedy from the reference: each round, every unplaced camera k gathers candidates
  - fixed poses (rig.yaml / --prior-file / the tracked pose online), polished by ICP against the placed cameras;
  - keypoint edges to placed cameras (T_p @ T_pk), polished;
  - depth-only registrations to placed cameras (priors.register_pair: several distinct hypotheses each, so a
    symmetric room's 180-degree alternative is scored too), computed only when nothing else placed k;
and verify.choose accepts the best only if it passes and beats the best distinct runner-up by verify_margin.
A camera that no placed camera overlaps yet waits for the next round; one left over is failed with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spark_cli.calib import people
from spark_cli.calib import planes as PL
from spark_cli.calib import priors as P
from spark_cli.calib import verify
from spark_cli.calib.posegraph import Edge
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3


@dataclass
class Placement:
    T: np.ndarray  # (N,4,4) poses in the reference frame (identity where not placed)
    placed: list[int]
    decisions: dict[int, verify.Decision] = field(default_factory=dict)
    reasons: dict[int, str] = field(default_factory=dict)  # camera -> why not placed
    guess: dict[int, np.ndarray] = field(default_factory=dict)  # camera -> best-guess pose when not placed
    depth_pairs: int = 0  # depth-only pair registrations run


_SLIDE_WIDTH = 0.3  # metres: a least-violation stretch wider than this does not fix a plane fit's slide


def static_depth(D: np.ndarray, near: float = 0.05) -> np.ndarray:
    """Per pixel of a depth stack (F,H,W) (0 = none): the median of the readings within `near` x z of the farthest
    one (the wall a person uncovers), where at least a third of the frames saw that far; else 0. A plain median
    kept every pixel a slow walker covers in most frames of a short take (16 % of a camera's cloud in a 1-s
    recording: the smeared people pulled the static ICP by 1-3 cm)."""
    D = np.where(D > 0, D, np.nan).astype(np.float64)
    far = np.nanmax(np.where(np.isnan(D), -np.inf, D), axis=0)
    D[D < (1.0 - near) * far] = np.nan  # nearer than the farthest reading: something passed in front
    n = np.sum(~np.isnan(D), axis=0)
    S = np.sort(D, axis=0)  # NaN last: the median of the n kept readings by index (np.nanmedian: 4x slower)
    med = 0.5 * (np.take_along_axis(S, ((n - 1) // 2).clip(0)[None], 0)[0] + np.take_along_axis(S, (n // 2)[None], 0)[0])
    return np.where(n * 3 >= len(D), med, 0.0)  # that far in under a third of the frames: not the room


class Placer:
    """Holds what the rounds share: verification views, clouds (built on demand), pair registrations."""

    def __init__(self, depths: list[list[np.ndarray]], K: np.ndarray, cfg: CalibConfig):
        self.cfg, self.K, self.depth, self.depths = cfg, K, depths[0], depths
        self.views = verify.prepare(depths, K, cfg.verify_width)
        self._clouds: dict[int, P.Cloud] = {}
        self._pairs: dict[tuple[int, int], list[np.ndarray]] = {}
        self._turns: dict = {}
        self.tracks = people.Tracks(self.views, cfg, self.background)
        self._bg: dict[int, P.Cloud] = {}
        self._pins: dict = {}
        self._people: dict = {}
        self._pulled: dict = {}  # people ICP of a candidate, by (camera, pose, partners)
        self._polished: dict = {}  # ICP polish of a candidate, by (camera, start, partners, their poses)
        self._planes: dict[int, list[PL.Plane]] = {}
        self._floors: dict[int, PL.Plane | None] = {}
        self._plane_pairs: dict[tuple[int, int], list[np.ndarray]] = {}
        self._scores: dict = {}  # verify.choose's cache: placed cameras never move during a placement
        self._off: dict[int, float] = {}  # off_planes per camera (its background cloud and the seeded fits are fixed)
        for k in range(len(self.depth)):  # the floors the verification checks every candidate against
            self.floor(k)

    def cloud(self, k: int) -> P.Cloud:
        if k not in self._clouds:
            self._clouds[k] = P.cloud(self.depth[k], self.K[k], self.cfg.geo_voxel)
        return self._clouds[k]

    def background(self, k: int) -> P.Cloud:
        """Camera k's cloud of the room without the people (a person in both clouds, seen from two sides, pulls an
        ICP by its thickness): static_depth over the frames."""
        if k not in self._bg:
            d = self.depth[k]
            if len(self.depths) >= 3:  # per pixel: of the pixels P.cloud reads only (a quarter of them at VGA)
                s = P.cloud_stride(d.shape[1])
                d = np.zeros(d.shape)
                d[::s, ::s] = static_depth(np.stack([fr[k][::s, ::s] for fr in self.depths]))
            self._bg[k] = P.cloud(d.astype(self.depth[k].dtype), self.K[k], self.cfg.geo_voxel)
        return self._bg[k]

    def registrations(self, p: int, k: int) -> list[np.ndarray]:
        """T_pk hypotheses (depth only), cached per pair."""
        if (p, k) not in self._pairs:
            self._pairs[(p, k)] = P.register_pair(self.cloud(p), self.cloud(k), self.cfg, seed=31 * p + k)
        return self._pairs[(p, k)]

    def planes(self, k: int) -> list[PL.Plane]:
        if k not in self._planes:
            self._planes[k] = PL.extract(self.background(k), self.cfg)
        return self._planes[k]

    def floor(self, k: int) -> PL.Plane | None:
        """The floor under the people camera k sees (None: fewer than two blobs); handed to the verification too."""
        if k not in self._floors:
            seen = sum(len(fr) for fr in self.tracks.blobs(k)) if self.cfg.people_frames else 0
            self._floors[k] = PL.floor(self.planes(k), self.tracks.blobs(k), self.cfg) if seen >= 2 else None
            f = self._floors[k]
            self.views.floor[k] = None if f is None else (f.n, f.d)
        return self._floors[k]

    def on_floor(self, k: int, X: np.ndarray, T: np.ndarray, partners: list[int]) -> np.ndarray:
        """Candidate X of camera k snapped to the floor of the first partner that sees one (planes.snap), when k
        sees its own; else X."""
        fk = self.floor(k)
        j = next((j for j in partners if self.floor(j) is not None), None) if fk is not None else None
        return X if j is None else PL.snap(X, fk, T[j], self.floor(j))

    def plane_registrations(self, p: int, k: int) -> list[np.ndarray]:
        """T_pk hypotheses from the planes both background clouds hold (calib/planes.py), the slide a wall and the
        floor leave free set from the people both see; cached per pair."""
        if (p, k) not in self._plane_pairs:
            hyps = PL.hypotheses(self.planes(p), self.planes(k), self.cfg, self.floor(p), self.floor(k))
            self._plane_pairs[(p, k)] = [self._slide(p, k, h) for h in hyps]
        return self._plane_pairs[(p, k)]

    def _slide(self, p: int, k: int, h: PL.Hypothesis) -> np.ndarray:
        """T_pk of a plane hypothesis with the free coordinate set by the people: from the blob centroids
        (planes.slide: off by a person's thickness where they see different sides, 20-35 cm measured), then the
        centre of the stretch of +-slide_search metres along the free direction where the fewest moving points of
        either camera land in space the other saw empty in the same frame (verify.dyn_line, the evidence the
        verification then weighs). A stretch that runs to the end of the search is bounded from one side only (a
        person seen front and back could be thicker), one wider than _SLIDE_WIDTH hardly at all: there the blob
        estimate stays, for the verification and the pin test to judge."""
        T = PL.slide(h, self.tracks.blobs(p), self.tracks.blobs(k), self.cfg)
        if h.free is None or not self.cfg.slide_search:
            return T
        s = np.arange(-self.cfg.slide_search, self.cfg.slide_search + 1e-9, 0.02)
        n = verify.dyn_line(self.views, k, p, T, h.free, s, self.cfg)
        seen = n[:, 0] >= self.cfg.verify_min_dyn_points
        if not seen.any():
            return T
        frac = np.where(seen, n[:, 1] / np.maximum(n[:, 0], 1), np.inf)
        best = int(np.argmin(frac))
        lo = hi = best  # the contiguous stretch within 2 points of the best share
        while lo > 0 and frac[lo - 1] <= frac[best] + 0.02:
            lo -= 1
        while hi < len(s) - 1 and frac[hi + 1] <= frac[best] + 0.02:
            hi += 1
        if lo == 0 or hi == len(s) - 1 or s[hi] - s[lo] > _SLIDE_WIDTH:  # bounded from one side only, or loosely
            return T
        out = T.copy()
        out[:3, 3] += 0.5 * (s[lo] + s[hi]) * h.free
        return out

    def polish(self, k: int, T0: np.ndarray, T: np.ndarray, partners: list[int]) -> np.ndarray:
        """ICP of candidate T0 onto the placed partners; cached: a camera left pending is decided again next round
        with the same candidates, and against the same partners the polish is the same (plain-people seed 0: 21 of
        73 ICPs were such repeats, 3.7 of 11.9 s)."""
        key = (k, np.asarray(T0).tobytes(), tuple(partners), T[partners].tobytes())
        if key not in self._polished:
            self._polished[key] = P.icp(self.cloud(k), P.merged({p: self.cloud(p) for p in partners}, T, partners), T0, self.cfg)
        return self._polished[key]

    def decide(self, k: int, T: np.ndarray, partners: list[int], fixed: list[verify.Candidate], edges: list[Edge],
               depth: bool | list[int]) -> verify.Decision:
        """Candidates of camera k against placed `partners` at poses T; depth-only ones (registered to every
        partner, or to the partners listed in `depth`) when `depth`."""
        raw = [(c.T, c.source) for c in fixed]
        for e in edges:
            if e.j == k and e.i in partners:
                raw.append((T[e.i] @ e.T_ij, e.source))
            elif e.i == k and e.j in partners:
                raw.append((T[e.j] @ se3.inverse(e.T_ij), e.source))
        cands: list[verify.Candidate] = []
        seen: list[np.ndarray] = []
        for T0, src in raw:  # candidates that start (nearly) alike polish alike: once
            if all(se3.pose_error(T0, o)[0] > 1.0 or se3.pose_error(T0, o)[1] > 0.02 for o in seen):
                seen.append(T0)
                cands.append(self._better(k, T, partners, T0, src))
        if not depth:
            return self._check(k, T, partners, cands)
        # Depth-only registrations one partner at a time, the most recently placed first (a ring's neighbour), until
        # a candidate is accepted, at most place_max_partners of them per round (a camera left over is decided again
        # next round, against the cameras placed meanwhile): O(N) pair registrations for a rig, not all O(N^2).
        d = None
        for p in list(reversed(partners if depth is True else depth))[: self.cfg.place_max_partners]:
            cands += [verify.Candidate(T[p] @ H, f"depth:{p}") for H in self.registrations(p, k)]
            d = self._turns_and_people(k, T, partners, p, cands)
            if d.accepted:
                break
            # The plane fits only where the registrations did not place it (where they do, as before: in a furnished
            # room the plane fits add look-alikes of its walls, not evidence), also where their winner was not pinned
            # down (a plane fit with the people may be).
            planes = [H for H in self.plane_registrations(p, k) if all(verify.distinct(T[p] @ H, c.T, self.cfg) for c in cands)]
            if planes:
                cands += [self._better(k, T, partners, T[p] @ H, f"planes:{p}") for H in planes]
                d = self._turns_and_people(k, T, partners, p, cands)
            if d.accepted or d.planar:  # planes only / not pinned: no other partner changes that
                break
        return d if d is not None else self._check(k, T, partners, cands)

    def _turns_and_people(self, k: int, T: np.ndarray, partners: list[int], p: int, cands: list[verify.Candidate]) -> verify.Decision:
        """Adds to `cands` the best candidate's turns and the people candidates, and decides."""
        # A room also lines up under quarter / half turns: the best candidate's turns are scored too, so a tie is
        # reported instead of whichever the registration happened to find.
        top = verify.choose(self.views, T, k, partners, cands, self.cfg, self._scores).candidates[:1]
        alts = [a for c in top if c.score.passed for a in self.turns(k, c.T, T, partners)]
        cands += [verify.Candidate(a, "turned") for a in alts if all(verify.distinct(a, c.T, self.cfg) for c in cands)]
        cands += self.people(k, T, partners, p, cands)
        return self._check(k, T, partners, cands)

    def people(self, k: int, T: np.ndarray, partners: list[int], p: int, cands: list[verify.Candidate]) -> list[verify.Candidate]:
        """Candidates from the people k and p both see (calib/people.py): the track hypotheses, and the passing
        depth-only / turned candidates pulled by the same-frame silhouettes (a slide along a plain wall)."""
        if not self.cfg.people_frames or self.tracks.moving(k) < self.cfg.people_min_frames:
            return []
        key = (k, p, tuple(partners))
        if key not in self._people:  # a camera left pending is decided again next round: same partners, same answer
            # Polished like every other proposal where it fails as proposed: a track hypothesis is coarse (a few deg /
            # cm), and plain-people seed 0's cam06 failed at 1.8 deg (15.9 % in free space) where its static ICP
            # polish passes at 0.02 deg / 8 mm.
            self._people[key] = [self._better(k, T, partners, self.on_floor(k, X, T, partners), f"people:{p}")
                                 for X in self.tracks.propose(k, T, partners, p)]
        out = list(self._people[key])
        verify.choose(self.views, T, k, partners, cands, self.cfg, self._scores)  # scores
        # The best passing candidate, pulled by the people (a slide along a plain wall). Not one that fails by where
        # the people land: the ICP minimizes that very term, and pulled into passing it, wrong turns were placed
        # (plain-people seed 29: three cameras 90 deg off, only flagged uncertain).
        cfg = self.cfg
        passing = [c for c in cands if c.score is not None and c.score.passed and not c.source.startswith("people")]
        for c in sorted(passing, key=lambda c: -c.score.score)[:1]:
            pk = (k, c.T.tobytes(), tuple(partners))
            if pk not in self._pulled:
                X = self.on_floor(k, self.tracks.track_icp(k, c.T, T, partners), T, partners)
                # A correction, not a new pose: the ICP minimizes the very people term the verification then checks,
                # so a pull farther than the distinct threshold could carry a wrong pose into passing it (seen: a
                # 180-deg turn failing at 53 % moved 22 cm to pass at 21 %); proposals are the track hypotheses'.
                self._pulled[pk] = None if verify.distinct(X, c.T, cfg) else X
            if self._pulled[pk] is not None:
                out.append(verify.Candidate(self._pulled[pk], f"people+{c.source}"))
        # Not only the distinct ones: a refinement a few cm from where it started is the point (the margin rule
        # compares distinct candidates only, so a near copy does not make its origin ambiguous).
        def apart(A, B):  # more than 0.01 deg or 1 mm: not the same pose again
            deg, dist = se3.pose_error(A, B)
            return deg > 0.01 or dist > 1e-3

        return [verify.Candidate(c.T, c.source) for c in out if all(apart(c.T, o.T) for o in cands)]

    def _better(self, k: int, T: np.ndarray, partners: list[int], T0: np.ndarray, src: str) -> verify.Candidate:
        """The proposed pose if the verification passes it as it is (a right pose stays exact: the coarse ICP would
        move it by ~0.2 deg / 2 cm), else its ICP polish."""
        if src.startswith(("depth:", "planes:")) or src == "turned":  # a given pose or a keypoint edge stays as proposed
            T0 = self.on_floor(k, T0, T, partners)
        W = T.copy()
        W[k] = T0
        raw = verify.Candidate(T0, src, verify.score(self.views, W, k, partners, self.cfg), T0=T0)
        cfg = self.cfg
        sc = raw.score
        # No ICP turns a floor back from a wall. A plane fit is polished only where its static depth fails: without
        # overlap the ICP has nothing to hold on, and it does not fix a slide along the planes (the people ICP of
        # Placer.people does).
        static_fails = sc.landed >= cfg.verify_min_points and (sc.front > cfg.verify_max_front or sc.agree < cfg.verify_min_agree or sc.normals < cfg.verify_min_normals)
        if sc.passed or sc.floor_deg > 2 * cfg.verify_distinct_deg or (src.startswith("planes:") and not static_fails):
            return raw
        c = verify.Candidate(self.polish(k, T0, T, partners), src, T0=T0)
        deg, dist = se3.pose_error(c.T, T0)
        if deg > 2 * self.cfg.verify_distinct_deg or dist > 2 * self.cfg.verify_distinct_t:
            # A pose the ICP had to carry this far is a wrong prior, not a rough one: the polish may stop a degree
            # or centimetres off in a shallow valley, so it is not a candidate (reported with the raw score).
            raw.score.reason = (f"{raw.score.reason}; the ICP polish moved it {deg:.1f} deg / {dist:.2f} m (more than "
                                f"{2 * self.cfg.verify_distinct_deg:g} deg / {2 * self.cfg.verify_distinct_t:g} m): a wrong prior")
            return raw
        return c

    def _check(self, k: int, T: np.ndarray, partners: list[int], cands: list[verify.Candidate]) -> verify.Decision:
        """verify.choose, and the guards of a depth-only / planes / people winner: planes alone, or not pinned down."""
        d = verify.choose(self.views, T, k, partners, cands, self.cfg, self._scores)
        if d.accepted and (d.source.startswith(("depth:", "people", "planes:")) or d.source == "turned"):
            share = self.off_planes(k)
            planar = share < self.cfg.min_off_plane
            people_seen = self.tracks.moving(k) >= self.cfg.people_min_frames
            if planar and not people_seen:
                # Walls, floor and ceiling alone line up under the room's turns as well, and nothing here tells them
                # apart (a bare box's 180-deg turn scores as the truth: when its turned candidate misses the basin,
                # the wrong one would win unopposed).
                d.accepted, d.planar = False, True
                d.reason = (f"ambiguous: its static depth is {100 * (1 - share):.0f}% large planes (walls, floor), which line up under "
                            "other poses as well, and no people walk in its view to tell them apart; give a rough pose in rig.yaml")
            elif planar or people_seen:
                # Planes can fix a pose (a corner: three independent normals) or leave a slide along a wall free, and
                # the people pin it or not: refined from around the winner, does it end where it was? Not on a
                # furnished static rig: there it measures the static ICP's basin (7-Scenes cam04, right to 10 cm: 24.7
                # cm apart).
                spread = self.pinned(k, d.T, T, partners)
                if spread <= self.cfg.pin_tol and people_seen and self.tracks.opposed(k, d.T, T, partners):
                    # Pinned by people seen only front and back (two facing walls of cameras): the ICP ends where
                    # their free-space bound is, not necessarily at the truth; the static depth must pin it then.
                    still = self.pinned(k, d.T, T, partners, use_people=False)
                    if still > self.cfg.pin_tol:
                        d.accepted, d.planar = False, True
                        d.reason = (f"not pinned down: the people it shares with the placed cameras are seen from opposite sides only (front "
                                    f"and back: they do not fix the distance between facing cameras), and the walls leave {100 * still:.1f} cm "
                                    f"of slide (allowed {100 * self.cfg.pin_tol:g}); give a rough pose in rig.yaml or add a camera that sees "
                                    "the people from the side")
                        return d
                if spread > self.cfg.pin_tol:
                    d.accepted, d.planar = False, True
                    what = (f"its static depth is {100 * (1 - share):.0f}% large planes (walls, floor), " if planar else "") + "plain walls do not fix a slide along them"
                    d.reason = (f"not pinned down: refined from {100 * self.cfg.pin_shift:.0f} cm around its pose it ends up to "
                                f"{100 * spread:.1f} cm apart (allowed {100 * self.cfg.pin_tol:g}): {what}, and the people seen do not either; "
                                "give a rough pose in rig.yaml")
        return d

    def pinned(self, k: int, X: np.ndarray, T: np.ndarray, partners: list[int], use_people: bool = True) -> float:
        """How far apart the time-constrained ICP (people.Tracks.track_icp: static depth + the people) ends when
        started pin_shift away from X along the two diagonals of camera k's x-z plane instead of at X (metres): a few mm where the depth
        fixes the pose; 2-40 cm for a camera whose overlap is plain walls seen face-on, which slide under it while
        the verification scores them alike (it resolves ~5 cm). Depth-only / people winners of a camera that sees
        people must be pinned."""
        key = (k, X.round(4).tobytes(), tuple(partners), use_people)
        if key not in self._pins:
            X0 = self.tracks.track_icp(k, X, T, partners, use_people)
            far = 0.0
            # Two diagonal starts: a slide in any direction of the camera's x-z plane shows in at least one of them
            # (by >= 0.7 x pin_shift), at 3 ICPs instead of 5 for x and z separately.
            for sz in (1.0, -1.0):
                Y = X.copy()
                Y[:3, 3] += self.cfg.pin_shift * (X[:3, 0] + sz * X[:3, 2]) / np.sqrt(2.0)
                far = max(far, float(se3.pose_error(self.tracks.track_icp(k, Y, T, partners, use_people), X0)[1]))
            self._pins[key] = far
        return self._pins[key]

    def off_planes(self, k: int) -> float:
        """Share of camera k's static points (the people-free background) off its 6 largest planes (4 cm: Kinect
        noise at 4 m): ~0 for a bare room's walls, floor and ceiling, 12-45% in furnished synth rooms. A person
        walking is no static geometry: counted, it let a bare box pass (13% off-plane) and a camera group slid
        45 cm along its walls was placed."""
        if k not in self._off:
            self._off[k] = self._off_planes(k)
        return self._off[k]

    def _off_planes(self, k: int) -> float:
        pc = self.background(k).pc
        n0 = len(pc.points)
        for i in range(6):
            if len(pc.points) < 0.02 * n0:
                break
            _, idx = PL.segment(pc, 0.04, self.cfg.seed + i)
            pc = pc.select_by_index(idx, invert=True)
        return len(pc.points) / max(n0, 1)

    def turns(self, k: int, C: np.ndarray, T: np.ndarray, partners: list[int]) -> list[np.ndarray]:
        """Candidate C of camera k turned by 90/180/270 deg about the vertical (the cameras' mean -y axis) through
        where a room's symmetry axis may be (the point nearest all optical axes; the camera centres' mean where
        those are near parallel); each ICP-polished from a 0.4 m gate."""
        import open3d as o3d

        key = (k, C.round(4).tobytes())
        if key in self._turns:  # the same candidate in a later round: its turns were polished already
            return self._turns[key]
        poses = np.stack([T[p] for p in partners] + [C])
        up = -poses[:, :3, 1].mean(0)
        up /= np.linalg.norm(up) + 1e-12
        c, a = poses[:, :3, 3], poses[:, :3, 2]
        A = sum(np.eye(3) - np.outer(x, x) for x in a)
        b = sum((np.eye(3) - np.outer(x, x)) @ o for x, o in zip(a, c))
        src = self.cloud(k)
        tgt = P.merged({p: self.cloud(p) for p in partners}, T, partners)
        pivots = [c.mean(0)]
        if np.linalg.cond(A) < 1e3:
            pivots.append(np.linalg.solve(A, b))
        out = []
        for deg in (90, 180, 270):
            R = o3d.geometry.get_rotation_matrix_from_axis_angle(up * np.radians(deg))
            starts = []
            for q in pivots[-1:]:
                S = np.eye(4)
                S[:3, :3], S[:3, 3] = R, q - R @ q
                starts.append(S @ C)
            out += [P.icp(src, tgt, X0, self.cfg, first_gate=0.4) for X0 in starts]
        self._turns[key] = out
        return out


def place(placer: Placer, ref: int, cams: list[int], cfg: CalibConfig, fixed: dict[int, list[verify.Candidate]] | None = None,
          edges: list[Edge] | None = None, depth: str = "fallback") -> Placement:
    """Place `cams` relative to `ref` (identity). depth: 'always' | 'fallback' (only for cameras the fixed and
    keypoint candidates did not place) | 'never'."""
    fixed, edges = fixed or {}, edges or []
    n = len(placer.depth)
    out = Placement(np.tile(np.eye(4), (n, 1, 1)), [ref])
    pending = [k for k in cams if k != ref]
    use_depth = depth == "always"
    while pending:
        new = []
        for k in pending:
            d = placer.decide(k, out.T, list(out.placed), fixed.get(k, []), edges, use_depth)
            out.decisions[k] = d
            if d.accepted:  # a partner for the cameras after it at once
                out.T[k] = d.T
                out.placed.append(k)
                new.append(k)
        pending = [k for k in pending if k not in new]
        if not new:
            if depth != "fallback" or use_depth:
                break
            use_depth = True  # the cheap candidates are exhausted: depth-only registrations for the rest
    for k in pending:
        d = out.decisions[k]
        out.reasons[k] = d.reason
        if d.T is not None:
            out.guess[k] = d.T
    out.depth_pairs = len(placer._pairs)
    return out
