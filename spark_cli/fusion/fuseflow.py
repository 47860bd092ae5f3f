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
import time
import warnings

import numpy as np
import torch

from spark_cli.config import FuseConfig
from spark_cli.errors import SparkError
from spark_cli.fusion.cloud import FusedCloud
from spark_cli.fusion.confidence import gate, measurement_confidence
from spark_cli.fusion.device import resolve_device, synchronize, tune_malloc
from spark_cli.fusion.overlap import neighbor_pairs, overlap_matrix, pair_tiles, sample_covisibility
from spark_cli.fusion.visibility import classify, tolerance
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
        if self.device.type == "cpu":
            tune_malloc()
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
        self.rays_t = to_tiles(rays, t).transpose(0, 1).contiguous()  # planar (3, N*tiles, t*t)
        self.centre = (t // 2) * t + t // 2  # tile-local index of the sample pixel
        self.cam_code = (KEY_CAM - 1 - torch.arange(N, device=dev, dtype=torch.float32)).view(N, 1, 1)
        self.last_stats: dict = {}
        self.profile = False  # True: synchronize the device between stages so last_stats['seconds'] is exact
        self._associate, self._prepare, self._finish = associate, prepare, finish
        if cfg.free_space not in ("drop", "keep"):
            raise SparkError(f"fuse.free_space must be drop or keep, got {cfg.free_space!r}")
        if cfg.compile not in ("on", "off", "auto"):
            raise SparkError(f"fuse.compile must be on, off or auto, got {cfg.compile!r}")
        self.compiled = cfg.compile == "on"  # 'auto' is decided by FusePipeline (it knows the run length)
        self._compile_checked = False
        if self.compiled:  # fuse each kernel's elementwise ops into one loop (CPU: C++ codegen, 15-35 s once)
            self._associate = torch.compile(associate, dynamic=False)
            self._prepare = torch.compile(prepare, dynamic=False)
            self._finish = torch.compile(finish, dynamic=True)  # the number of points varies per frame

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
                Tw = torch.as_tensor(poses, dtype=torch.float32, device=self.device)
                if not self.compiled or self._compile_checked:
                    return self._fuse(D, rgb, Tw)
                try:  # the first compiled frame builds the kernels; without a working toolchain, run eager
                    out = self._fuse(D, rgb, Tw)
                except Exception as e:  # noqa: BLE001 - torch.compile raises backend-specific errors
                    warnings.warn(f"fuse.compile: torch.compile failed ({type(e).__name__}: {str(e)[:200]}); running eager")
                    self.compiled = False
                    self._associate, self._prepare, self._finish = associate, prepare, finish
                    out = self._fuse(D, rgb, Tw)
                self._compile_checked = True
                return out
        finally:
            if torch.get_num_threads() != prev:
                torch.set_num_threads(prev)

    def _fuse(self, D: torch.Tensor, rgb: torch.Tensor, Tw: torch.Tensor) -> FusedCloud:
        cfg, dev, N, t = self.cfg, self.device, self.N, self.cfg.tile
        TT, tiles = t * t, self.ty * self.tx
        Nt = N * tiles
        padding = (0, self.Wp - self.W, 0, self.Hp - self.H)

        def pad(x):
            return x if padding == (0, 0, 0, 0) else torch.nn.functional.pad(x, padding)

        clock = _StageClock(dev, self.profile)
        # 1-2. Confidence, gate (Eq. 10, 14), look-up tables and tiled back-projection (Eq. 13).
        rgbp = pad(rgb)
        tab, Ds, Cs, Ks, Pc, keep = self._prepare(D, rgbp, self.K, self.cam_code, self.rays_t, cfg, padding, t)
        Dg, tol = tab[:, 0].view(N, self.Hp, self.Wp), tab[:, 1].view(N, self.Hp, self.Wp)
        clock("confidence")
        # 3. Neighbour graph and co-visible tiles.
        depth_s = Ds[:, self.centre].view(N, tiles)
        rays_s = self.rays_t[:, :, self.centre].view(3, N, tiles).transpose(0, 1)
        agree_s, free_s = sample_covisibility(depth_s, rays_s, self.K, Tw, tol.view(N, -1), Dg.view(N, -1), self.sizes, row=self.Wp)
        O = overlap_matrix(agree_s, depth_s)
        pairs = neighbor_pairs(O, cfg.neighbors, cfg.min_overlap)
        clock("tiles+graph")
        z2 = lambda *shape: torch.zeros(shape, device=dev)  # noqa: E731
        acc = {k: z2(Nt, TT) for k in ("agree", "free", "w", "wr", "ww", "best")}
        S_c, S_rgb = z2(3, Nt, TT), z2(3, Nt, TT)
        rows = 0
        if len(pairs):
            tm = pair_tiles(agree_s, free_s, pairs, (self.ty, self.tx)).view(len(pairs), -1)
            # Gate early: source tiles without a single gated pixel (far walls, holes) cost nothing.
            tm &= (Ds > 0).any(1).view(N, tiles)[pairs[:, 0]]
            pidx, tloc = tm.nonzero(as_tuple=True)
            src_tile = pairs[pidx, 0] * tiles + tloc
            rows = len(pidx)
            # Per pair: X_j = A p_i + b (pixel-homogeneous in j), and j's centre in i's frame.
            Ri, ti = Tw[pairs[:, 0], :3, :3], Tw[pairs[:, 0], :3, 3]
            Rj, tj = Tw[pairs[:, 1], :3, :3], Tw[pairs[:, 1], :3, 3]
            Kj = self.K[pairs[:, 1]]
            A = Kj @ Rj.transpose(1, 2) @ Ri
            b = (Kj @ (Rj.transpose(1, 2) @ (ti - tj)[:, :, None]))[:, :, 0]
            c_in_i = (Ri.transpose(1, 2) @ (tj - ti)[:, :, None])[:, :, 0]
            pair_off = pairs[:, 1] * (self.Hp * self.Wp)
            pair_wh = self.sizes[pairs[:, 1]]
            chunk = max(1, cfg.chunk_tiles)
            for s0 in range(0, rows, chunk):  # bounded memory; not a loop over points
                st, pi = src_tile[s0 : s0 + chunk], pidx[s0 : s0 + chunk]
                n = len(st)
                if self.compiled and n < chunk:  # one static shape for the compiled kernel: pad with empty rows
                    st = torch.cat([st, st.new_zeros(chunk - n)])
                    pi = torch.cat([pi, pi.new_zeros(chunk - n)])
                valid_row = torch.arange(len(st), device=dev) < n
                out = self._associate(
                    Pc, Ds, st, valid_row, A[pi], b[pi], pair_wh[pi], pair_off[pi], c_in_i[pi], tab, self.Wp
                )
                for name, val in zip(("agree", "free", "w", "wr", "ww"), out[:5]):
                    acc[name].index_add_(0, st, val)
                S_c.index_add_(1, st, out[5])
                S_rgb.index_add_(1, st, out[6])
                with warnings.catch_warnings():  # "index_reduce is in beta": the amax reduction is what we need
                    warnings.simplefilter("ignore", UserWarning)
                    acc["best"].index_reduce_(0, st, out[7], "amax")
        clock("association")
        # 5. Owners (highest key among the agreeing views) and their fused attributes (Eq. 15-16).
        own = (Ds > 0) & (Ks > acc["best"])
        if cfg.free_space == "drop":
            own &= acc["free"] <= acc["agree"]
        sel = own.reshape(-1).nonzero().squeeze(1)
        rgb_s = to_tiles(rgbp, t).transpose(0, 1)
        p, col, conf, views = self._finish(sel, Pc, Cs, acc["w"], acc["wr"], acc["ww"], acc["agree"], S_c, S_rgb, rgb_s)
        # Camera -> world: points are camera-major (tiles are), one small matmul per camera.
        counts = own.view(N, -1).sum(1).tolist()
        pw = torch.cat([q @ Tw[i, :3, :3].T + Tw[i, :3, 3] for i, q in enumerate(torch.split(p, counts))]) if len(p) else p
        clock("fusion+output")
        views_np = views.clamp_(max=255).to(torch.uint8).cpu().numpy()
        self.last_stats = {
            "valid": int((D > 0).sum()),
            "gated": int(keep.sum()),
            "pairs": int(len(pairs)) // 2,
            "tiles_associated": int(rows),
            "points": int(len(sel)),
            "mean_views": float(views_np.mean()) if len(views_np) else 0.0,
            "seconds": clock.times,
        }
        cloud = FusedCloud(
            pw.cpu().numpy().astype(np.float32, copy=False),
            col.round_().clamp_(0, 255).to(torch.uint8).cpu().numpy(),
            conf.cpu().numpy().astype(np.float32, copy=False),
            views_np,
        )
        return voxel_mean(cloud, cfg.voxel)


class _StageClock:
    """Seconds per stage of one frame (perf_counter; GPU synchronized only when profiling)."""

    def __init__(self, device, sync: bool):
        self.device, self.sync, self.times = device, sync, {}
        self.t = time.perf_counter()

    def __call__(self, name: str) -> None:
        if self.sync:
            synchronize(self.device)
        now = time.perf_counter()
        self.times[name] = now - self.t
        self.t = now


def prepare(D, rgbp, K, cam_code, rays_t, cfg: FuseConfig, padding: tuple, t: int):
    """Per-pixel work before the association, for depth D (N,H,W) m and colour rgbp (N,3,Hp,Wp) uint8 (padded):
    confidence and gate (Eq. 10, 14), the target table tab (N*Hp*Wp, 4): gated depth, tolerance, ownership key
    and RGB packed as r * 65536 + g * 256 + b (exact in float32: < 2^24) of every padded pixel - one row per
    pixel, so that a lookup in the association touches one cache line instead of six scattered ones - and the
    source side in tiles: depth, confidence, key (Nt,TT) and camera-frame points P = ray * depth (3,Nt,TT)."""
    C, slope = measurement_confidence(D, K, cfg)
    keep = gate(C, cfg)
    if cfg.max_depth > 0:
        keep &= D <= cfg.max_depth
    pad = (lambda x: x) if padding == (0, 0, 0, 0) else (lambda x: torch.nn.functional.pad(x, padding))
    Dg = pad(D * keep)
    Cg = pad(C * keep)
    key = (torch.round(Cg * KEY_Q) * KEY_CAM + cam_code) * (Dg > 0)  # ownership key, 0 = no point
    tol = pad(tolerance(D, slope, cfg))
    Ds = to_tiles(Dg[:, None], t)[:, 0]
    Cs = to_tiles(Cg[:, None], t)[:, 0]
    Ks = to_tiles(key[:, None], t)[:, 0]
    rgb_f = rgbp.to(torch.float32)
    col = rgb_f[:, 0] * 65536.0 + rgb_f[:, 1] * 256.0 + rgb_f[:, 2]
    tab = torch.stack([Dg.reshape(-1), tol.reshape(-1), key.reshape(-1), col.reshape(-1)], 1)
    return tab, Ds, Cs, Ks, rays_t * Ds, keep


def finish(sel, Pc, Cs, S_w, S_wr, S_ww, n_agree, S_c, S_rgb, rgb_s):
    """Fused attributes of the owner pixels `sel` (flat tile-pixel indices), Eq. 15-16, in the source frame.

    Eq. 16: sum_j w_j P_j with P_j = rho_j p + (1 - rho_j) c_j, accumulated as p sum(w rho) + sum(w (1 - rho) c).
    Returns points (M,3), colours (M,3) float, confidence (M,) = sum_j w_j C_j / sum_j w_j, views (M,).
    """

    def g(x):
        return x.reshape(-1).take(sel)

    def gp(x):
        return torch.stack([x[c].reshape(-1).take(sel) for c in range(3)], 1)

    ci = g(Cs)
    wsum = ci + g(S_w)
    p = (gp(Pc) * (ci + g(S_wr))[:, None] + gp(S_c)) / wsum[:, None]
    col = (gp(rgb_s).to(torch.float32) * ci[:, None] + gp(S_rgb)) / wsum[:, None]
    conf = (ci * ci + g(S_ww)) / wsum
    return p, col, conf, 1 + g(n_agree)


def associate(Pc, Ds, tiles, valid_row, A, b, wh, offset, centre, tab, row: int):
    """Association of r source tiles with their target cameras (one target per tile), Eq. 11-12 and 15.

    Pc (3,Nt,TT) source points in their camera frame and Ds (Nt,TT) their depth (0 = no point), of which rows
    `tiles` (r,) are associated (valid_row (r,): False = padding row); A (r,3,3) / b (r,3):
    source frame -> pixel-homogeneous target coordinates, wh (r,2) target width/height, offset (r,) start of the
    target camera in the flat table, centre (r,3) target centre in the source frame; tab (N*Hp*Wp, 4): gated depth,
    tolerance, ownership key and RGB packed as r * 65536 + g * 256 + b of every target pixel.
    Returns per source pixel: agree, free (0/1), w = C_j V_j, w * rho, w^2, w (1 - rho) centre (3,r,TT),
    w * colour (3,r,TT), and the agreeing target's ownership key (0 if none). rho = d / z puts j's observation
    on j's ray through the point at the depth d that j measured: P_j = c_j + rho (p - c_j).
    """
    P = Pc[:, tiles]
    src_depth = Ds[tiles] * valid_row[:, None]
    X = [A[:, c, 0:1] * P[0] + A[:, c, 1:2] * P[1] + A[:, c, 2:3] * P[2] + b[:, c : c + 1] for c in range(3)]
    z = X[2]
    inv = 1.0 / z
    u = torch.floor(X[0] * inv + 0.5)
    v = torch.floor(X[1] * inv + 0.5)
    ok = (z > 1e-6) & (u >= 0) & (v >= 0) & (u < wh[:, 0:1]) & (v < wh[:, 1:2]) & (src_depth > 0)
    idx = torch.where(ok, v * row + u, torch.zeros_like(u)).to(torch.int64) + offset[:, None]
    g = tab[idx]  # (r, TT, 4): depth, tolerance, key, packed colour of the target pixel
    d = g[..., 0]
    _, agree, free = classify(z, d, g[..., 1], ok)
    kj = g[..., 2] * agree
    w = torch.floor(kj * (1.0 / KEY_CAM)) * (1.0 / KEY_Q)  # C_j * V_j (Eq. 15 numerator)
    wr = w * d * inv.clamp(min=0.0, max=1e6)
    sc = (w - wr)[None] * centre.T[:, :, None]
    c = g[..., 3]
    r = torch.floor(c * (1.0 / 65536.0))
    gg = torch.floor((c - r * 65536.0) * (1.0 / 256.0))
    rgb = torch.stack([r, gg, c - r * 65536.0 - gg * 256.0]) * w[None]
    return agree.to(torch.float32), free.to(torch.float32), w, wr, w * w, sc, rgb, kj
