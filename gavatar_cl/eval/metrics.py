"""Image metrics: PSNR, SSIM (the torch twin of gavatar_cl.reference.ssim), and a truth |
render | error grid (evaluating a whole run is :mod:`gavatar_cl.app.evaluate`)."""

from __future__ import annotations

import os

import numpy as np
import torch

from gavatar_cl.data import io
from gavatar_cl.reference.ssim import ssim  # noqa: F401  (the metric is the torch twin)


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """PSNR in dB of images in [0, 1] ([..., 3, H, W]), one value per leading index."""
    return psnr_from_mse(((a - b) ** 2).flatten(-3).mean(-1))


def psnr_from_mse(mse: torch.Tensor) -> torch.Tensor:
    """PSNR in dB of images in [0, 1] from their mean squared errors."""
    return -10 * torch.log10(mse.clamp_min(1e-12))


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


def mask_box(mask: np.ndarray, size: int, pad: int = 2) -> tuple[int, int, int, int]:
    """The subject's bounding box (y0, y1, x0, x1), end-exclusive, in a ``size`` x ``size``
    render of the frame whose mask is ``mask`` ([H, W] uint8, 0 = background), grown by
    ``pad`` pixels and clipped; the whole frame when the mask is empty."""
    h, w = mask.shape[:2]
    ys, xs = np.nonzero(mask)
    if ys.size == 0:
        return 0, size, 0, size
    y0 = int(np.floor(ys.min() * size / h)) - pad
    y1 = int(np.ceil((ys.max() + 1) * size / h)) + pad
    x0 = int(np.floor(xs.min() * size / w)) - pad
    x1 = int(np.ceil((xs.max() + 1) * size / w)) + pad
    return max(0, y0), min(size, y1), max(0, x0), min(size, x1)


def box_metrics(render: torch.Tensor, truth: torch.Tensor,
                boxes: list[tuple[int, int, int, int]]) -> tuple[torch.Tensor, torch.Tensor]:
    """(PSNR [B], SSIM [B]) of each frame over its box (y0, y1, x0, x1) only."""
    ps, ss = [], []
    for r, t, (y0, y1, x0, x1) in zip(render, truth, boxes, strict=True):
        rc, tc = r[None, :, y0:y1, x0:x1], t[None, :, y0:y1, x0:x1]
        ps.append(psnr(rc, tc)[0])
        ss.append(ssim(rc, tc)[0])
    return torch.stack(ps), torch.stack(ss)
