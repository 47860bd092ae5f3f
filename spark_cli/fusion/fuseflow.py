"""FUSE-Flow: stateless per-frame multi-view fusion (Section III.3, Eq. 9-16), all dense work in torch.

Per frame, for N cameras at once:
  1. measurement confidence C (Eq. 10, confidence.py) and gate C > tau (Eq. 14);
  2. back-projection of every gated pixel (Eq. 13), laid out in 16x16-pixel tiles;
  3. neighbour graph (overlap.py): each camera pairs with its k most-overlapping cameras, and only the tiles
     that the pair sees in common are associated - cost O(k * N * pixels);
  4. association + visibility (visibility.py, Eq. 11-12): every point of camera i is projected into each
     neighbour j and compared with j's measured depth: agree (same surface: V_j = 1), occluded (V_j = 0) or
     free space (j looks through the point: evidence against it);
  5. fusion (Eq. 15-16): a point's position and colour are the C*V-weighted mean of its own and its agreeing
     observations; each observation of j is taken on j's ray through the point, at j's measured depth.
     Each surface point is emitted once, by its owner: the view with the highest C among the agreeing ones
     (ties broken by camera index) - all other views that agree defer to it. A point that more neighbours see
     as free space than agree with it is dropped (flying pixels, misaligned layers; cfg.free_space).
Nothing is carried between frames.
"""

from __future__ import annotations

import math
import os
import warnings

import numpy as np
import torch

from spark_cli.config import FuseConfig
from spark_cli.errors import SparkError
from spark_cli.fusion.cloud import FusedCloud
from spark_cli.fusion.confidence import measurement_confidence
from spark_cli.fusion.device import resolve_device
from spark_cli.fusion.overlap import neighbor_pairs, overlap_matrix, pair_tiles, sample_covisibility
from spark_cli.fusion.visibility import classify, pixel_lookup, tolerance
from spark_cli.rig.format import CameraSpec

KEY_Q = 2**14  # confidence quantization of the ownership key
KEY_CAM = 256  # key = round(C * KEY_Q) * KEY_CAM + (KEY_CAM - 1 - cam): exact in float32 (< 2^24)


def to_tiles(x: torch.Tensor, t: int) -> torch.Tensor:
    """(N, C, Hp, Wp) -> (N * Hp/t * Wp/t, C, t*t): tile-major, so a tile is one contiguous row."""
    N, C, Hp, Wp = x.shape
    ty, tx = Hp // t, Wp // t
    return x.reshape(N, C, ty, t, tx, t).permute(0, 2, 4, 1, 3, 5).reshape(N * ty * tx, C, t * t)


def voxel_mean(cloud: FusedCloud, voxel: float) -> FusedCloud:
    """Average points (and attributes) that fall into the same voxel of size `voxel` metres."""
    if voxel <= 0 or len(cloud) == 0:
        return cloud
    p = torch.from_numpy(cloud.points)
    keys = torch.floor(p / voxel).to(torch.int64)
    _, inv, counts = torch.unique(keys, dim=0, return_inverse=True, return_counts=True)
    M = len(counts)

    def mean(x):
        x = torch.as_tensor(x, dtype=torch.float32).reshape(len(p), -1)
        return (torch.zeros((M, x.shape[1])).index_add_(0, inv, x) / counts[:, None]).squeeze(1)

    views = torch.zeros(M, dtype=torch.int64).scatter_reduce_(0, inv, torch.as_tensor(cloud.views, dtype=torch.int64), "amax")
    return FusedCloud(
        mean(cloud.points).numpy(),
        mean(cloud.colors).round().clamp(0, 255).to(torch.uint8).numpy(),
        mean(cloud.confidence).numpy(),
        views.clamp(max=255).to(torch.uint8).numpy(),
    )


class FuseFlow:
    """Fuses the N depth maps of a frame into one point cloud; `fuse_frame` is the only verb."""

    def __init__(self, cfg: FuseConfig, cameras: list[CameraSpec], device: str = "auto"):
        self.cfg = cfg
        self.cameras = list(cameras)
        self.device = resolve_device(device if device not in (None, "auto") else cfg.device)
        # CPU threads for the dense work: by default all cores but one, which stays free for the reader's
        # image decoding and the PLY writer (on a 2-core machine: 1; two compute threads that fight the
        # I/O threads for the cores make every op wait for the slower one).
        self.threads = cfg.threads if cfg.threads > 0 else max(1, (os.cpu_count() or 2) - 1)
        N = len(self.cameras)
        if not 1 <= N <= KEY_CAM:
            raise SparkError(f"FUSE-Flow handles 1..{KEY_CAM} cameras, got {N}")
        if cfg.tile < 2:
            raise SparkError(f"fuse.tile must be >= 2 pixels, got {cfg.tile}")
        t = cfg.tile
        self.N = N
        self.H = max(c.height for c in self.cameras)
        self.W = max(c.width for c in self.cameras)
        self.ty, self.tx = math.ceil(self.H / t), math.ceil(self.W / t)
        self.Hp, self.Wp = self.ty * t, self.tx * t
        dev = self.device
        self.K = torch.tensor(np.stack([c.intrinsics.K for c in self.cameras]), dtype=torch.float32, device=dev)
        self.sizes = torch.tensor([[c.width, c.height] for c in self.cameras], dtype=torch.float32, device=dev)
        # Unit-depth rays of every padded pixel, tiled: P_cam = ray * depth (Eq. 13).
        v, u = torch.meshgrid(torch.arange(self.Hp, device=dev, dtype=torch.float32), torch.arange(self.Wp, device=dev, dtype=torch.float32), indexing="ij")
        fx, fy = self.K[:, 0, 0, None, None], self.K[:, 1, 1, None, None]
        cx, cy = self.K[:, 0, 2, None, None], self.K[:, 1, 2, None, None]
        rays = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones((N, self.Hp, self.Wp), device=dev)], dim=1)
        self.rays_t = to_tiles(rays, t)  # (N*tiles, 3, t*t)
        self.centre = (t // 2) * t + t // 2  # tile-local index of the sample pixel
        self.cam_code = (KEY_CAM - 1 - torch.arange(N, device=dev, dtype=torch.float32)).view(N, 1, 1)
        self.last_stats: dict = {}

    def _stack(self, frame) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth (N,H,W) float32 and colour (N,3,H,W) uint8 on the device, zero-padded to the largest camera."""
        N, H, W, dev = self.N, self.H, self.W, self.device
        if len(frame.depth) != N:
            raise SparkError(f"frame {frame.index} has {len(frame.depth)} cameras, FuseFlow was built for {N}")
        same = all(d.shape == (H, W) for d in frame.depth)
        if same:
            D = torch.from_numpy(np.stack(frame.depth).astype(np.float32, copy=False)).to(dev)
        else:
            D = torch.zeros((N, H, W), dtype=torch.float32, device=dev)
            for i, d in enumerate(frame.depth):  # per camera, not per pixel
                D[i, : d.shape[0], : d.shape[1]] = torch.from_numpy(d).to(dev)
        rgb = torch.zeros((N, 3, H, W), dtype=torch.uint8, device=dev)
        if frame.color is not None and all(c is not None for c in frame.color):
            if same and all(c.shape[:2] == (H, W) for c in frame.color):
                rgb = torch.from_numpy(np.stack(frame.color)).to(dev).permute(0, 3, 1, 2)
            else:
                for i, c in enumerate(frame.color):
                    rgb[i, :, : c.shape[0], : c.shape[1]] = torch.from_numpy(c).to(dev).permute(2, 0, 1)
        return D, rgb

    def fuse_frame(self, frame, poses: np.ndarray) -> FusedCloud:
        """Fuse one Frame with camera-to-world poses (N,4,4) into a FusedCloud (world frame)."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (self.N, 4, 4) or not np.all(np.isfinite(poses)):
            raise SparkError(f"poses must be finite ({self.N},4,4) T_world_cam, got shape {poses.shape}")
        prev = torch.get_num_threads()
        if self.device.type == "cpu" and prev != self.threads:
            torch.set_num_threads(self.threads)
        try:
            with torch.inference_mode():
                D, rgb = self._stack(frame)
                return self._fuse(D, rgb, torch.as_tensor(poses, dtype=torch.float32, device=self.device))
        finally:
            if torch.get_num_threads() != prev:
                torch.set_num_threads(prev)

    def _fuse(self, D: torch.Tensor, rgb: torch.Tensor, Tw: torch.Tensor) -> FusedCloud:
        cfg, dev, N, t = self.cfg, self.device, self.N, self.cfg.tile
        TT, tiles = t * t, self.ty * self.tx
        pad = (0, self.Wp - self.W, 0, self.Hp - self.H)
        # 1. Confidence and gate (Eq. 10, 14).
        C, slope = measurement_confidence(D, self.K, cfg)
        keep = C > cfg.tau
        if cfg.max_depth > 0:
            keep &= D <= cfg.max_depth
        Dg = D * keep
        Cg = C * keep
        key = (torch.round(Cg * KEY_Q) * KEY_CAM + self.cam_code) * keep
        tol = tolerance(Dg, slope, cfg)
        Dp, Tp, Kp, Cp = (torch.nn.functional.pad(x, pad) for x in (Dg, tol, key, Cg))
        rgbp = torch.nn.functional.pad(rgb, pad)
        # Target look-up tables (flat over cameras and padded pixels).
        D_tab, tol_tab, key_tab = Dp.reshape(-1), Tp.reshape(-1), Kp.reshape(-1)
        col_tab = rgbp.permute(1, 0, 2, 3).reshape(3, -1)
        # 2. Source side in tiles: gated depth, confidence, key, colour; camera-frame points (Eq. 13).
        src = to_tiles(torch.cat([Dp[:, None], Cp[:, None], Kp[:, None], rgbp.to(torch.float32)], dim=1), t)
        Ds, Cs, Ks, RGBs = src[:, 0], src[:, 1], src[:, 2], src[:, 3:6]
        Pc = self.rays_t * Ds[:, None]  # (Nt, 3, TT)
        # 3. Neighbour graph and co-visible tiles.
        depth_s = Ds[:, self.centre].view(N, tiles)
        rays_s = self.rays_t[:, :, self.centre].view(N, tiles, 3).permute(0, 2, 1)
        agree_s, free_s = sample_covisibility(depth_s, rays_s, self.K, Tw, Tp.view(N, -1), Dp.view(N, -1), self.sizes, row=self.Wp)
        O = overlap_matrix(agree_s, depth_s)
        pairs = neighbor_pairs(O, cfg.neighbors, cfg.min_overlap)
        Nt = N * tiles
        n_agree = torch.zeros((Nt, TT), device=dev)
        n_free = torch.zeros((Nt, TT), device=dev)
        S_w = torch.zeros((Nt, TT), device=dev)
        S_wr = torch.zeros((Nt, TT), device=dev)
        S_ww = torch.zeros((Nt, TT), device=dev)
        S_c = torch.zeros((Nt, 3, TT), device=dev)
        S_rgb = torch.zeros((Nt, 3, TT), device=dev)
        best = torch.zeros((Nt, TT), device=dev)
        rows = 0
        if len(pairs):
            tm = pair_tiles(agree_s, free_s, pairs, (self.ty, self.tx)).view(len(pairs), -1)
            pidx, tloc = tm.nonzero(as_tuple=True)
            src_tile = pairs[pidx, 0] * tiles + tloc
            tgt = pairs[pidx, 1]
            rows = len(pidx)
            # Per pair: X_j = A p_i + b (pixel-homogeneous in j), and j's centre in i's frame.
            Ri, ti = Tw[pairs[:, 0], :3, :3], Tw[pairs[:, 0], :3, 3]
            Rj, tj = Tw[pairs[:, 1], :3, :3], Tw[pairs[:, 1], :3, 3]
            Kj = self.K[pairs[:, 1]]
            A = Kj @ Rj.transpose(1, 2) @ Ri
            b = (Kj @ (Rj.transpose(1, 2) @ (ti - tj)[:, :, None]))
            c_in_i = (Ri.transpose(1, 2) @ (tj - ti)[:, :, None])[:, :, 0]
            plane = self.Hp * self.Wp
            for s0 in range(0, rows, max(1, cfg.chunk_tiles)):  # bounded memory; not a loop over points
                sl = slice(s0, s0 + cfg.chunk_tiles)
                st, pi, j = src_tile[sl], pidx[sl], tgt[sl]
                X = torch.baddbmm(b[pi], A[pi], Pc.index_select(0, st))
                W_j, H_j = self.sizes[j, 0:1], self.sizes[j, 1:2]
                idx, z, ok = pixel_lookup(X, W_j, H_j, Ds.index_select(0, st) > 0, row=self.Wp)
                idx += (j * plane)[:, None]
                d = D_tab.take(idx)
                _, agree, free = classify(z, d, tol_tab.take(idx), ok)
                kj = key_tab.take(idx) * agree
                w = torch.floor(kj * (1.0 / KEY_CAM)) * (1.0 / KEY_Q)  # C_j * V_j (Eq. 15 numerator)
                wr = w * d / z.clamp(min=1e-6)
                n_agree.index_add_(0, st, agree.to(torch.float32))
                n_free.index_add_(0, st, free.to(torch.float32))
                S_w.index_add_(0, st, w)
                S_wr.index_add_(0, st, wr)
                S_ww.index_add_(0, st, w * w)
                S_c.index_add_(0, st, (w - wr)[:, None, :] * c_in_i[pi][:, :, None])
                cj = torch.stack([col_tab[ch].take(idx) for ch in range(3)], dim=1).to(torch.float32)
                S_rgb.index_add_(0, st, cj * w[:, None, :])
                with warnings.catch_warnings():  # "index_reduce is in beta": the amax reduction is what we need
                    warnings.simplefilter("ignore", UserWarning)
                    best.index_reduce_(0, st, kj, "amax")
        # 5. Owners and fused attributes (Eq. 15-16).
        own = (Ds > 0) & (Ks > best)
        if cfg.free_space == "drop":
            own &= n_free <= n_agree
        Wsum = (Cs + S_w).clamp(min=1e-12)
        Pf = (Pc * (Cs + S_wr)[:, None] + S_c) / Wsum[:, None]
        col = (RGBs * Cs[:, None] + S_rgb) / Wsum[:, None]
        conf = (Cs * Cs + S_ww) / Wsum
        # Camera -> world, batched per camera.
        Pf = Pf.view(N, tiles, 3, TT).permute(0, 2, 1, 3).reshape(N, 3, tiles * TT)
        Pw = (Tw[:, :3, :3] @ Pf + Tw[:, :3, 3:4]).view(N, 3, tiles, TT).permute(0, 2, 1, 3).reshape(Nt, 3, TT)
        sel = own.reshape(-1).nonzero().squeeze(1)
        tile_of, pix = sel // TT, sel % TT

        def gather(x):  # (Nt, C, TT) -> (M, C)
            base = tile_of * (x.shape[1] * TT) + pix
            return torch.stack([x.reshape(-1).take(base + ch * TT) for ch in range(x.shape[1])], dim=1)

        pts = gather(Pw).cpu().numpy()
        colors = gather(col).round_().clamp_(0, 255).to(torch.uint8).cpu().numpy()
        confidence = conf.reshape(-1).take(sel).cpu().numpy()
        views = (1 + n_agree.reshape(-1).take(sel)).clamp_(max=255).to(torch.uint8).cpu().numpy()
        self.last_stats = {
            "valid": int((D > 0).sum()),
            "gated": int(keep.sum()),
            "pairs": int(len(pairs)) // 2,
            "tiles_associated": int(rows),
            "tiles_total": int(Nt * max(1, min(cfg.neighbors, N - 1))),
            "points": int(len(sel)),
            "mean_views": float(views.mean()) if len(views) else 0.0,
        }
        cloud = FusedCloud(pts.astype(np.float32, copy=False), colors, confidence.astype(np.float32, copy=False), views)
        return voxel_mean(cloud, cfg.voxel)
