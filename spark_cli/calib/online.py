"""Online calibration (Eq. 7): frames in order, each frame's solve pulled toward the previous estimate.

L_temp whitens T^t - T^(t-1) by the information accumulated from past frames (decaying with
1 - 1/temp_window), so a static rig averages its frames and converges to one stable answer instead of
following each frame's noise. Before each solve, every camera pair's depth agreement at the current poses
(dense.consistency) is compared with that pair's running baseline. A camera moved when the pairs that lost
their agreement carry most of its usual agreement *and* each partner it lost still agrees with its other
cameras (a partner of a bumped camera loses only the pair with it: it is not blamed). The moved camera is
re-placed by the proposal + verification code of the first calibration (calib/place.py: the tracked pose
polished, keypoints, depth-only registrations; accepted only if verified and unambiguous); otherwise it is
tracked with the gate opened. Its temporal pull is dropped (accumulated information reset)
and it is marked settling until its per-frame change falls below settle_rot_deg / settle_t; both events are
reported.
"""

from __future__ import annotations

import numpy as np

from spark_cli.calib import dense
from spark_cli.calib.priors import feature_edges, feature_matches
from spark_cli.calib.refine import dense_planar, ordered_pairs, prior_sqrt_infos
from spark_cli.calib.solver import Problem, information, solve
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3
from spark_cli.rig.reader import Frame, on_one_grid


def downsample(depths: list[np.ndarray], K: np.ndarray, f: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Every f-th pixel of each depth map (raw values: block means would mix depths across edges), intrinsics to match."""
    if f <= 1:
        return depths, K
    K2 = K.copy()
    K2[:, :2, :] /= f  # pixel j of the strided map is pixel f*j of the original
    return [np.ascontiguousarray(d[::f, ::f]) for d in depths], K2


class OnlineCalibrator:
    def __init__(self, T: np.ndarray, active: list[int], ref: int, prior_poses: np.ndarray, prior_covs: list, H0: np.ndarray,
                 cfg: CalibConfig, variant: str, use_features: bool, cam_ids: list[str], with_color=None):
        self.T = T.copy()
        self.active, self.ref, self.cfg, self.variant = list(active), ref, cfg, variant
        self.prior = prior_poses.copy()
        self.prior_covs = list(prior_covs)
        self.L_prior = prior_sqrt_infos(self.prior_covs, len(T), cfg)
        self.H = H0.copy()  # (N,6,6) accumulated information per camera
        self.use_features = use_features
        self.with_color = with_color or (lambda fr: fr)  # frame -> the same frame with its colors (read on demand)
        self.ids = cam_ids
        self.pair_base: dict[tuple[int, int], float] = {}  # running two-way agreement per camera pair
        self.settling: dict[int, int] = {}  # camera -> frame it moved
        self.calm: dict[int, int] = {}
        self.events: list[dict] = []
        self.rng = np.random.default_rng(cfg.seed + 1)
        self.forget = 1.0 - 1.0 / max(cfg.temp_window, 1.0)

    def pair_scores(self, views: dense.DepthViews) -> dict[tuple[int, int], float]:
        """Per unordered camera pair: two-way depth agreement fraction at the current poses (NaN: no overlap)."""
        pairs = ordered_pairs(self.active)
        c = dense.consistency(views, self.T, pairs, self.cfg.bump_inlier)
        by: dict[tuple[int, int], list[float]] = {}
        for (i, j), v in zip(pairs, c):
            by.setdefault((min(i, j), max(i, j)), []).append(v)
        return {key: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for key, v in by.items()}

    def camera_score(self, k: int, views: dense.DepthViews, T: np.ndarray) -> float:
        """Mean two-way agreement of camera k with its (not moved) partners at poses T."""
        partners = [p for p in self.active if p != k and p not in self.settling]
        pairs = [(k, p) for p in partners] + [(p, k) for p in partners]
        c = dense.consistency(views, T, pairs, self.cfg.bump_inlier)
        return float(np.nanmean(c)) if np.isfinite(c).any() else 0.0

    def detect_moved(self, ps: dict[tuple[int, int], float]) -> list[int]:
        """Cameras that moved: the pairs that lost their agreement carry most (bump_share) of the camera's usual
        agreement, while each partner it lost still agrees with its other cameras. A partner of a bumped camera
        loses only the pair with it, so it is not blamed; where nothing tells the two ends apart (one pair only),
        the non-reference one is."""
        cfg = self.cfg
        known = {key: b for key, b in self.pair_base.items() if b > 0.1 and key in ps}
        dropped = {key for key, b in known.items() if not (ps[key] >= cfg.bump_drop * b)}  # NaN = lost overlap

        def share(k, exclude=None):
            tot = sum(b for key, b in known.items() if k in key and exclude not in key)
            lost = sum(b for key, b in known.items() if k in key and exclude not in key and key in dropped)
            return lost / tot if tot > 0 else float("nan")

        cand = [k for k in self.active if k not in self.settling and share(k) >= cfg.bump_share]
        moved = []
        for k in cand:
            partners = [key[0] if key[1] == k else key[1] for key in dropped if k in key]
            if all(share(p, exclude=k) < 0.5 for p in partners):  # NaN (no other pair) cannot vouch
                moved.append(k)
        if not moved and cand:
            # No partner can vouch (e.g. two cameras): blame the non-reference candidate(s), never both ends.
            moved = [k for k in cand if k != self.ref][:1] or cand[:1]
        return moved

    def reinit(self, k: int, frame: Frame, views: dense.DepthViews) -> str:
        """Fresh placement of camera k on this frame against its (not moved) partners, by the same proposal +
        verification code as the first calibration (calib/place.py): candidates are the tracked pose (ICP-polished),
        keypoint edges and, if those do not pass, depth-only registrations to its two most familiar partners.
        A candidate is taken only when it passes and beats every distinct alternative by the margin."""
        from spark_cli.calib.place import Placer
        from spark_cli.calib.verify import Candidate

        cfg = self.cfg
        partners = [p for p in self.active if p != k and p not in self.settling]
        if not partners:
            return "no unmoved partner to re-initialize against; tracking from the previous pose"
        placer = Placer([frame.depth], frame.K, cfg)
        fixed = [Candidate(self.T[k].copy(), "tracking")]
        d = placer.decide(k, self.T, partners, fixed, [], False)  # a bump of a few deg / cm: the ICP polish suffices
        edges: list = []
        if not d.accepted and self.use_features:  # decoding colors and matching keypoints cost ~1 s at 8 x VGA
            frame = on_one_grid(self.with_color(frame))
            edges, _ = feature_edges(feature_matches([frame], [k] + partners, cfg, [(k, p) for p in partners]), cfg)
            d = placer.decide(k, self.T, partners, fixed, edges, False)
        if not d.accepted:
            near = sorted(partners, key=lambda p: -self.pair_base.get((min(k, p), max(k, p)), 0.0))[:2]
            d = placer.decide(k, self.T, partners, fixed, edges, near)
        if not d.accepted:
            return f"re-initialization not verified ({d.reason}); tracking from the previous pose"
        jump = se3.pose_error(d.T, self.T[k])
        self.T[k] = d.T
        self.prior[k] = d.T
        self.prior_covs[k] = np.zeros((6, 6))
        self.L_prior = prior_sqrt_infos(self.prior_covs, len(self.T), cfg)
        return f"re-initialized from {d.summary()}; {jump[0]:.2f} deg / {100 * jump[1]:.1f} cm from the tracked pose"

    def step(self, frame: Frame) -> np.ndarray:
        cfg = self.cfg
        if self.variant == "prior":
            return self.T.copy()
        frame = on_one_grid(frame)
        f = cfg.online_downsample or max(1, frame.depth[0].shape[1] // 160)
        depths, K = downsample(frame.depth, frame.K, f)
        views = dense.prepare(depths, K, cfg.online_samples, self.rng, device=dense.resolve_device(cfg.device), planar=dense_planar(cfg))
        t = frame.index
        ps = self.pair_scores(views)
        moved = self.detect_moved(ps)
        if self.ref in moved:  # the gauge moved: relative to it, every other camera did
            moved = [k for k in self.active if k != self.ref]
        for k in moved:
            how = self.reinit(k, frame, views)
            self.H[k] = 0.0
            self.settling[k] = t
            self.calm[k] = 0
            was = [self.pair_base[key] for key in self.pair_base if k in key]
            now = [ps[key] for key in self.pair_base if k in key and np.isfinite(ps.get(key, np.nan))]
            self.events.append({"frame": t, "camera": self.ids[k], "event": "moved",
                                "detail": f"camera {self.ids[k]} moved at frame {t}: depth agreement with its partners "
                                          f"{np.mean(now) if now else 0.0:.2f} vs {np.mean(was):.2f} usual; {how}"})
        T_prev = self.T.copy()
        free = [k for k in self.active if k != self.ref]
        lam = 0.0 if self.variant == "no_geo" else cfg.lambda_geo
        use_temp = self.variant != "no_temp"
        L_temp = np.zeros_like(self.H)
        for k in free:
            L_temp[k] = np.linalg.cholesky(self.forget * self.H[k] + 1e-9 * np.eye(6)).T
        gates = [cfg.dense_dist_start] * bool(moved) + [cfg.online_dist] * cfg.online_iters
        pairs = ordered_pairs(self.active)
        assoc = sol = None
        for gate in gates:
            assoc = dense.associate(views, self.T, pairs, gate, cfg.depth_sigma0, cfg.depth_sigma2)
            pb = Problem(self.T, free, K, None, assoc, self.prior, self.L_prior, T_prev if use_temp else None, L_temp if use_temp else None,
                         lam=lam, mu=cfg.mu_temp, robust_k=cfg.robust_k)
            sol = solve(pb, cfg.max_nfev if (moved or self.settling) else (cfg.online_max_nfev or cfg.max_nfev), cfg.solver, cov=False)
            self.T = sol.T
        if assoc is not None:
            # The geometric information at the solution: the solver has it already when lambda = 1.
            Hf = sol.info if lam == 1.0 else information(Problem(self.T, free, K, None, assoc, lam=max(lam, 1.0), robust_k=cfg.robust_k))
            self.H = self.forget * self.H + Hf
        # Settling: a re-initialized camera is released once its per-frame change is small twice in a row.
        for k in list(self.settling):
            rot, tr = se3.pose_error(self.T[k], T_prev[k])
            if k in moved:
                continue
            self.calm[k] = self.calm[k] + 1 if (rot < cfg.settle_rot_deg and tr < cfg.settle_t) else 0
            if self.calm[k] >= 2:
                self.events.append({"frame": t, "camera": self.ids[k], "event": "settled",
                                    "detail": f"camera {self.ids[k]} settled at frame {t} ({t - self.settling[k]} frames after it moved)"})
                del self.settling[k]
                for key in [key for key in self.pair_base if k in key]:
                    del self.pair_base[key]
        # Baselines follow slow changes (scene content); pairs of a settling camera start fresh once it is released.
        for key, v in ps.items():
            if any(k in self.settling or k in moved for k in key) or not np.isfinite(v):
                continue
            b = self.pair_base.get(key)
            self.pair_base[key] = v if b is None else 0.9 * b + 0.1 * v
        return self.T.copy()
