"""The SSIM loss on the kernels of ``kernels/ssim.cl``, as a torch autograd op.

The same function as the torch twin ``gavatar_cl.reference.ssim.ssim`` (11x11 Gaussian
window of sigma 1.5 applied separably, zero padding, C1 = 0.01^2, C2 = 0.03^2): the mean
SSIM per image, differentiable in both images. Forward and backward are fixed-order sums
(no atomics): bitwise identical from run to run on one device.
"""

from __future__ import annotations

import pyopencl as cl
import torch

from gavatar_cl.checks import validate_ssim_inputs
from gavatar_cl.cl.bridge import Transfer, f32, i32, round_up
from gavatar_cl.cl.device import Runtime, get_runtime
from gavatar_cl.constants import SSIM_WINDOW
from gavatar_cl.windows import gauss_window

STAGE = "ssim"


#: Pixels of a row per vector (the kernels' VEC): a CPU's 512-bit SIMD width (PoCL splits
#: it on narrower CPUs), a GPU's float8.
VEC_CPU, VEC_GPU = 16, 8


def _shape(rt: Runtime, w: int, h: int, p: int):
    """The pixel kernels' launch (x in runs of VEC pixels, y, plane) and defines.

    On a CPU one work-item takes a whole row (RUN vectors) in a group of its own: a CPU
    device pays a dispatch per work-group and does not vectorise across work-items. On a
    GPU a work-item takes one vector, in groups of up to 256 sized from the device's
    limits."""
    if rt.is_cpu:
        return (1, h, p), (1, 1, 1), {"VEC": VEC_CPU, "RUN": -(-w // VEC_CPU)}
    xv = -(-w // VEC_GPU)
    limit = min(256, rt.max_work_group_size)
    sizes = rt.device.max_work_item_sizes
    lx = max(1, min(32, xv, limit, int(sizes[0])))
    ly = max(1, min(limit // lx, h, int(sizes[1])))
    return (round_up(xv, lx), round_up(h, ly), p), (lx, ly, 1), {"VEC": VEC_GPU, "RUN": 1}


class _SSIM(torch.autograd.Function):
    """float32 contiguous CPU images a, b [B,C,H,W] -> mean SSIM [B]."""

    @staticmethod
    def forward(ctx, a, b, window: int):
        rt = get_runtime()
        bsz, c, h, w = a.shape
        p = bsz * c
        grad = a.requires_grad or b.requires_grad
        inv = f32(1.0 / (c * h * w))
        out = torch.empty(bsz)
        coef_keep = None
        wts = rt.alloc(4 * window)
        cl.enqueue_copy(rt.queue, wts, gauss_window(window).numpy())
        gs, ls, layout = _shape(rt, w, h, p)
        var = {"WIN": window, "COEF": int(grad), **layout}
        with Transfer(rt) as tr:
            hbuf = rt.alloc(4 * 5 * p * h * w)
            mbuf = rt.alloc(4 * p * h * w)
            coef = rt.alloc(4 * 4 * p * h * w) if grad else rt.dummy
            rows = rt.alloc(4 * p * h)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_hpass", var), gs, ls, i32(w), i32(h),
                      tr.input(a.detach()), tr.input(b.detach()), wts, hbuf)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_vpass", var), gs, ls, i32(w), i32(h),
                      hbuf, wts, inv, mbuf, coef)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_rowsum", var), (h, p), None, i32(w),
                      i32(h), mbuf, rows)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_mean", var), (bsz,), None, i32(c * h),
                      inv, rows, tr.output(out))
            if grad:
                coef_keep = coef  # a pooled device buffer, back to the pool with ctx
        ctx.coef, ctx.wts, ctx.window = coef_keep, wts, window
        ctx.save_for_backward(a, b)
        return out

    @staticmethod
    def backward(ctx, g):
        a, b = ctx.saved_tensors
        need_a, need_b = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if not (need_a or need_b):
            return None, None, None
        rt = get_runtime()
        bsz, c, h, w = a.shape
        p = bsz * c
        # d/db is d/da with the images' roles swapped: one pass gives both
        da = torch.empty_like(a)
        db = torch.empty_like(b) if need_b else None
        gs, ls, layout = _shape(rt, w, h, p)
        var = {"WIN": ctx.window, "GRAD_B": int(need_b), **layout}
        with Transfer(rt) as tr:
            hc = rt.alloc(4 * 4 * p * h * w)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_hpass_grad", var), gs, ls, i32(w),
                      i32(h), ctx.coef, ctx.wts, hc)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_vpass_grad", var), gs, ls, i32(w),
                      i32(h), i32(c), hc, tr.input(a.detach()), tr.input(b.detach()),
                      tr.input(g.detach().to(torch.float32).contiguous()), ctx.wts,
                      tr.output(da), tr.output(db) if need_b else rt.dummy)
        return da if need_a else None, db, None


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = SSIM_WINDOW) -> torch.Tensor:
    """Mean SSIM of images in [0, 1], ``[B, C, H, W]`` (float32 CPU tensors) -> ``[B]``;
    differentiable in ``a`` and ``b``. ``window``: the odd Gaussian window size."""
    validate_ssim_inputs(a, b, window, float32_cpu=True)
    return _SSIM.apply(a.contiguous(), b.contiguous(), int(window))
