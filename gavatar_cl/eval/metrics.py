"""Image metrics: PSNR, SSIM, and a truth | render | error grid (evaluating a whole run is
:mod:`gavatar_cl.app.evaluate`)."""

from __future__ import annotations

import os

import numpy as np
import torch
import torch.nn.functional as F

from gavatar_cl.data import io


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """PSNR in dB of images in [0, 1] ([..., 3, H, W]), one value per leading index."""
    mse = ((a - b) ** 2).flatten(-3).mean(-1)
    return -10 * torch.log10(mse.clamp_min(1e-12))


def _gauss(size: int = 11, sigma: float = 1.5, dtype=torch.float32) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-x * x / (2 * sigma * sigma))
    return g / g.sum()


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 11) -> torch.Tensor:
    """Mean SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K = 0.01, 0.03) of
    images in [0, 1], [B, C, H, W] -> [B]. Differentiable; 'same' zero padding as the
    3DGS code uses."""
    c = a.shape[1]
    g = _gauss(window, dtype=a.dtype)
    k = (g[:, None] * g[None, :]).expand(c, 1, window, window).contiguous()

    def filt(x):
        return F.conv2d(x, k, padding=window // 2, groups=c)

    mu_a, mu_b = filt(a), filt(b)
    s_aa = filt(a * a) - mu_a * mu_a
    s_bb = filt(b * b) - mu_b * mu_b
    s_ab = filt(a * b) - mu_a * mu_b
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mu_a * mu_b + c1) * (2 * s_ab + c2)) / (
        (mu_a * mu_a + mu_b * mu_b + c1) * (s_aa + s_bb + c2))
    return m.flatten(1).mean(1)


def write_grid(path: str | os.PathLike, truth: torch.Tensor, render: torch.Tensor,
               max_rows: int = 4) -> None:
    """PNG grid, one row per frame: truth | render | error (|truth - render| x 4, clipped),
    written atomically. ``truth``/``render`` [B, 3, H, W] in [0, 1]."""
    rows = []
    for t, r in list(zip(truth, render, strict=True))[:max_rows]:
        err = ((t - r).abs().mean(0, keepdim=True) * 4).clamp(0, 1).expand(3, -1, -1)
        rows.append(torch.cat([t, r.clamp(0, 1), err], -1))
    img = torch.cat(rows, -2).permute(1, 2, 0).detach().numpy()
    io.write_png(path, (img * 255 + 0.5).astype(np.uint8))
