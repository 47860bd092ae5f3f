"""FUSE-Flow: stateless per-frame multi-view fusion (Section III.3, Eq. 9-16), all dense work in torch.

Per frame, for N cameras at once:
  1. depth estimate D^r (the largest window the sensor model explains) and measurement confidence C (Eq. 10, 13,
     confidence.py), gate C > tau (Eq. 14), written into three tile-major int32 tables (gated D^r's float bits;
     ownership confidence and association tolerance; D^r's standard error and colour: visibility.table_words);
  2. back-projection (Eq. 13) is done where a point is needed, from its pixel and depth (X = d K^-1 [u v 1]);
  3. neighbour graph (overlap.py): each camera pairs with its k most-overlapping cameras, and only the tiles
     that the pair sees in common are associated - cost O(k * N * pixels);
  4. association + visibility (visibility.py, Eq. 11-12): every point of camera i is projected into each
     neighbour j and compared with j's measured depth: agree (same surface: V_j = 1), occluded (V_j = 0) or
     free space (j looks through the point: evidence against it);
  5. fusion (Eq. 15-16): a point's position is the mean of its own and its agreeing observations weighted by C*V
     times the inverse variance of each depth, its colour the C*V-weighted mean; j's observation is j's pixel
     that p projects to, back-projected with j's depth there.
     Each surface point is emitted once, by its owner: the view with the highest C among the agreeing ones
     (ties broken by camera index) - all other views that agree defer to it. A point that more neighbours see
     as free space than agree with it is dropped (flying pixels, misaligned layers; cfg.free_space).
Nothing is carried between frames.
"""

from __future__ import annotations

import math
import os
import sys
import time
import warnings

import numpy as np
import torch
import torch.nn.functional as F

from spark_cli.config import FuseConfig
from spark_cli.errors import SparkError
from spark_cli.fusion.cloud import FusedCloud
from spark_cli.fusion.confidence import border_distance, box_sums, estimate_from_sums, gate, margin, pad_depth, window_sums
from spark_cli.fusion.device import release_gil_in_kernels, resolve_device, synchronize, tune_malloc
from spark_cli.fusion.overlap import all_pairs, neighbor_pairs, overlap_matrix, pair_covisibility, pair_tiles, pair_transforms, seen_by
from spark_cli.fusion.visibility import classify, pack_tolerance, pair_project, project_pixels, table_words, tile_index, tolerance, word_inverse_variance, word_tolerance
from spark_cli.rig.format import CameraSpec

KEY_Q = 2**14  # confidence quantization of the ownership key
KEY_CAM = 256  # cameras at most; ownership key = (ceil(C * KEY_Q), KEY_CAM - 1 - cam) in lexicographic order
ACC = 9  # accumulated channels per source pixel: counts, C_j, w, w P_j (3), C_j r, C_j g, C_j b (associate), one tensor each
HIGHER, FREE = 65536.0, 256.0  # counts = agree + FREE * free + HIGHER * (agreeing views with a higher key)


def to_tiles(x: torch.Tensor, t: int) -> torch.Tensor:
    """(N, Hp, Wp, ...) -> (N * Hp/t * Wp/t * t*t, ...): tile-major, so that a tile is one contiguous run."""
    N, Hp, Wp = x.shape[:3]
    rest = x.shape[3:]
    ty, tx = Hp // t, Wp // t
    x = x.reshape(N, ty, t, tx, t, *rest).permute(0, 1, 3, 2, 4, *range(5, 5 + len(rest)))
    return x.reshape(N * ty * tx * t * t, *rest)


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
        self.threads = cfg.threads if cfg.threads > 0 else auto_threads()
        if self.device.type == "cpu":
            tune_malloc()
        N = len(self.cameras)
        if not 1 <= N <= KEY_CAM:
            raise SparkError(f"FUSE-Flow handles 1..{KEY_CAM} cameras, got {N}")
        if cfg.tile < 2 or cfg.tile & (cfg.tile - 1):
            raise SparkError(f"fuse.tile must be a power of two >= 2 pixels, got {cfg.tile}")
        if cfg.filter_radius < 1:
            raise SparkError(f"fuse.filter_radius must be >= 1 pixel, got {cfg.filter_radius}")
        if cfg.free_space not in ("drop", "keep"):
            raise SparkError(f"fuse.free_space must be drop or keep, got {cfg.free_space!r}")
        if cfg.compile not in ("on", "off", "auto"):
            raise SparkError(f"fuse.compile must be on, off or auto, got {cfg.compile!r}")
        t, dev = cfg.tile, self.device
        self.N, self.t, self.TT = N, t, t * t
        self.H = max(c.height for c in self.cameras)
        self.W = max(c.width for c in self.cameras)
        self.ty, self.tx = math.ceil(self.H / t), math.ceil(self.W / t)
        self.tiles = self.ty * self.tx
        self.Hp, self.Wp = self.ty * t, self.tx * t
        self.K = torch.tensor(np.stack([c.intrinsics.K for c in self.cameras]), dtype=torch.float32, device=dev)
        self.Kinv = torch.linalg.inv(self.K)
        intr = torch.stack([self.K[:, 0, 0], self.K[:, 1, 1], self.K[:, 0, 2], self.K[:, 1, 2]], 1)  # fx fy cx cy
        self.fx, self.fy = self.K[:, 0, 0].view(N, 1, 1), self.K[:, 1, 1].view(N, 1, 1)
        self.sizes = torch.tensor([[c.width, c.height] for c in self.cameras], dtype=torch.float32, device=dev)
        self.same_size = all((c.height, c.width) == (self.H, self.W) for c in self.cameras)
        # Distance of every pixel of the padded grid (and a 1-pixel margin) to its camera's image border.
        self.bdist = border_distance(self.sizes, self.Hp, self.Wp)
        self.border = margin(cfg)
        # The tile centres' pixels (u, v) (the overlap graph's samples), (2, tiles).
        self.centre = (t // 2) * t + t // 2
        vc = (torch.arange(self.ty, device=dev, dtype=torch.float32) * t + t // 2).repeat_interleave(self.tx)
        uc = (torch.arange(self.tx, device=dev, dtype=torch.float32) * t + t // 2).repeat(self.ty)
        self.uv_s = torch.stack([uc, vc])
        # Which tiles a pair associates: 2x2 samples per tile, at a quarter of the tile from its corners (tile-local
        # pixel index, pixels (2, tiles, 4)).
        q = [t // 4, t - 1 - t // 4]
        self.quarter_loc = torch.tensor([dv * t + du for dv in q for du in q], device=dev)
        self.quarter_uv = torch.stack([torch.stack([uc - t // 2 + du, vc - t // 2 + dv]) for dv in q for du in q], 2)
        # The overlap estimate's samples: every s-th tile row and column, ~100 or more per camera (VGA: s = 3).
        tid = torch.arange(self.tiles, device=dev)
        s = max(1, int(math.sqrt(self.tiles / 100)))
        self.coarse = (((tid // self.tx) % s == 0) & ((tid % self.tx) % s == 0)).nonzero().squeeze(1)
        self.all_pairs = all_pairs(N, dev)
        # Every tile's first pixel (u, v), the ray (x/z, y/z) through it and 1/fx, 1/fy (finish); pixel offsets
        # (u, v) inside a tile, (2, t*t).
        org = torch.stack([tid % self.tx, tid // self.tx], 1).to(torch.float32) * t
        self.tile_org = org.repeat(N, 1)
        f = intr.repeat_interleave(self.tiles, 0)  # (N*tiles, 4) fx fy cx cy
        u0, v0 = self.tile_org[:, 0], self.tile_org[:, 1]
        # Per camera and tile: the camera-frame ray (x/z, y/z, 1) through the tile's first pixel, (N, tiles, 3), and
        # the steps of a pixel column and row, 1/fx and 1/fy (N, 1, 1) (finish's geometry, rotated per frame).
        self.tile_ray = torch.stack([(u0 - f[:, 2]) / f[:, 0], (v0 - f[:, 3]) / f[:, 1], torch.ones_like(u0)], 1).view(N, self.tiles, 3)
        self.inv_f = (1 / intr[:, :2]).view(N, 1, 2)
        lt = torch.arange(self.TT, device=dev)
        self.luv = torch.stack([lt % t, lt // t]).to(torch.float32)
        self.last_stats: dict = {}
        self.profile = False  # True: synchronize the device between stages so last_stats['seconds'] is exact
        self.compiled = cfg.compile == "on"  # 'auto' is decided by FusePipeline (it knows the run length)
        self._compile_checked = False
        self._kernels(self.compiled)

    def _kernels(self, compiled: bool) -> None:
        """Eager functions, or each compiled into fused loops (CPU: C++ codegen, 15-35 s once per process)."""
        kernels = (box_sums, window_sums, prepare, tabulate, seen_by, accumulate, finish, compact)
        k = [compiled_kernel(k) for k in kernels] if compiled else kernels
        self._box, self._sums, self._prepare, self._tabulate, self._seen, self._accumulate, self._finish, self._compact = k

    def _stack(self, frame) -> tuple[torch.Tensor, torch.Tensor]:
        """Depth (N, Hp+2B, Wp+2B) float32 (pad_depth, B = margin(cfg)) and colour (N, Hp, Wp) int32 (r + 256 g + 65536 b) on the
        device, padded."""
        N, H, W, Hp, Wp, dev = self.N, self.H, self.W, self.Hp, self.Wp, self.device
        if len(frame.depth) != N:
            raise SparkError(f"frame {frame.index} has {len(frame.depth)} cameras, FuseFlow was built for {N}")
        B = self.border
        if self.same_size and all(d.shape == (H, W) for d in frame.depth) and dev.type == "cpu":
            # Each map copied once into the padded array, only the border zeroed (a stack then a pad wrote the
            # frame twice: 2.5-3.5 ms against 0.8 ms at 8 x VGA, the same array).
            Dp = torch.empty((N, Hp + 2 * B, Wp + 2 * B), dtype=torch.float32)  # torch's allocation: aligned for the kernels
            a = Dp.numpy()
            a[:, :B], a[:, H + B :], a[:, :, :B], a[:, :, W + B :] = 0.0, 0.0, 0.0, 0.0
            for i, d in enumerate(frame.depth):  # per camera, not per pixel
                a[i, B : H + B, B : W + B] = d
        elif self.same_size and all(d.shape == (H, W) for d in frame.depth):
            D = torch.from_numpy(np.stack(frame.depth).astype(np.float32, copy=False)).to(dev)
            Dp = pad_depth(D, Hp, Wp, B)
        else:
            Dp = torch.zeros((N, Hp + 2 * B, Wp + 2 * B), dtype=torch.float32, device=dev)
            for i, d in enumerate(frame.depth):  # per camera, not per pixel
                h, w = d.shape
                Dp[i, B : h + B, B : w + B] = torch.from_numpy(d.astype(np.float32, copy=False)).to(dev)
        # Colour as one int32 per pixel, r + 256 g + 65536 b. Little-endian host, same-size uint8 images: the RGB
        # bytes read as int32 at a 3-byte stride, masked to 24 bits (one pass, 4x faster than a strided byte copy
        # into RGB0).
        col = frame.color
        if sys.byteorder == "little" and col is not None and all(c is not None and c.shape == (H, W, 3) and c.dtype == np.uint8 for c in col) and self.same_size:
            # Per camera, straight from its image into the tensor (no stacked copy of the frame first: 7.4 MB at
            # 8 x VGA); a camera's last pixel on its own, since its 4-byte read would pass the image's end.
            packed = torch.empty((N, H, W), dtype=torch.int32)
            flat = packed.numpy().reshape(N, H * W)
            for i, c in enumerate(col):  # per camera, not per pixel
                c = np.ascontiguousarray(c)
                np.bitwise_and(np.ndarray((H * W - 1,), "<i4", buffer=c, strides=(3,)), 0xFFFFFF, out=flat[i, :-1])
                flat[i, -1] = int(c[-1, -1, 0]) + 256 * int(c[-1, -1, 1]) + 65536 * int(c[-1, -1, 2])
            return Dp, F.pad(packed, (0, Wp - W, 0, Hp - H)).to(dev) if (Hp, Wp) != (H, W) else packed.to(dev)
        # Otherwise RGB0 bytes read as one int32 per pixel (a byte copy, not per-pixel arithmetic on interleaved bytes).
        rgb0 = torch.zeros((N, Hp, Wp, 4), dtype=torch.uint8, device=dev)
        if frame.color is not None and all(c is not None for c in frame.color):
            for i, c in enumerate(frame.color):  # per camera, not per pixel
                rgb0[i, : c.shape[0], : c.shape[1], :3] = torch.from_numpy(np.ascontiguousarray(c)).to(dev)
        if sys.byteorder == "little":
            return Dp, rgb0.view(torch.int32)[..., 0]
        c = rgb0.to(torch.int32)
        return Dp, c[..., 0] + 256 * c[..., 1] + 65536 * c[..., 2]

    def stack(self, frame) -> tuple[torch.Tensor, torch.Tensor]:
        """The frame's images as fuse_frame's input tensors (any thread): a stage that runs ahead of fusion on its own
        thread (pipeline.py, live/loop.py) does this copy there, off fusion's thread (3-5 ms of CPU at 8 x VGA)."""
        with torch.inference_mode():
            return self._stack(frame)

    def fuse_frame(self, frame, poses: np.ndarray, stacked: tuple[torch.Tensor, torch.Tensor] | None = None) -> FusedCloud:
        """Fuse one Frame with camera-to-world poses (N,4,4) into a FusedCloud (world frame); `stacked`: stack(frame),
        made earlier."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.shape != (self.N, 4, 4) or not np.all(np.isfinite(poses)):
            raise SparkError(f"poses must be finite ({self.N},4,4) T_world_cam, got shape {poses.shape}")
        prev = torch.get_num_threads()
        if self.device.type == "cpu" and prev != self.threads:
            torch.set_num_threads(self.threads)
        try:
            with torch.inference_mode():
                Dp, rgb = self._stack(frame) if stacked is None else stacked
                Tw = torch.as_tensor(poses, dtype=torch.float32, device=self.device)
                if not self.compiled or self._compile_checked:
                    return self._fuse(Dp, rgb, Tw)
                try:  # the first compiled frame builds the kernels; without a working toolchain, run eager
                    out = self._fuse(Dp, rgb, Tw)
                except Exception as e:  # noqa: BLE001 - torch.compile raises backend-specific errors
                    warnings.warn(f"fuse.compile: torch.compile failed ({type(e).__name__}: {str(e)[:200]}); running eager")
                    self.compiled = False
                    self._kernels(False)
                    out = self._fuse(Dp, rgb, Tw)
                self._compile_checked = True
                return out
        finally:
            if torch.get_num_threads() != prev:
                torch.set_num_threads(prev)

    def _associate_pairs(self, tab, pt, pairs, covis) -> tuple[list[torch.Tensor], torch.Tensor, int]:
        """pt: the pairs' pair_transforms. acc: ACC tensors (N*tiles + 1, TT), the association sums of every source pixel per channel
        (the last row is scratch; one tensor per channel, not one (rows, ACC, TT) tensor: see accumulate),
        touched (N*tiles,) 1.0 where a tile was associated (acc of the others is left uninitialized), and the
        number of associated (pair, tile) rows. A tile's first row is copied into acc, later ones are added: no
        memset of the whole buffer, no read of zeros."""
        N, tiles, TT, t, dev = self.N, self.tiles, self.TT, self.t, self.device
        acc = [torch.empty((N * tiles + 1, TT), device=dev) for _ in range(ACC)]
        touched = torch.zeros(N * tiles, device=dev)
        if not len(pairs):
            return acc, touched, 0
        tm = covis.clone()
        tm &= (tab[0].view(N, tiles, TT).amax(2) > 0)[pairs[:, 0]]  # tiles without a gated pixel cost nothing
        pidx, tloc = tm.nonzero(as_tuple=True)
        j = pairs[pidx, 1]
        src_tile = pairs[pidx, 0] * tiles + tloc
        rows = len(pidx)
        touched[src_tile] = 1.0
        # A source tile's first row (its lowest partner j) is copied into acc, its others are added in ascending j:
        # the order the sums always had. Within each of the two passes, target camera by target camera (then
        # source tile): j's tables stay in cache while its rows run. One sort: the keys are unique.
        low = torch.full((N * tiles,), N, dtype=j.dtype, device=dev).scatter_reduce_(0, src_tile, j, "amin")
        later = j != low[src_tile]
        order = torch.argsort((later.to(j.dtype) * N + j) * (N * tiles) + src_tile)
        n_first = rows - int(later.sum())
        # One parameter row per associated tile, in that order: pair_transforms, target size, 1 = j's camera code is
        # higher (the key's tie-break), tile origin.
        per_pair = torch.cat([pt, self.sizes[pairs[:, 1]], (pairs[:, 1] < pairs[:, 0]).to(torch.float32)[:, None]], 1)
        po = pidx[order]
        par = torch.cat([per_pair[po], self.tile_org[tloc[order]]], 1)
        offset = (pairs[:, 1] * (tiles * TT)).to(torch.int32 if N * tiles * TT < 2**31 else torch.int64)[po]
        src_tile = src_tile[order]
        chunk = max(1, self.cfg.chunk_tiles)
        tail = max(1, chunk // 8)  # the rest after full chunks goes in chunks of this size: less padding
        for part, add in ((slice(0, n_first), False), (slice(n_first, rows), True)):
            st, pr, off = src_tile[part], par[part], offset[part]
            full = len(st) - len(st) % chunk
            if self.compiled and len(st) % tail:  # two static shapes for the compiled kernel: empty padding rows
                pad = tail - len(st) % tail  # ... that write into the scratch row
                st = torch.cat([st, st.new_full((pad,), N * tiles)])
                pr, off = (torch.cat([x, x.new_zeros((pad, *x.shape[1:]))]) for x in (pr, off))
            starts = [(s0, chunk) for s0 in range(0, full if self.compiled else len(st), chunk)]
            starts += [(s0, tail) for s0 in range(full, len(st), tail)] if self.compiled else []
            for s0, n in starts:  # bounded memory; not a loop over points
                c = slice(s0, s0 + n)
                self._accumulate(acc, add, tab, st[c], pr[c], off[c], self.luv, t, self.tx)
        return acc, touched, rows

    def _fuse(self, Dp: torch.Tensor, rgb: torch.Tensor, Tw: torch.Tensor) -> FusedCloud:
        cfg, dev, N, t, TT, tiles = self.cfg, self.device, self.N, self.t, self.TT, self.tiles
        clock = _StageClock(dev, self.profile)
        # 1-2. Confidence and gate (Eq. 10, 14) -> the tile-major pixel tables.
        tab = self._tabulate(self._prepare(Dp, *self._sums(Dp, *self._box(Dp), self.bdist, cfg), self.bdist, self.fx, self.fy, cfg), rgb, t)
        clock("confidence")
        # 3. Neighbour graph and co-visible tiles.
        depth = tab[0].view(N, tiles, TT)
        depth_s = depth[:, :, self.centre]
        graph = (tab, self.sizes, t, self.tx)
        c = self.coarse
        agree_c, _ = pair_covisibility(depth_s[:, c], self.uv_s[:, c], pair_transforms(Tw, self.K, self.Kinv, self.all_pairs), *graph, self.all_pairs, self._seen)
        pairs = neighbor_pairs(overlap_matrix(agree_c, self.all_pairs, depth_s[:, c]), cfg.neighbors, cfg.min_overlap)
        pt = pair_transforms(Tw, self.K, self.Kinv, pairs)
        a, f = pair_covisibility(depth_s, self.uv_s, pt, *graph, pairs, self._seen)
        covis = pair_tiles((a | f).view(-1, self.ty, self.tx), pairs, pt, depth[:, :, self.quarter_loc], self.quarter_uv, *graph, self._seen)
        clock("tiles+graph")
        # 4. Association of the co-visible tiles of every pair (Eq. 11-12, 15), accumulated per source pixel.
        acc, touched, rows = self._associate_pairs(tab, pt, pairs, covis)
        clock("association")
        # 5. Owners (no agreeing view with a higher key) and their fused attributes (Eq. 15-16), world frame.
        acc = [a[: N * tiles] for a in acc]  # without the scratch row
        # Every tile's first pixel ray o = R [x0 y0 1], the steps a = R e_x / fx, b = R e_y / fy and t in the world.
        R = Tw[:, :3, :3]
        steps = (R[:, :, :2] * self.inv_f).transpose(1, 2).reshape(N, 1, 6)  # R e_x / fx, R e_y / fy
        geo = torch.cat([self.tile_ray @ R.transpose(1, 2), steps.expand(N, tiles, 6), Tw[:, None, :3, 3].expand(N, tiles, 3)], 2).view(N * tiles, 12)
        if self.compiled:  # one dense kernel, then the owners' rows
            dense, own = self._finish(tab, acc, touched, geo, self.luv, cfg.free_space == "drop")
            sel = flat_nonzero(own.view(torch.bool))
            comp = self._compact
            if len(sel) > 1:
                torch._dynamo.mark_dynamic(sel, 0)  # one kernel for every point count
            else:
                comp = compact  # 0 or 1 points: sizes torch.compile would specialize on
            rec, views = comp(sel, dense)
        else:  # eager: owners from the counts, attributes at the owners only
            counts = torch.where(touched[:, None] > 0, acc[0], 0.0)
            sel = flat_nonzero(owner(counts, depth.view(N * tiles, TT), cfg.free_space == "drop").view(-1) > 0)
            rec, views = finish_at(sel, tab, acc, touched, geo, t.bit_length() - 1)
        clock("fusion+output")
        cloud = FusedCloud.from_records(rec.cpu().numpy().astype("<i4", copy=False), views.cpu().numpy())
        views_np = cloud.views
        self.last_stats = {
            "pairs": int(len(pairs)) // 2,
            "tiles_associated": int(rows),
            "points": int(len(sel)),
            "mean_views": float(views_np.mean()) if len(views_np) else 0.0,
            "seconds": clock.times,
        }
        return voxel_mean(cloud, cfg.voxel)


def auto_threads(reserve: int = 0) -> int:
    """fuse.threads = 0: the cores that are free now (cores - `reserve` - the 1-minute load average, at least 1).
    A torch parallel region waits for its slowest thread: with a core taken by another process, 2 threads on this
    2-core machine ran a frame 8x (compiled) to 7x (eager) slower than 1 thread; on an idle machine 2x faster."""
    cores = os.cpu_count() or 1
    try:
        busy = int(os.getloadavg()[0] + 0.5)
    except OSError:
        busy = 0
    return max(1, cores - reserve - busy)


_COMPILED: dict = {}


def compiled_kernel(fn):
    """torch.compile(fn), once per process: every FuseFlow (e.g. one per rig in `spark eval`) shares the traced
    kernels instead of tracing them again. Shapes are static except compact's point count (marked in _fuse) and
    seen_by's pairs and samples."""
    key = (fn.__name__, id(torch.compile))  # a replaced torch.compile (tests) gets its own entry
    if key not in _COMPILED:
        import torch._dynamo.config as dynamo_config
        import torch._inductor.config as inductor_config

        release_gil_in_kernels()  # our decode / temporal / writer threads run while a kernel does
        # Dynamo keeps one variant per torch thread count (its global-state guard) and, for accumulate, per chunk
        # shape (2) and add/copy (2): 4 per thread count. At the default limit of 8 the third thread count the
        # governor tries (a machine with more than 2 cores) ran accumulate eager, ~3x slower, for the whole run.
        need = 4 * (os.cpu_count() or 1) + 4
        if dynamo_config.recompile_limit < need:
            dynamo_config.recompile_limit = need
        # Every look-up index is masked to a valid row before use (tile_index), so the per-element bounds
        # checks inductor adds to indirect loads only cost time.
        inductor_config.assert_indirect_indexing = False
        # compact (point count) and seen_by (pairs and samples) take sizes that change every frame.
        _COMPILED[key] = torch.compile(fn, dynamic=True) if fn is seen_by else torch.compile(fn) if fn is compact else torch.compile(fn, dynamic=False)
    return _COMPILED[key]


def flat_nonzero(mask: torch.Tensor) -> torch.Tensor:
    """Indices (int64) of the True entries of a 1-D bool mask; on CPU through numpy (SIMD, ~6x torch.nonzero)."""
    if mask.device.type == "cpu":
        return torch.from_numpy(np.flatnonzero(mask.numpy()))
    return mask.nonzero().squeeze(1)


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


def prepare(Dp, n3, S3, E3, ok1, bdist, fx, fy, cfg: FuseConfig):
    """Per-pixel work before the association, for depth Dp (N,Hp+2B,Wp+2B) m (pad_depth) and its window_sums n3,
    S3, E3, ok1 (a kernel of their own: the larger windows read them instead of recomputing them): depth estimate D^r
    and confidence (Eq. 13, 10) and gate (Eq. 14) -> (3, N, Hp, Wp): gated D^r (0 = no point), packed association
    tolerance with the standard error of D^r (pack_tolerance) and the ownership key's confidence ceil(C * KEY_Q) (0 =
    gated out; ties go to the lower camera index: associate). Pixels outside a camera's image have no depth (zeros
    in Dp)."""
    D, C, slope, se, _ = estimate_from_sums(Dp, n3, S3, E3, ok1, bdist, fx, fy, cfg)
    keep = gate(C, cfg)  # Eq. 14
    if cfg.max_depth > 0:
        keep = keep & (D <= cfg.max_depth)
    key = torch.where(keep, torch.ceil(C * KEY_Q), 0.0)  # ceil: a kept C stays > tau
    return torch.stack([torch.where(keep, D, 0.0), pack_tolerance(tolerance(se, slope, cfg), se), key])


def tabulate(img, rgb, t: int):
    """The planar tables [depth, w1, w2] (N*Hp*Wp,) each of prepare's three maps img (3, N, Hp, Wp) and the colour
    rgb (N,Hp,Wp) int32 packed as r + 256 g + 65536 b, tile-major: a source tile is one contiguous block, and the
    pixels a tile projects to in another camera lie in a few blocks there (the look-ups stay in cache). depth: gated
    D^r (float32); w1, w2 (int32): visibility.table_words of the packed tolerance, the key's confidence and the
    colour (separate tensors: a float32 view of int32 words is a scalar loop in inductor's C++). A kernel of its own: fused with prepare, each table would recompute
    the depth estimate."""
    w1, w2 = table_words(img[1], img[2], rgb)
    return [to_tiles(x, t) for x in (img[0], w1, w2)]


def word_confidence(w1: torch.Tensor) -> torch.Tensor:
    """ceil(C * KEY_Q) (float; 0 = gated out) from table_words' w1."""
    return (w1 >> 16).to(torch.float32)


def word_rgb(w2: torch.Tensor):
    """Float r, g, b from table_words' w2 (a tuple: a stack would be a buffer in compiled code)."""
    return (w2 & 255).to(torch.float32), ((w2 >> 8) & 255).to(torch.float32), ((w2 >> 16) & 255).to(torch.float32)


def associate(tab, tiles, par, offset, luv, t: int, tiles_x: int):
    """Association of r source tiles with their target cameras (one target per tile), Eq. 11-12 and 15.

    tab: the tile-major tables [depth, w1, w2] (tabulate); tiles (r,) source tile per row (N*tiles = padding row);
    par (r, 29) per row:
    A (9) and b (3) source pixel -> target, c (3) the target's centre and B (9) target pixel -> world frame
    (pair_transforms), target width and height, 1 if the target's camera code is higher than the source's (the
    key's tie-break), the tile's first pixel (u, v) (all 0: a padding row, whose sums go to the scratch row
    unread); offset (r,) the target camera's first pixel in the tables; luv (2, t*t) pixel offsets inside a tile.
    Returns ACC tensors (r, t*t) per source pixel: counts = agree + FREE * free + HIGHER * (agreeing and owning: key
    higher than the source's), w = C_j V_j (Eq. 15), w P_j (3), w * (r, g, b): j's observation P_j is the pixel
    of j that p projects to, back-projected with the depth j measured there (Eq. 13), in the world frame.
    (Keeping p's ray and only j's depth would add the depth change across the sub-pixel rounding of the look-up,
    up to half a pixel of slope: on D^r, whose noise is sigma_z / 7, that was the largest error of multi-view
    points; docs/fusion.md.)
    """
    TT = t * t
    tiles = tiles.clamp(max=len(tab[0]) // TT - 1)  # padding rows name the scratch row of acc: read a real tile
    depth = tab[0]
    d = depth.view(-1, TT)[tiles]  # (r, TT): contiguous rows (a padding row's sums are garbage, in the scratch row)
    u = par[:, 27:28] + luv[0]
    v = par[:, 28:29] + luv[1]
    x, y, z = pair_project(d, u, v, par[:, :12].T[:, :, None])
    uj, vj, ok = project_pixels(x, y, z, par[:, 24:25], par[:, 25:26], d > 0)
    idx = tile_index(uj, vj, ok, t, tiles_x, offset.dtype) + offset[:, None]  # target pixels
    dj, w1, w2 = depth[idx], tab[1][idx], tab[2][idx]
    _, agree, free = classify(z, dj, word_tolerance(w1), ok)
    qj = word_confidence(w1) * agree
    cj = qj * (1.0 / KEY_Q)  # C_j * V_j
    w = cj * word_inverse_variance(w2)  # Eq. 15 weight times the inverse variance of j's depth (docs/fusion.md)
    wd = w * dj
    Pj = [wd * (par[:, 15 + 3 * c : 16 + 3 * c] * uj + par[:, 16 + 3 * c : 17 + 3 * c] * vj + par[:, 17 + 3 * c : 18 + 3 * c]) + w * par[:, 12 + c : 13 + c] for c in range(3)]
    # j's key above the source's (ceil(C * KEY_Q), ties to the higher camera code), where j agrees
    higher = qj * 2.0 + par[:, 26:27] * agree > word_confidence(tab[1].view(-1, TT)[tiles]) * 2.0
    counts = agree.to(torch.float32) + FREE * free.to(torch.float32) + HIGHER * higher.to(torch.float32)
    rgb = word_rgb(w2)
    return [counts, cj, w, Pj[0], Pj[1], Pj[2], rgb[0] * cj, rgb[1] * cj, rgb[2] * cj]  # colours: the paper's weights C_j V_j


def accumulate(acc, add: bool, tab, tiles, *args) -> None:
    """associate(tab, tiles, *args) written into rows `tiles` of the ACC channel tensors acc (add: added to them;
    else copied: first rows). One tensor per channel: compiled, each channel's scatter then reads its value straight
    from the association's loop; a (rows, ACC, TT) tensor needed the channels stacked first, a 9 MB buffer per chunk
    written and read again (association 74 -> 56 ms per 8 x VGA frame, same sums; docs/performance.md)."""
    for a, x in zip(acc, associate(tab, tiles, *args)):
        if add:
            a.index_add_(0, tiles, x)
        else:
            a.index_copy_(0, tiles, x)


def decode_counts(counts: torch.Tensor):
    """(agree, free, higher) from the packed counts channel."""
    higher = torch.floor(counts * (1.0 / HIGHER))
    rest = counts - higher * HIGHER
    free = torch.floor(rest * (1.0 / FREE))
    return rest - free * FREE, free, higher


def finish(tab, acc, touched, geo, luv, drop_free: bool):
    """Owners and their fused attributes (attributes) for every pixel of the tile-major tables, compiled: a dense
    loop reads acc's rows and the tables contiguously and the tile's geometry once per row (gathering them per owner
    cost ~30 % more). Returns (8, N*tiles*TT): x, y, z, r, g, b, confidence, views, of which only the owners'
    entries mean anything (compact picks them), and the owners (N*tiles*TT,) uint8 1 / 0 (a bool view of it is the
    mask: no separate comparison pass, a quarter of a float plane's bytes). acc: ACC tensors (tiles, TT), touched (tiles,): 0 = acc holds no
    data there; geo (tiles, 12): per tile the world ray of its first pixel (z = 1), the ray's steps per pixel
    column and row, and the camera centre; luv (2, TT) pixel offsets inside a tile."""
    R, TT = acc[0].shape
    hit = touched[:, None] > 0
    a = [torch.where(hit, x, 0.0) for x in acc]  # untouched tiles: nothing associated
    t = [x.view(R, TT) for x in tab]
    own = owner(a[0], t[0], drop_free)
    return torch.stack(attributes(a, t, [geo[:, c : c + 1] for c in range(12)], luv[0], luv[1])).view(8, -1), own.to(torch.uint8).view(-1)


def finish_at(sel, tab, acc, touched, geo, shift: int):
    """finish's attributes at the owner pixels `sel` only (flat tile-major indices, tiles of 2^shift pixels square),
    as compact returns them: eager, where a dense pass would cost an operation per pixel of every table."""
    tile, loc = sel >> (2 * shift), sel & ((1 << 2 * shift) - 1)  # shifts: vectorized, unlike int64 division
    hit = touched[tile] > 0
    a = [torch.where(hit, x[tile, loc], 0.0) for x in acc]
    lu, lv = (loc & ((1 << shift) - 1)).to(torch.float32), (loc >> shift).to(torch.float32)
    return records(attributes(a, [x[sel] for x in tab], [geo[tile, c] for c in range(12)], lu, lv))


def owner(counts, z, drop_free: bool):
    """1.0 / 0.0: gated pixels (z > 0) that no agreeing view with a higher key claims and (drop_free) that no more
    neighbours see free space through than agree with (counts: acc's packed counts, 0 where untouched). Float, not
    bool: inductor's CPU code stores bool tensors ~20x slower than float."""
    agree, free, higher = decode_counts(counts)
    own = (z > 0) & (higher < 0.5)
    return torch.where(own & (free <= agree) if drop_free else own, 1.0, 0.0)


def attributes(a, t, g, lu, lv):
    """Fused attributes, Eq. 15-16, in the world frame, from the accumulated channels a (ACC), the tables' values t
    (3: depth and tabulate's words w1, w2), the geometry g (12, finish's geo) and the pixel offsets lu, lv
    in the tile (all broadcastable): P = (w_i p + sum_j w_j P_j) / (w_i + sum_j w_j) with w = C V times the depth's
    inverse variance (word_inverse_variance); colour likewise with the weights C V (rounded); confidence = (C_i + sum_j
    C_j) / (1 + agreeing views), the mean C of the views that measured the point; views = 1 + agreeing views.
    Returns [x, y, z, r, g, b, confidence, views]."""
    z = t[0]
    ci = word_confidence(t[1]) * (1.0 / KEY_Q)
    wi = ci * word_inverse_variance(t[2])
    wsum = wi + a[2]
    k = wi / wsum
    p = [((g[c] + lu * g[3 + c] + lv * g[6 + c]) * z + g[9 + c]) * k + a[3 + c] / wsum for c in range(3)]
    rgb = word_rgb(t[2])
    csum = ci + a[1]
    col = [torch.floor((rgb[c] * ci + a[6 + c]) / csum + 0.5).clamp(0.0, 255.0) for c in range(3)]
    views = 1 + decode_counts(a[0])[0]
    return p + col + [csum / views, views]


def compact(sel, dense):
    """The owners `sel` (flat pixel indices) of finish's planes, as records."""
    return records([dense[c][sel] for c in range(8)])


def records(q):
    """(M, 5) int32: per point the 20 bytes of a cloud.RECORD (the PLY vertex) as five 32-bit words, from attributes'
    [x, y, z, r, g, b, confidence, views] (M,) each: x, y, z; r + 256 g + 65536 b + 2^24 * confidence's low byte;
    confidence's upper 3 bytes + 2^24 * views (at most 255); and the views (M,) uint8 on their own (contiguous, for
    the per-frame statistics). Written by the kernel that gathers the points, so the
    PLY writer does not build records again (a pass per field: 15-17 ms of CPU per 8 x VGA frame). The high bytes
    go in as signed bytes times 2^24: no int32 overflow, the same bits. Little-endian words (astype('<i4')) are
    the record's bytes on any host."""
    bits = [x.view(torch.int32) for x in (q[0], q[1], q[2], q[6])]
    signed = lambda b: (b ^ 128) - 128  # a byte 0..255 as -128..127
    rgb = q[3].to(torch.int32) + q[4].to(torch.int32) * 256 + q[5].to(torch.int32) * 65536
    low = rgb + signed(bits[3] & 255) * 16777216
    views = q[7].clamp(max=255.0).to(torch.int32)
    high = ((bits[3] >> 8) & 16777215) + signed(views) * 16777216
    return torch.stack(bits[:3] + [low, high], 1), views.to(torch.uint8)
