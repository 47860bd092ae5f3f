"""Depth estimate D^r (Eq. 13's preprocessing) and measurement confidence C (Eq. 9-10) of every depth pixel,
batched over cameras in torch.

    C = ( alpha / (1 + beta G) + gamma / (1 + delta sigma_local) ) / (alpha + gamma)         in [0, 1]

G = |grad z| * f / z (dimensionless): tan of the angle between the surface and the image plane (60 deg -> 1.73, a
depth step G >> 10), from the 3x3-mean depth so that sensor noise does not look like slant.

The depth that a pixel emits, D^r, is the mean of the largest square window around it (radius 1..filter_radius,
i.e. 3x3 .. 7x7) that the sensor model explains: its scatter is what sigma_z(z) predicts (RMS deviation of each
pixel from its own 3x3 mean <= filter_kappa * sigma_z), at least filter_fill of it is valid, and it does not cross
the image border. On a plane the window mean is the plane's depth at the centre, whatever the slant, with the
noise divided by sqrt(n_eff). A window across a depth step or a mixed pixel is not explained and is not used.
sigma_local, absolute as in the paper ("smaller depth variance ... higher stability"), is the standard error of
the depth that is emitted, in metres above sigma_allow, per sigma_unit:
  * a centred window explained by the model: its measured scatter / sqrt(n_eff);
  * beside an edge (a 3x3 window that contains the pixel, beside it, is explained: the near or far side of a
    depth edge, the image border): the mean over those windows (sigma_z / 3) where the noise exceeds a pixel
    footprint, else the raw reading (sigma_z);
  * supported (>= 2 of 8 neighbours agree, not between two neighbours on opposite sides: thin rods): its mean
    with the agreeing neighbours where the noise exceeds a footprint, else the reading;
  * none (a mixed or flying pixel, a crease the model does not explain, a sensor noisier than the model): the raw
    reading with the local 3x3 RMS scatter s, and C = 0 if a 3x3 neighbour has no depth (as before D^r).
Readings beside an edge or supported take G = 0 (their 3x3-mean gradient is the step's). With tau = 0.6 a
frontal surface passes while sigma_local < 1.5 cm + sigma_allow, a 60-degree one while < 0.58 cm + sigma_allow.
Constants and the measurements behind them: docs/fusion.md.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from spark_cli.config import FuseConfig


def sigma_z(z: torch.Tensor, cfg: FuseConfig) -> torch.Tensor:
    """Axial sensor noise (m) at depth z (m): noise_a + noise_b (z - noise_z0)^2."""
    return cfg.noise_a + cfg.noise_b * (z - cfg.noise_z0) ** 2


def margin(cfg: FuseConfig) -> int:
    """Zero border (pixels) the padded depth map needs around the image: the windows' radius + 1 for the 3x3 mean
    each deviation is taken from, and at least 3 for the 3x3 windows beside a pixel."""
    return max(3, cfg.filter_radius + 1)


def box(x: torch.Tensor, r: int, separable: bool = False) -> torch.Tensor:
    """(2r+1)^2 box sums of the windows lying inside x: (..., H, W) -> (..., H-2r, W-2r). Plain shifted slices (no
    padding and no masks). Compiled: every term a load of one fused loop (a separable row pass would be written
    to memory and read back: memory traffic, not arithmetic, bounds these kernels), unless `separable` (x is an
    expression worth computing 2r+1 rather than (2r+1)^2 times); eager: separable."""
    H, W = x.shape[-2] - 2 * r, x.shape[-1] - 2 * r
    if torch.compiler.is_compiling() and not separable:  # the separable sums' order: the same float result as eager
        out = None
        for a in range(2 * r + 1):
            h = x[..., a : a + H, 0:W]
            for b in range(1, 2 * r + 1):
                h = h + x[..., a : a + H, b : b + W]
            out = h if out is None else out + h
        return out
    h = x[..., :, 0:W]
    for a in range(1, 2 * r + 1):
        h = h + x[..., :, a : a + W]
    out = h[..., 0:H, :]
    for a in range(1, 2 * r + 1):
        out = out + h[..., a : a + H, :]
    return out


def box3(x: torch.Tensor) -> torch.Tensor:
    return box(x, 1)


def crop(x: torch.Tensor, k: int) -> torch.Tensor:
    """x without k pixels on every side of its last two dimensions."""
    return x if k == 0 else x[..., k:-k, k:-k]


def pad_depth(depth: torch.Tensor, height: int | None = None, width: int | None = None, border: int = 3) -> torch.Tensor:
    """(N,H,W) -> (N, height + 2 border, width + 2 border): zeros around the image and up to height x width (the
    tile padding). Zeros are "no measurement"; windows that would reach outside the image are not used
    (border_distance), so the image border is not taken for a hole."""
    N, H, W = depth.shape
    height, width = height or H, width or W
    return F.pad(depth, (border, width - W + border, border, height - H + border))


def border_distance(sizes: torch.Tensor, height: int, width: int, extra: int = 1) -> torch.Tensor:
    """(N, height + 2 extra, width + 2 extra) float: pixels to the nearest border of camera i's own image
    (sizes (N,2) [width, height]), negative outside it; `extra` pixels of margin around the grid."""
    v = torch.arange(-extra, height + extra, device=sizes.device, dtype=torch.float32).view(1, -1, 1)
    u = torch.arange(-extra, width + extra, device=sizes.device, dtype=torch.float32).view(1, 1, -1)
    w, h = sizes[:, 0].view(-1, 1, 1), sizes[:, 1].view(-1, 1, 1)
    return torch.minimum(torch.minimum(u, w - 1 - u), torch.minimum(v, h - 1 - v))


def grid9(x: torch.Tensor, s: int, mo: int, mx: int) -> torch.Tensor:
    """Sums of the 3x3 grid of entries at spacing s around each pixel of x (margin mx) on the grid with margin mo:
    applied to 3x3 box sums, a (2s+3)^2 window (s = 3: the 9x9 box; s = 1, 2: 5x5, 7x7 with the overlapping
    boxes' pixels counted twice or three times) for 9 loads, whatever its size."""
    H, W = x.shape[-2] - 2 * (mx - mo), x.shape[-1] - 2 * (mx - mo)
    c = mx - mo
    out = None
    for a in (-s, 0, s):
        for b in (-s, 0, s):
            y = x[..., c + a : c + a + H, c + b : c + b + W]
            out = y if out is None else out + y
    return out


def n_eff(s: int) -> float:
    """Effective number of averaged pixels (sum w)^2 / sum w^2 of the full grid9 window of spacing s."""
    w = [sum(1 for c in (-s, 0, s) if abs(a - c) <= 1) for a in range(-s - 1, s + 2)]
    return (sum(w) ** 2 / sum(x * x for x in w)) ** 2


def estimate_padded(Dp: torch.Tensor, bdist: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor, cfg: FuseConfig):
    """D^r (N,H,W) metres, C (N,H,W) in [0,1], the depth slope (m per pixel), the standard error of D^r (m) and the
    window radius used (0 = the raw reading), for the image inside Dp (N, H+2B, W+2B) made by pad_depth with
    B = margin(cfg); bdist (N, H+2, W+2) from border_distance; fx, fy (N,1,1)."""
    return estimate_from_sums(Dp, *window_sums(Dp, *box_sums(Dp), bdist, cfg), bdist, fx, fy, cfg)


def explained(n, S, E, full: float, r: int, bd, centre, cfg: FuseConfig, rn=None):
    """Is the window of radius r (valid count n, depth sum S, squared-deviation sum E; full = its weight when all
    valid) around each pixel explained by the sensor model: 1.0 / 0.0 (float: inductor stores bool tensors ~20x
    slower), its mean and scatter^2. Scatter^2 = mean squared deviation * 9/8 (a pixel's deviation from a 3x3 mean
    that includes it has variance 8/9 sigma^2). bd: distance to the image border, centre: the pixel's depth; rn:
    1 / max(n, 1) where the caller has it (one division per window: divisions dominate these kernels)."""
    rn = 1.0 / n.clamp(min=1.0) if rn is None else rn
    mean = S * rn
    var = E * rn * (9.0 / 8.0)
    ok = (n > cfg.filter_fill * full - 0.5) & (bd >= r) & (var <= cfg.filter_kappa**2 * sigma_z(mean, cfg) ** 2) & (centre > 0)
    return torch.where(ok, 1.0, 0.0), mean, var


def box_sums(Dp: torch.Tensor):
    """3x3 sums of valid pixels n3 and of depth S3 of the padded depth Dp (margin B), on the grid with margin B-1."""
    return box((Dp > 0).to(Dp.dtype), 1), box(Dp, 1)


def window_sums(Dp: torch.Tensor, n3: torch.Tensor, S3: torch.Tensor, bdist: torch.Tensor, cfg: FuseConfig):
    """From box_sums: n3, S3 and the squared deviations E3 of each pixel from its own 3x3 mean (0 on any plane),
    summed over 3x3, on the grid with margin B-2; and on a 1-pixel margin whether each 3x3 window is explained by
    the sensor model (explained). Kernels of their own when compiled (box_sums, then this), so that every window
    reads the sums instead of recomputing them (n3 and S3 are views of box_sums' outputs, not copies)."""
    B = margin(cfg)
    rn = 1.0 / n3.clamp(min=1.0)
    e = (crop(Dp, 1) - S3 * rn) * crop((Dp > 0).to(Dp.dtype), 1)
    n3, S3, rn3, E3 = crop(n3, 1), crop(S3, 1), crop(rn, 1), box(e * e, 1, separable=True)
    ok1, _, _ = explained(*(crop(x, B - 3) for x in (n3, S3, E3)), 9.0, 1, bdist, crop(Dp, B - 1), cfg, crop(rn3, B - 3))
    return n3, S3, E3, ok1


def estimate_from_sums(Dp, n3, S3, E3, ok1, bdist, fx, fy, cfg: FuseConfig):
    """estimate_padded from the window_sums of Dp. Written for few divisions and square roots (they dominate the
    compiled kernel): means from reciprocal counts, the standard error carried squared (one root at the end), and
    G's division by the depth folded into Eq. 10's one division (confidence_from_stats)."""
    B = margin(cfg)
    rn3 = 1.0 / n3.clamp(min=1.0)
    mean3 = S3 * rn3
    D = crop(Dp, B)
    valid = D > 0
    # Eq. 10 as before for the readings no window explains: G (= g / D), slope and the 3x3 scatter s.
    mc = crop(mean3, B - 3)
    gx = (mc[:, 1:-1, 2:] - mc[:, 1:-1, :-2]) * 0.5
    gy = (mc[:, 2:, 1:-1] - mc[:, :-2, 1:-1]) * 0.5
    g = torch.sqrt((gx * fx) ** 2 + (gy * fy) ** 2)
    slope = torch.sqrt(gx * gx + gy * gy)
    hole = crop(n3, B - 2) < 8.5  # no depth here or at a 3x3 neighbour
    # The explained 3x3 windows beside each pixel that contain it (ok1 is on a 1-pixel margin).
    n1, S1 = crop(n3, B - 3), crop(S3, B - 3)
    nb = box(ok1 * n1, 1)  # pixels of those windows, counted once per window
    beside = (nb > 0.5) & valid
    # Beside an edge: the raw reading (error sigma_z), or, where the sensor noise is larger than the bias of up to a
    # pixel footprint z / f that averaging next to an edge brings (their centre lies up to a pixel away, on a curved
    # or slanted surface; measured: docs/fusion.md), the mean over those windows, all on the pixel's own side
    # (error ~ sigma_z / 3).
    sz = sigma_z(D, cfg)
    sz2 = sz * sz
    far = sz * fx * (2.0 / 3.0) > D  # sigma_z * 2/3 > z / f
    side = beside & far
    depth = torch.where(side, box(ok1 * S1, 1) / nb.clamp(min=1.0), D)
    # No explained window at all (a thin rod, a fence slat, a pixel between an edge and a hole): a reading is still
    # a surface when >= 2 of its 8 neighbours agree with it within filter_kappa * sqrt(2) sigma_z and it does not lie
    # between two neighbours on opposite sides (the mark of a mixed pixel at an edge).
    cand = valid & ~beside
    support, n_agree, s_agree = supported(crop(Dp, B - 1), sz * (cfg.filter_kappa * 1.4142135), cand)
    support = support & cand
    # ... their estimate: the reading, or (where the noise is larger than a footprint, as above) its mean with the
    # neighbours that agree (error ~ sigma_z / sqrt(1 + agreeing)).
    sup_mean = support & far
    ra = 1.0 / (1.0 + n_agree)
    depth = torch.where(sup_mean, (D + s_agree) * ra, depth)
    # se2: the squared standard error of the emitted depth, metres^2
    se2 = torch.where(side, sz2 * (1.0 / 9.0), torch.where(beside | support, sz2, crop(E3, B - 2) * (1.0 / 9.0)))
    se2 = torch.where(sup_mean, sz2 * ra, se2)
    beside = beside | support
    rad = torch.zeros_like(D)
    bd = crop(bdist, 1)
    for r in range(1, cfg.filter_radius + 1):
        if r == 1:
            ok, rn, ine = crop(ok1, 1), crop(rn3, B - 2), 1.0
            mean, var = crop(mean3, B - 2), crop(E3, B - 2) * rn * (9.0 / 8.0)
        else:  # windows of radius r = s + 1 from the 3x3 sums at spacing s
            n, S, E = (grid9(x, r - 1, 0, B - 2) for x in (n3, S3, E3))
            rn = 1.0 / n.clamp(min=1.0)
            ok, mean, var = explained(n, S, E, 81.0, r, bd, D, cfg, rn)
            ine = 81.0 / n_eff(r - 1)
        use = ok > 0.5
        depth = torch.where(use, mean, depth)
        se2 = torch.where(use, var * rn * ine, se2)  # scatter^2 / n_eff (n_eff >= 1 wherever a window is used)
        rad = torch.where(use, float(r), rad)
    se = torch.sqrt(se2)
    sigma = (se - cfg.sigma_allow).clamp(min=0.0) * (1.0 / cfg.sigma_unit)
    # G (the depth change per pixel) of a reading beside an edge is the step's, measured across it by the 3x3 mean:
    # the explicit tests above decided on those readings, so they are weighed by sigma_local alone (G = 0).
    g = torch.where(beside & (rad < 0.5), 0.0, g)
    C = confidence_from_stats(g, sigma, (hole & ~beside) | ~valid, cfg, D.clamp(min=1e-6))
    return depth, C, slope, se, rad


def supported(P1: torch.Tensor, tol: torch.Tensor, only: torch.Tensor | None = None):
    """Readings of a surface without an explained window: (N,H,W) bool where >= 2 of the 8 neighbours agree with
    the centre within tol and along none of the 4 axes through the centre do its two neighbours lie on opposite
    sides of it by more than tol; the number of agreeing neighbours and the sum of their depths. P1: depth with a
    1-pixel margin. only (N,H,W) bool: the pixels whose answer is used (the others get False, 0, 0): eager, the
    test then runs on those pixels' gathered neighbours instead of some 100 full-size operations (the same numbers:
    the same float operations per pixel); compiled, the dense loop is fused and cheaper than gathering."""
    H, W = P1.shape[-2] - 2, P1.shape[-1] - 2
    axes = ((0, 1), (1, 0), (1, 1), (1, -1))  # the 4 axes, each with its two opposite neighbours
    if only is None or torch.compiler.is_compiling():
        nb = lambda dy, dx: P1[..., 1 + dy : 1 + dy + H, 1 + dx : 1 + dx + W]  # noqa: E731
        return _support(nb(0, 0), [(nb(dy, dx), nb(-dy, -dx)) for dy, dx in axes], tol)
    flat = only.reshape(-1).nonzero().squeeze(1)
    n, rem = flat // (H * W), flat % (H * W)
    base = n * ((H + 2) * (W + 2)) + (rem // W + 1) * (W + 2) + rem % W + 1  # the pixel in P1 (contiguous)
    P = P1.contiguous().view(-1)
    nb = lambda dy, dx: P[base + (dy * (W + 2) + dx)]  # noqa: E731
    res = _support(nb(0, 0), [(nb(dy, dx), nb(-dy, -dx)) for dy, dx in axes], tol.reshape(-1)[flat])
    out = [torch.zeros(only.shape, dtype=r.dtype, device=r.device) for r in res]
    for o, r in zip(out, res):
        o.view(-1)[flat] = r
    return tuple(out)


def _support(c, pairs, tol):
    """supported() from the centre depths c and, per axis, its two opposite neighbours (a, b)."""
    agree = torch.zeros_like(c)
    total = torch.zeros_like(c)
    between = torch.zeros_like(c)
    for a, b in pairs:
        da, db = a - c, b - c
        ka = torch.where((a > 0) & (da.abs() <= tol), 1.0, 0.0)
        kb = torch.where((b > 0) & (db.abs() <= tol), 1.0, 0.0)
        agree = agree + ka + kb
        total = total + ka * a + kb * b
        between = between + torch.where((a > 0) & (b > 0) & (da * db < 0) & (da.abs() > tol) & (db.abs() > tol), 1.0, 0.0)
    return (agree > 1.5) & (between < 0.5), agree, total


def confidence_from_stats(G: torch.Tensor, sigma: torch.Tensor, bad: torch.Tensor, cfg: FuseConfig, z=1.0) -> torch.Tensor:
    """Eq. 10 normalized to [0, 1] for the gradient G / z (z: a tensor or 1); 0 where `bad`. One division:
    (alpha z (1 + delta sigma) + gamma (z + beta G)) / ((z + beta G) (1 + delta sigma) (alpha + gamma))."""
    a = z + cfg.beta * G
    b = 1.0 + cfg.delta * sigma
    c = (cfg.alpha * z * b + cfg.gamma * a) / (a * b * (cfg.alpha + cfg.gamma))
    return torch.where(bad, 0.0, c)


def estimate(depth: torch.Tensor, K: torch.Tensor, cfg: FuseConfig):
    """(D^r, C, slope, standard error of D^r, radius), each (N,H,W), of depth (N,H,W) metres (0 = none) seen with intrinsics K (N,3,3)."""
    N, H, W = depth.shape
    sizes = torch.tensor([[W, H]] * N, dtype=torch.float32, device=depth.device)
    f = lambda i: K[:, i, i].reshape(-1, 1, 1).to(depth)  # noqa: E731
    return estimate_padded(pad_depth(depth, border=margin(cfg)), border_distance(sizes, H, W), f(0), f(1), cfg)


def measurement_confidence(depth: torch.Tensor, K: torch.Tensor, cfg: FuseConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """C (N,H,W) in [0,1] and the depth slope (N,H,W, m per pixel) for depth (N,H,W) m and K (N,3,3)."""
    _, C, slope, _, _ = estimate(depth, K, cfg)
    return C, slope


def gate(conf: torch.Tensor, cfg: FuseConfig) -> torch.Tensor:
    """Eq. 14: the pixels whose measurement is kept (C > tau)."""
    return conf > cfg.tau
