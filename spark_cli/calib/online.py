"""Online calibration (Eq. 7): frames in order, each frame's solve pulled toward the previous estimate.

L_temp whitens T^t - T^(t-1) by the information accumulated from past frames (decaying with
1 - 1/temp_window), so a static rig averages its frames and converges to one stable answer instead of
following each frame's noise. Before each solve, every camera's depth is checked against its partners
at the current poses (dense.consistency): a camera whose agreement collapses with *all* partners
moved (a partner of it only loses one pair). It is re-initialized from a fresh prior on this frame, its
temporal pull is dropped (accumulated information reset) and it is marked settling until its per-frame
change falls below settle_rot_deg / settle_t; both events are reported.
"""

from __future__ import annotations

import numpy as np

from spark_cli.calib import dense
from spark_cli.calib.posegraph import Edge
from spark_cli.calib.priors import feature_edges, feature_matches, geometric_edges
from spark_cli.calib.refine import ordered_pairs, prior_sqrt_infos
from spark_cli.calib.solver import Problem, information, solve
from spark_cli.config import CalibConfig
from spark_cli.geometry import se3
from spark_cli.rig.reader import Frame


def downsample(depths: list[np.ndarray], K: np.ndarray, f: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Every f-th pixel of each depth map (raw values: block means would mix depths across edges), intrinsics to match."""
    if f <= 1:
        return depths, K
    K2 = K.copy()
    K2[:, :2, :] /= f  # pixel j of the strided map is pixel f*j of the original
    return [np.ascontiguousarray(d[::f, ::f]) for d in depths], K2


class OnlineCalibrator:
    def __init__(self, T: np.ndarray, active: list[int], ref: int, prior_poses: np.ndarray, prior_covs: list, H0: np.ndarray,
                 cfg: CalibConfig, variant: str, use_features: bool, cam_ids: list[str]):
        self.T = T.copy()
        self.active, self.ref, self.cfg, self.variant = list(active), ref, cfg, variant
        self.prior = prior_poses.copy()
        self.prior_covs = list(prior_covs)
        self.L_prior = prior_sqrt_infos(self.prior_covs, len(T), cfg)
        self.H = H0.copy()  # (N,6,6) accumulated information per camera
        self.use_features = use_features
        self.ids = cam_ids
        self.baseline: dict[int, float] = {}
        self.settling: dict[int, int] = {}  # camera -> frame it moved
        self.calm: dict[int, int] = {}
        self.events: list[dict] = []
        self.rng = np.random.default_rng(cfg.seed + 1)
        self.forget = 1.0 - 1.0 / max(cfg.temp_window, 1.0)

    def scores(self, views: dense.DepthViews) -> dict[int, float]:
        """Per camera: median over partners of the two-way depth agreement fraction at the current poses."""
        pairs = ordered_pairs(self.active)
        c = dense.consistency(views, self.T, pairs, self.cfg.bump_inlier)
        by = {}
        for (i, j), v in zip(pairs, c):
            by.setdefault(frozenset((i, j)), []).append(v)
        out = {}
        for k in self.active:
            vals = [np.nanmean(v) for key, v in by.items() if k in key and np.isfinite(v).any()]
            out[k] = float(np.median(vals)) if vals else float("nan")
        return out

    def reinit(self, k: int, frame: Frame) -> str:
        """Fresh prior for camera k from this frame against its (not moved) partners."""
        partners = [p for p in self.active if p != k and p not in self.settling]
        cams = [k] + partners
        edges: list[Edge] = []
        if self.use_features:
            edges, _ = feature_edges([m for m in feature_matches([frame], cams, self.cfg) if k in (m.i, m.j)], self.cfg)
        if not edges:
            edges = geometric_edges(frame, cams, [(min(k, p), max(k, p)) for p in partners], self.cfg)
        if not edges:
            return "re-initialization found no overlap; tracking from the previous pose"
        e = max(edges, key=lambda e: e.weight)
        if e.j == k:  # T_ij maps k into partner i
            self.T[k] = self.T[e.i] @ e.T_ij
        else:
            self.T[k] = self.T[e.j] @ se3.inverse(e.T_ij)
        self.prior[k] = self.T[k]
        self.prior_covs[k] = e.cov
        self.L_prior = prior_sqrt_infos(self.prior_covs, len(self.T), self.cfg)
        return f"re-initialized from {e.source} matches with {self.ids[e.i if e.j == k else e.j]} ({int(e.weight)} inliers)"

    def step(self, frame: Frame) -> np.ndarray:
        cfg = self.cfg
        if self.variant == "prior":
            return self.T.copy()
        f = cfg.online_downsample or max(1, frame.depth[0].shape[1] // 320)
        depths, K = downsample(frame.depth, frame.K, f)
        views = dense.prepare(depths, K, cfg.online_samples, self.rng, device=dense.resolve_device(cfg.device))
        t = frame.index
        sc = self.scores(views)
        moved = []
        for k in self.active:
            b = self.baseline.get(k)
            if b is not None and k not in self.settling and np.isfinite(sc[k]) and b > 0.1 and sc[k] < cfg.bump_drop * b:
                moved.append(k)
        if self.ref in moved:  # the gauge moved: relative to it, every other camera did
            moved = [k for k in self.active if k != self.ref]
        for k in moved:
            how = self.reinit(k, frame)
            self.H[k] = 0.0
            self.settling[k] = t
            self.calm[k] = 0
            self.events.append({"frame": t, "camera": self.ids[k], "event": "moved",
                                "detail": f"camera {self.ids[k]} moved at frame {t}: depth agreement {sc[k]:.2f} vs {self.baseline[k]:.2f} usual; {how}"})
        T_prev = self.T.copy()
        free = [k for k in self.active if k != self.ref]
        lam = 0.0 if self.variant == "no_geo" else cfg.lambda_geo
        use_temp = self.variant != "no_temp"
        L_temp = np.zeros_like(self.H)
        for k in free:
            L_temp[k] = np.linalg.cholesky(self.forget * self.H[k] + 1e-9 * np.eye(6)).T
        gates = [cfg.dense_dist_start] * bool(moved) + [cfg.online_dist] * cfg.online_iters
        pairs = ordered_pairs(self.active)
        assoc = None
        for gate in gates:
            assoc = dense.associate(views, self.T, pairs, gate, cfg.depth_sigma0, cfg.depth_sigma2)
            pb = Problem(self.T, free, K, None, assoc, self.prior, self.L_prior, T_prev if use_temp else None, L_temp if use_temp else None,
                         lam=lam, mu=cfg.mu_temp, robust_k=cfg.robust_k)
            self.T = solve(pb, cfg.max_nfev, cfg.solver).T
        if assoc is not None:
            Hf = information(Problem(self.T, free, K, None, assoc, lam=max(lam, 1.0), robust_k=cfg.robust_k))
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
                self.baseline.pop(k, None)
        # Baselines follow slow changes (scene content); a settling camera starts a fresh one once released.
        for k in self.active:
            if k in self.settling or k in moved or not np.isfinite(sc[k]):
                continue
            b = self.baseline.get(k)
            self.baseline[k] = sc[k] if b is None else 0.9 * b + 0.1 * sc[k]
        return self.T.copy()
