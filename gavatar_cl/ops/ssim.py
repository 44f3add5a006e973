"""The SSIM loss on the kernels of ``kernels/ssim.cl``, as a torch autograd op.

The same function as the torch twin ``gavatar_cl.reference.ssim.ssim`` (11x11 Gaussian
window of sigma 1.5 applied separably, zero padding, C1 = 0.01^2, C2 = 0.03^2): the mean
SSIM per image, differentiable in both images. Forward and backward are fixed-order sums
(no atomics): bitwise identical from run to run on one device. :func:`photometric` is
training's loss pass: the SSIM with the L1 sum and the squared error (for PSNR) from the same
launches, and the L1 gradient added in the SSIM's backward kernel.
"""

from __future__ import annotations

import weakref

import numpy as np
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


#: Rows per band of the CPU's one-launch forward at the least: a band passes WIN - 1 rows
#: more horizontally than it keeps.
MIN_BAND = 16


def _bands(rt: Runtime, h: int, p: int) -> tuple[int, int]:
    """(rows per work-item, bands per plane) of the CPU's band kernels: about six bands per
    compute unit over the ``p`` planes (so the threads finish together), none under
    ``MIN_BAND`` rows."""
    per_plane = max(1, min(-(-6 * rt.compute_units // p), h // MIN_BAND))
    band = -(-h // per_plane)
    return band, -(-h // band)


#: The window's device buffer per runtime and window size: built once, not every call.
_WINDOWS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _window(rt: Runtime, window: int) -> cl.Buffer:
    bufs = _WINDOWS.setdefault(rt, {})
    buf = bufs.get(window)
    if buf is None:
        w = gauss_window(window).numpy()
        buf = cl.Buffer(rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR,
                        hostbuf=w)
        bufs[window] = buf
    return buf


def _forward(a: torch.Tensor, b: torch.Tensor, window: int, grad: bool, stats: bool):
    """The forward launches: (out [B] mean SSIM, or [3, B] with ``stats``: also the sums
    of |a - b| and of (clamp(a, 0, 1) - b)^2 per image; the backward's pooled coefficient
    buffer or None; the window's buffer)."""
    rt = get_runtime()
    bsz, c, h, w = a.shape
    p = bsz * c
    inv = f32(1.0 / (c * h * w))
    terms = 3 if stats else 1
    rows = torch.empty(terms, p * h)
    wts = _window(rt, window)
    gs, ls, layout = _shape(rt, w, h, p)
    var = {"WIN": window, "COEF": int(grad), "STATS": int(stats), **layout}
    with Transfer(rt) as tr:
        ba, bb = tr.input(a), tr.input(b)  # the bridge detaches (a view, no copy)
        coef = rt.alloc(4 * 4 * p * h * w) if grad else rt.dummy
        rbuf = tr.output(rows)
        if rt.is_cpu:  # one launch: bands of rows, the horizontal pass's rows in a ring;
            # a band a work-group (left to itself, PoCL puts them all in one: one thread)
            band, nb = _bands(rt, h, p)
            ring = rt.alloc(4 * nb * p * 5 * window * w)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_forward_rows", var), (nb, p), (1, 1),
                      i32(w), i32(h), i32(band), ba, bb, wts, inv, coef, rbuf, ring)
        else:
            hbuf = rt.alloc(4 * 5 * p * h * w)
            mbuf = rt.alloc(4 * p * h * w)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_hpass", var), gs, ls, i32(w), i32(h),
                      ba, bb, wts, hbuf)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_vpass", var), gs, ls, i32(w), i32(h),
                      hbuf, wts, inv, mbuf, coef)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_rowsum", var), (h, p), None, i32(w),
                      i32(h), mbuf, ba, bb, rbuf)
    # Each image's C*H row sums in row order, in float32 (add.accumulate adds one term
    # at a time), then the SSIM's times 1 / (C H W): the order ssim.cl's header gives. On
    # the host: a launch for 3 x B sums of a few hundred terms costs more than the sums.
    sums = np.add.accumulate(rows.numpy().reshape(terms, bsz, c * h), axis=2)[..., -1]
    sums[0] *= inv
    out = torch.from_numpy(np.ascontiguousarray(sums))
    # coef: a pooled device buffer, back to the pool when the autograd context goes
    return (out if stats else out[0]), (coef if grad else None), wts


def _backward(ctx, g: torch.Tensor | None, gl: torch.Tensor | None):
    """da, db (None where not needed) for dL/d mean SSIM ``g`` [B] and dL/d the |a - b|
    sums ``gl`` [B] (None: not part of the loss)."""
    a, b = ctx.saved_tensors
    need_a, need_b = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    rt = get_runtime()
    bsz, c, h, w = a.shape
    p = bsz * c
    # d/db is d/da with the images' roles swapped: one pass gives both
    da = torch.empty_like(a)
    db = torch.empty_like(b) if need_b else None
    gs, ls, layout = _shape(rt, w, h, p)
    var = {"WIN": ctx.window, "GRAD_B": int(need_b), "L1": int(gl is not None), **layout}
    g = torch.zeros(bsz) if g is None else g.detach().to(torch.float32).contiguous()
    with Transfer(rt) as tr:
        args = (tr.input(a), tr.input(b), tr.input(g),
                rt.dummy if gl is None else
                tr.input(gl.detach().to(torch.float32).contiguous()),
                ctx.wts, tr.output(da), tr.output(db) if need_b else rt.dummy)
        if rt.is_cpu:  # one launch, as the forward
            band, nb = _bands(rt, h, p)
            ring = rt.alloc(4 * nb * p * 4 * ctx.window * w)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_backward_rows", var), (nb, p), (1, 1),
                      i32(w), i32(h), i32(c), i32(band), ctx.coef, *args, ring)
        else:
            hc = rt.alloc(4 * 4 * p * h * w)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_hpass_grad", var), gs, ls, i32(w),
                      i32(h), ctx.coef, ctx.wts, hc)
            tr.launch(STAGE, rt.kernel(STAGE, "ssim_vpass_grad", var), gs, ls, i32(w),
                      i32(h), i32(c), hc, *args)
    return (da if need_a else None), db


class _SSIM(torch.autograd.Function):
    """float32 contiguous CPU images a, b [B,C,H,W] -> mean SSIM [B]."""

    @staticmethod
    def forward(ctx, a, b, window: int):
        grad = a.requires_grad or b.requires_grad
        out, ctx.coef, ctx.wts = _forward(a, b, window, grad, stats=False)
        ctx.window = window
        ctx.save_for_backward(a, b)
        return out

    @staticmethod
    def backward(ctx, g):
        if not (ctx.needs_input_grad[0] or ctx.needs_input_grad[1]):
            return None, None, None
        return *_backward(ctx, g, None), None


class _Photometric(torch.autograd.Function):
    """float32 contiguous CPU images a, b [B,C,H,W] -> (mean SSIM [B], sum |a - b| [B],
    sum (clamp(a, 0, 1) - b)^2 [B], the last not differentiable)."""

    @staticmethod
    def forward(ctx, a, b, window: int):
        grad = a.requires_grad or b.requires_grad
        out, ctx.coef, ctx.wts = _forward(a, b, window, grad, stats=True)
        ctx.window = window
        ctx.save_for_backward(a, b)
        s, l1, se = out.unbind(0)
        ctx.mark_non_differentiable(se)
        return s, l1, se

    @staticmethod
    def backward(ctx, g, gl, _gse):
        if not (ctx.needs_input_grad[0] or ctx.needs_input_grad[1]) or (
                g is None and gl is None):
            return None, None, None
        return *_backward(ctx, g, gl), None


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = SSIM_WINDOW) -> torch.Tensor:
    """Mean SSIM of images in [0, 1], ``[B, C, H, W]`` (float32 CPU tensors) -> ``[B]``;
    differentiable in ``a`` and ``b``. ``window``: the odd Gaussian window size."""
    validate_ssim_inputs(a, b, window, float32_cpu=True)
    return _SSIM.apply(a.contiguous(), b.contiguous(), int(window))


def photometric(pred: torch.Tensor, gt: torch.Tensor, window: int = SSIM_WINDOW):
    """Training's photometric terms in one pass over the images (float32 CPU ``[B, C, H,
    W]``): ``(ssim, l1_sum, sq_err_sum)``, each ``[B]``: the mean SSIM (as :func:`ssim`),
    the sum of ``|pred - gt|`` (both differentiable in ``pred`` and ``gt``; L1's gradient
    is torch's ``sign``) and the sum of ``(pred.clamp(0, 1) - gt) ** 2`` (for PSNR; no
    gradient). Sums per row in order, then over the rows in order: deterministic."""
    validate_ssim_inputs(pred, gt, window, float32_cpu=True)
    return _Photometric.apply(pred.contiguous(), gt.contiguous(), int(window))
