"""Measurement confidence C_i(x,y) of every depth pixel (Eq. 9-10), batched over cameras in torch.

    C = ( alpha / (1 + beta G) + gamma / (1 + delta sigma_local) ) / (alpha + gamma)         in [0, 1]

C says how reliable a measurement is in absolute terms (the paper: smaller local depth variance = more stable):
  G           = |grad z| * f / z (dimensionless): the depth change per pixel relative to the pixel footprint z / f,
                i.e. tan of the angle between the surface and the image plane. A plane slanted by theta gives
                G = tan(theta) (60 deg -> 1.73), a depth step G >> 10. The gradient is taken on the 3x3-mean depth
                so that sensor noise does not look like slant.
  sigma_local = max(0, s - sigma_allow) / sigma_unit: s is the local RMS deviation of the depth from its 3x3 mean
                in metres (zero on any plane, whatever its slant; large next to a depth discontinuity, at a flying
                pixel and on far, noisy surfaces). Absolute on purpose: dividing by the sensor's noise at that depth
                would call 2 cm of scatter at 4 m "normal" and keep it. sigma_unit = 1 cm, so delta is per cm;
                sigma_allow (5 mm) of scatter costs nothing.
With tau = 0.6 a frontal surface passes while s < 2 cm, a 60-degree one while s < 1.08 cm (Kinect v1: ~2.3 m);
the normalization by alpha + gamma maps the paper's weights (0.5, 0.5, 1, 1) to [0, 1], and the G term alone
lowers C to at most gamma / (alpha + gamma) = 2/3 > tau, so a noise-free plane passes at any slant. A pixel with
an invalid (0) neighbour in its 3x3 window is a discontinuity (C = 0): holes in Kinect depth sit at edges and
grazing angles. Constants and measurements: docs/fusion.md.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from spark_cli.config import FuseConfig


def sigma_z(z: torch.Tensor, cfg: FuseConfig) -> torch.Tensor:
    """Axial sensor noise (m) at depth z (m): noise_a + noise_b (z - noise_z0)^2."""
    return cfg.noise_a + cfg.noise_b * (z - cfg.noise_z0) ** 2


def box3(x: torch.Tensor) -> torch.Tensor:
    """3x3 box sums of the windows lying inside x: (..., H, W) -> (..., H-2, W-2). Plain shifted slices (no padding
    and no masks), so that torch.compile turns every use into contiguous vector loads of one fused loop."""
    h = x[..., :, :-2] + x[..., :, 1:-1] + x[..., :, 2:]
    return h[..., :-2, :] + h[..., 1:-1, :] + h[..., 2:, :]


def pad_depth(depth: torch.Tensor, height: int | None = None, width: int | None = None) -> torch.Tensor:
    """(N,H,W) -> (N, height+4, width+4): a 2-pixel replicated border (pixels outside the image are not holes),
    then zeros up to height x width (the tile padding: no depth there)."""
    N, H, W = depth.shape
    p = F.pad(depth[:, None], (2, 2, 2, 2), mode="replicate")[:, 0]
    height, width = height or H, width or W
    return p if (height, width) == (H, W) else F.pad(p, (0, width - W, 0, height - H))


def depth_statistics_padded(Dp: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor, cfg: FuseConfig):
    """depth_statistics of the (N,H,W) image inside Dp (N,H+4,W+4) made by pad_depth; fx, fy (N,1,1)."""
    m = (Dp > 0).to(Dp.dtype)
    n = box3(m)  # (N,H+2,W+2): valid pixels of each 3x3 window
    mean = box3(Dp) / n.clamp(min=1.0)
    r = (Dp[:, 1:-1, 1:-1] - mean) * m[:, 1:-1, 1:-1]  # each pixel's deviation from its own 3x3 mean
    s = torch.sqrt(box3(r * r) * (1.0 / 9.0))  # (N,H,W): RMS over the window (all 9 valid where it matters)
    gx = (mean[:, 1:-1, 2:] - mean[:, 1:-1, :-2]) * 0.5
    gy = (mean[:, 2:, 1:-1] - mean[:, :-2, 1:-1]) * 0.5
    depth = Dp[:, 2:-2, 2:-2]
    G = torch.sqrt((gx * fx) ** 2 + (gy * fy) ** 2) / depth.clamp(min=1e-6)
    sigma = (s - cfg.sigma_allow).clamp(min=0.0) / cfg.sigma_unit
    slope = torch.sqrt(gx * gx + gy * gy)
    bad = n[:, 1:-1, 1:-1] < 8.5  # no depth here or at a 3x3 neighbour
    return G, sigma, slope, bad


def depth_statistics(depth: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor, cfg: FuseConfig):
    """G (dimensionless), sigma_local (dimensionless, per sigma_unit), slope (m per pixel) and the hole mask, (N,H,W).

    depth (N,H,W) metres, 0 = none; fx, fy (N,) pixels.
    """
    view = lambda f: f.reshape(-1, 1, 1).to(depth)  # noqa: E731
    return depth_statistics_padded(pad_depth(depth), view(fx), view(fy), cfg)


def confidence_from_stats(G: torch.Tensor, sigma: torch.Tensor, bad: torch.Tensor, cfg: FuseConfig) -> torch.Tensor:
    """Eq. 10 normalized to [0, 1]; 0 where `bad` (no depth or an invalid neighbour)."""
    c = (cfg.alpha / (1.0 + cfg.beta * G) + cfg.gamma / (1.0 + cfg.delta * sigma)) / (cfg.alpha + cfg.gamma)
    return torch.where(bad, 0.0, c)


def confidence_padded(Dp: torch.Tensor, fx: torch.Tensor, fy: torch.Tensor, cfg: FuseConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """C (N,H,W) in [0,1] and the depth slope (m per pixel) of the image inside Dp (pad_depth); fx, fy (N,1,1)."""
    G, sigma, slope, bad = depth_statistics_padded(Dp, fx, fy, cfg)
    return confidence_from_stats(G, sigma, bad, cfg), slope


def measurement_confidence(depth: torch.Tensor, K: torch.Tensor, cfg: FuseConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """C (N,H,W) in [0,1] and the depth slope (N,H,W, m per pixel) for depth (N,H,W) m and K (N,3,3)."""
    G, sigma, slope, bad = depth_statistics(depth, K[:, 0, 0], K[:, 1, 1], cfg)
    return confidence_from_stats(G, sigma, bad, cfg), slope


def gate(conf: torch.Tensor, cfg: FuseConfig) -> torch.Tensor:
    """Eq. 14: the pixels whose measurement is kept (C > tau)."""
    return conf > cfg.tau
