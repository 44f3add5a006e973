"""The SSIM loss in torch: the reference twin of ``gavatar_cl.ops.ssim`` (and the metric
that evaluation reports)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from gavatar_cl.checks import validate_ssim_inputs
from gavatar_cl.constants import SSIM_C1, SSIM_C2, SSIM_WINDOW
from gavatar_cl.windows import gauss_window


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = SSIM_WINDOW) -> torch.Tensor:
    """Mean SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K = 0.01, 0.03) of
    images in [0, 1], [B, C, H, W] -> [B]. Differentiable; 'same' zero padding as the
    3DGS code uses."""
    validate_ssim_inputs(a, b, window, float32_cpu=False)
    c = a.shape[1]
    g = gauss_window(window, dtype=a.dtype).to(a.device)
    k = (g[:, None] * g[None, :]).expand(c, 1, window, window).contiguous()

    def filt(x):
        return F.conv2d(x, k, padding=window // 2, groups=c)

    mu_a, mu_b = filt(a), filt(b)
    s_aa = filt(a * a) - mu_a * mu_a
    s_bb = filt(b * b) - mu_b * mu_b
    s_ab = filt(a * b) - mu_a * mu_b
    m = ((2 * mu_a * mu_b + SSIM_C1) * (2 * s_ab + SSIM_C2)) / (
        (mu_a * mu_a + mu_b * mu_b + SSIM_C1) * (s_aa + s_bb + SSIM_C2))
    return m.flatten(1).mean(1)


def photometric(pred: torch.Tensor, gt: torch.Tensor, window: int = SSIM_WINDOW):
    """Training's photometric terms, the twin of ``gavatar_cl.ops.ssim.photometric``:
    ``(ssim, l1_sum, sq_err_sum)``, each ``[B]``: the mean SSIM, the sum of ``|pred - gt|``
    (both differentiable) and the sum of ``(pred.clamp(0, 1) - gt) ** 2`` (no gradient)."""
    # L1 first, as training built its graph before: autograd then sums pred's gradient
    # terms in the same order (the same bits)
    l1 = (pred - gt).abs().flatten(1).sum(1)
    s = ssim(pred, gt, window)
    with torch.no_grad():
        se = ((pred.clamp(0, 1) - gt) ** 2).flatten(1).sum(1)
    return s, l1, se
