"""The photometric loss terms every optimisation of the avatar's images shares: both
training stages and the refinement of test poses (:mod:`gavatar_cl.train.motion`)."""

from __future__ import annotations

import contextlib

import torch

from gavatar_cl.backend import stages


def image_terms(cfg, pred: torch.Tensor, gt: torch.Tensor, lpips_net, lpips_on: bool,
                backend: str | None = None, metrics: dict | None = None) -> dict:
    """The photometric terms {name: (weight, value)}: L1 and D-SSIM (weights ``cfg.w_l1``,
    ``cfg.w_dssim``), and LPIPS (``cfg.w_lpips``) when ``lpips_net`` is given and on. L1
    and D-SSIM from one pass of ``backend``'s photometric stage (the fused kernels on
    "opencl", the torch twin on "torch"); ``metrics``, when given, receives "mse": the
    per-image mean squared error of ``pred.clamp(0, 1)`` from the same pass (for PSNR)."""
    s, l1_sum, se = stages(backend).photometric(pred, gt)
    if metrics is not None:  # the per-image size from the shape: no view op to ask it
        metrics["mse"] = se / (pred.numel() // pred.shape[0])
    # the sum / numel: torch's mean's gradient (g / numel), as before the fused pass
    terms = {"l1": (cfg.w_l1, l1_sum.sum() / pred.numel()),
             "dssim": (cfg.w_dssim, 1 - s.mean())}
    if lpips_net is not None:
        terms["lpips"] = (cfg.w_lpips if lpips_on else 0.0,
                          lpips_net(pred.clamp(0, 1), gt).mean() if lpips_on
                          else pred.new_zeros(()))
    return terms


def mean_square(x: torch.Tensor) -> torch.Tensor:
    """``(x ** 2).mean()`` as one dot product: one pass and no temporary of ``x``'s size.
    Its gradient has the same bits (``2 g x`` either way: ``g x + g x`` and ``g (2 x)`` are
    both exact doublings of ``g x``); the value differs from the elementwise form's only in
    the order of its float32 sum."""
    v = x.reshape(-1)
    with one_thread():
        return torch.dot(v, v) / v.numel()


@contextlib.contextmanager
def one_thread():
    """torch's CPU ops on one thread inside: for the loss's small reductions (0.5M floats)
    a parallel region saves next to nothing, and on oversubscribed cores it waits for a
    descheduled thread (a 0.5M-float dot measured 16 ms median on 2 threads at load 6,
    0.04 ms on one). The thread count is restored on exit."""
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


def frames(images: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``images[idx]`` (any per-frame tensor), a view (no copy) for a single frame."""
    if idx.numel() == 1:
        i = int(idx)  # a one-element tensor of any shape
        return images.narrow(0, i, 1)
    return images.index_select(0, idx.reshape(-1))


def weighted(terms: dict) -> torch.Tensor:
    """The loss: the sum of the terms with a non-zero weight, in the terms' order (0 when
    none has one). A weight of 1 takes the term as it is and the sum starts from the first
    term, not from 0: the same bits as ``sum(w * v ...)`` (``1 * v`` and ``0 + v`` are
    exact), two ops fewer on the loss's path and in its backward."""
    loss = None
    for w, v in terms.values():
        if not w:
            continue
        t = v if w == 1 else w * v
        loss = t if loss is None else loss + t
    return 0 if loss is None else loss
