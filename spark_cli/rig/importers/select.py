"""Choosing which frames of a recording become the cameras of a virtual rig.

`--frames 0,15,30` (or a range `0:100:15`) names them. `--cams K` picks K well-spread frames that still see
the same surfaces, by greedy farthest-point selection:

1. Candidates: every frame (every s-th if there are more than `max_candidates`).
2. The first camera is the frame whose camera centre is nearest the mean centre (a central view).
3. Pose distance d(i, j) = |c_i - c_j| + w * angle(z_i, z_j): metres of camera-centre offset plus
   w = 0.5 m per radian (config importer.angle_weight) between the viewing directions (optical axes).
4. Overlap(i, j) = min of the two directed visible shares: back-project i's depth (every `step`-th pixel),
   transform into j, and count the points that land inside j's image in front of it and agree with j's
   depth there within max(5 cm, 5 %) (so occluded points do not count); divide by i's valid points.
5. Repeat until K are chosen: among candidates whose overlap with at least one chosen camera is at least
   `min_overlap`, take the one farthest (largest minimum d) from all chosen cameras.

So every chosen camera overlaps at least one other, and the rig spreads as far as overlap allows.
"""

from __future__ import annotations

import numpy as np
import torch
from tqdm import tqdm

from spark_cli.config import ImportConfig
from spark_cli.errors import SparkError
from spark_cli.geometry.projection import backproject, project, transform
from spark_cli.geometry.se3 import inverse
from spark_cli.rig.importers.base import Sequence

_DEFAULTS = ImportConfig()  # the knobs (units, meaning) live in spark_cli/config.py
ANGLE_WEIGHT, DEPTH_TOL, STEP = _DEFAULTS.angle_weight, _DEFAULTS.depth_tol, _DEFAULTS.overlap_step


def parse_frame_list(spec: str, n: int, where=None) -> list[int]:
    """'0,15,30' or 'A:B[:S]' (B exclusive) -> frame positions, each checked against the n frames."""
    spec = spec.strip()
    try:
        if ":" in spec:
            parts = [int(p) if p.strip() else None for p in spec.split(":")]
            if len(parts) > 3:
                raise ValueError
            frames = list(range(n))[slice(*parts)]
            if not frames:
                raise SparkError(f"--frames {spec} selects no frame of the {n}", where)
        else:
            frames = [int(p) for p in spec.split(",") if p.strip()]
    except ValueError:
        raise SparkError(f"--frames must be a list like 0,15,30 or a range A:B:S, got {spec!r}", where) from None
    if not frames:
        raise SparkError("--frames is empty", where)
    for i in frames:
        if not 0 <= i < n:
            raise SparkError(f"frame index {i} out of range (the sequence has {n} frames: 0..{n - 1})", where)
    if len(set(frames)) != len(frames):
        raise SparkError(f"--frames lists a frame twice: {spec}", where)
    return frames


def pose_distance(Ta: np.ndarray, Tb: np.ndarray, angle_weight: float = ANGLE_WEIGHT) -> np.ndarray:
    """|centre offset| + angle_weight * angle between optical axes, broadcast over leading axes."""
    dc = np.linalg.norm(Ta[..., :3, 3] - Tb[..., :3, 3], axis=-1)
    cos = np.clip(np.sum(Ta[..., :3, 2] * Tb[..., :3, 2], axis=-1), -1.0, 1.0)
    return dc + angle_weight * np.arccos(cos)


class OverlapModel:
    """Subsampled depth of the candidate frames, to measure how much of one frame another one sees."""

    def __init__(self, seq: Sequence, cand: list[int], step: int = STEP, tol: float = DEPTH_TOL):
        self.step, self.tol = step, tol
        K = seq.intrinsics.K.copy()
        K[:2] /= step  # pixel (u', v') of the subsampled image is pixel (step u', step v') of the full one
        depth = np.stack([seq.read_depth(i)[::step, ::step] for i in tqdm(cand, desc="overlap: reading depth", unit="frame", leave=False, disable=None)])
        self.depth = torch.from_numpy(depth)  # (C, h, w) metres
        self.K = torch.from_numpy(K).float()
        C = len(cand)
        self.pts = backproject(self.depth, self.K.expand(C, 3, 3))  # (C, h, w, 3) camera frame
        self.valid = self.depth > 0
        self.T = torch.from_numpy(np.stack([seq.frames[i].pose for i in cand])).float()
        self.T_inv = torch.from_numpy(inverse(np.stack([seq.frames[i].pose for i in cand]))).float()

    def visible_share(self, src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
        """Share of frame src[b]'s valid points that frame dst[b] sees (index tensors of equal length B)."""
        B = len(src)
        h, w = self.depth.shape[1:]
        T_dst_src = self.T_inv[dst] @ self.T[src]
        pts = transform(T_dst_src, self.pts[src].reshape(B, -1, 3))
        u, v, z = project(pts, self.K.expand(B, 3, 3))
        ui, vi = torch.round(u).long(), torch.round(v).long()
        inside = (z > 1e-6) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        flat = (vi.clamp(0, h - 1) * w + ui.clamp(0, w - 1))
        d_dst = torch.gather(self.depth[dst].reshape(B, -1), 1, flat)
        ok = inside & (d_dst > 0) & ((z - d_dst).abs() < torch.clamp(0.05 * d_dst, min=self.tol))
        valid = self.valid[src].reshape(B, -1)
        return (ok & valid).sum(1).float() / valid.sum(1).clamp(min=1).float()

    def overlap(self, a: int, others: torch.Tensor) -> np.ndarray:
        """Symmetric overlap (min of both directions) of candidate a with each of `others`."""
        A = torch.full_like(others, a)
        return torch.minimum(self.visible_share(A, others), self.visible_share(others, A)).numpy()


def choose_frames(seq: Sequence, k: int, cfg: ImportConfig | None = None) -> tuple[list[int], np.ndarray]:
    """K frame positions by greedy farthest-point selection among overlapping frames (module docstring).

    Returns the chosen positions (in choice order) and their (K, K) symmetric overlap matrix."""
    cfg = cfg or ImportConfig()
    min_overlap, max_candidates = cfg.min_overlap, max(1, cfg.max_candidates)
    n = len(seq)
    if k < 1 or k > n:
        raise SparkError(f"--cams {k}: the sequence has {n} frames", seq.root)
    stride = max(1, -(-n // max_candidates))
    cand = list(range(0, n, stride))
    if k > len(cand):
        raise SparkError(f"--cams {k}: only {len(cand)} candidate frames", seq.root)
    poses = np.stack([seq.frames[i].pose for i in cand])
    model = OverlapModel(seq, cand, cfg.overlap_step, cfg.depth_tol)
    centres = poses[:, :3, 3]
    first = int(np.argmin(np.linalg.norm(centres - centres.mean(0), axis=1)))
    chosen = [first]
    all_idx = torch.arange(len(cand))
    best_overlap = model.overlap(first, all_idx)  # max overlap of each candidate with any chosen one
    min_dist = pose_distance(poses, poses[first], cfg.angle_weight)
    for _ in tqdm(range(k - 1), desc="choosing cameras", unit="cam", leave=False, disable=None):
        score = np.where(best_overlap >= min_overlap, min_dist, -np.inf)
        score[chosen] = -np.inf
        nxt = int(np.argmax(score))
        if not np.isfinite(score[nxt]):
            raise SparkError(
                f"--cams {k}: only {len(chosen)} frames overlap each other by at least {min_overlap:.0%} (try fewer cameras or a lower --min-overlap)",
                seq.root,
            )
        chosen.append(nxt)
        best_overlap = np.maximum(best_overlap, model.overlap(nxt, all_idx))
        min_dist = np.minimum(min_dist, pose_distance(poses, poses[nxt], cfg.angle_weight))
    sel = torch.tensor(chosen)
    ov = np.stack([model.overlap(a, sel) for a in chosen])
    return [cand[c] for c in chosen], ov
