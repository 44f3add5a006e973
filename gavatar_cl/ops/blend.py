"""Stage 4, blending: autograd Function over kernels/blend_fwd.cl and blend_bwd.cl."""

from __future__ import annotations

import os

import numpy as np
import torch

from gavatar_cl.binning import Binning
from gavatar_cl.cl import get_runtime
from gavatar_cl.cl.bridge import Transfer, f32, host_zeros, i32, lanes_launch
from gavatar_cl.cl.staging import staged
from gavatar_cl.constants import GRAD_SLOTS, SPLAT_RECORD, TILE
from gavatar_cl.settings import RasterSettings

NG = GRAD_SLOTS.width  # per-intersection gradient: mean2d(2) conic(3) opacity(1) colour(3)
REC = SPLAT_RECORD.width  # floats per packed splat record


def blend_rows(rt) -> int:
    """The blend's layout: 0 for the row-vector kernels (CPUs: one work-item per tile, rows
    as float16), else the tile rows per work-item of the scalar kernels (GPUs: 1, sixteen
    items per tile). ``GAVATAR_BLEND_ROWS`` overrides: vec, 1, 2, 4, 8 or 16."""
    env = os.environ.get("GAVATAR_BLEND_ROWS")
    if env:
        if env not in ("vec", "1", "2", "4", "8", "16"):
            raise ValueError(f"GAVATAR_BLEND_ROWS must be vec, 1, 2, 4, 8 or 16, got {env!r}")
        return 0 if env == "vec" else int(env)
    return 0 if rt.is_cpu else 1


def _launch_shape(rows: int, s: RasterSettings):
    items = 1 if rows == 0 else TILE // rows
    return (items, s.num_tiles), (items, 1)


def _variant(rows: int) -> tuple[str, dict]:
    return ("_vec", {}) if rows == 0 else ("", {"ROWS": rows})


def _pack(tr: Transfer, means2d, conics, opacities, colors, fixed):
    """Enqueue pack_splats: one record per Gaussian, which the walks read through the
    sorted intersections' gid (kernels/common.h: SPLAT_REC); returns its buffer, which the
    backward reuses. It comes from the buffer pool: fresh memory of this size would cost
    milliseconds of page faults."""
    rt = tr.rt
    n = means2d.shape[0]
    recs = rt.alloc(4 * REC * n)
    if n:
        lanes, gsize, lsize = lanes_launch(rt, n)
        k = rt.kernel("blend_fwd", "pack_splats",
                      {"FIXED_OPACITY": int(fixed is not None), "GLANES": lanes})
        tr.launch("blend", k, gsize, lsize, i32(n), tr.input(means2d.detach()),
                  tr.input(conics.detach()),
                  rt.dummy if fixed is not None else tr.input(opacities.detach()),
                  f32(fixed or 0.0), tr.input(colors.detach()), recs)
    return recs


def _common_args(tr: Transfer, recs_buf, bg, binning, s):
    gx, _ = s.grid
    bg = bg.detach().to(torch.float64).tolist()
    return [i32(s.image_width), i32(s.image_height), i32(gx), recs_buf,
            tr.input(binning.gid), tr.input(binning.ranges), f32(bg[0]), f32(bg[1]), f32(bg[2])]


class _Blend(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, bg, binning: Binning,
                settings: RasterSettings):
        rt = get_runtime()
        H, W = settings.image_height, settings.image_width
        fixed = settings.fixed_opacity
        image = torch.empty(3, H, W)
        final_T = torch.empty(H, W)
        n_contrib = torch.empty(H, W, dtype=torch.int32)
        n = means2d.shape[0]
        rows = blend_rows(rt)
        with Transfer(rt) as tr:
            recs = _pack(tr, means2d, conics, opacities, colors, fixed)
            suffix, var = _variant(rows)
            tr.launch("blend", rt.kernel("blend_fwd", "blend_fwd" + suffix, var),
                      *_launch_shape(rows, settings),
                      *_common_args(tr, recs, bg, binning, settings),
                      tr.output(image), tr.output(final_T), tr.output(n_contrib))
        ctx.binning, ctx.settings, ctx.rows = binning, settings, rows
        ctx.n, ctx.recs = n, recs  # a pooled device buffer, back to the pool with ctx
        ctx.save_for_backward(bg, final_T, n_contrib)
        ctx.mark_non_differentiable(n_contrib)
        # an output without a gradient arrives as None (host_zeros below), not as zeros
        # torch's thread pool fills: that pool stalls on a busy CPU (see checks.py)
        ctx.set_materialize_grads(False)
        return image, final_T, n_contrib

    @staticmethod
    def backward(ctx, g_image, g_T, _gn):
        bg, final_T, n_contrib = ctx.saved_tensors
        need = ctx.needs_input_grad
        b, s = ctx.binning, ctx.settings
        n, m = ctx.n, b.num_intersections
        fixed = s.fixed_opacity
        if g_image is None:
            g_image = host_zeros(3, s.image_height, s.image_width)
        if g_T is None:
            g_T = host_zeros(s.image_height, s.image_width)
        # numpy: cheaper than torch's threaded reduction on a busy CPU (see checks.py)
        g_bg = torch.from_numpy(np.einsum("chw,hw->c", g_image.numpy(), final_T.numpy())) \
            if need[4] else None
        geom, opac, col = need[0] or need[1], need[2] and fixed is None, need[3]
        if n == 0 or m == 0 or not (geom or opac or col):
            z = host_zeros
            return (z(n, 2) if need[0] else None, z(n, 3) if need[1] else None,
                    z(n) if opac else None, z(n, 3) if col else None, g_bg, None, None)
        rt = get_runtime()
        var = {"EXACT_ALPHA_GRAD": int(s.exact_alpha_grad), "GRAD_GEOM": int(geom),
               "GRAD_OPACITY": int(opac), "GRAD_COLOR": int(col)}
        suffix, rows_var = _variant(ctx.rows)
        # reduce_slots writes dL/d(means2d [n,2], conics [n,3], opacities [n], colors [n,3])
        # one after another into one allocation: contiguous views, one fresh allocation
        flat = torch.empty(NG * n)
        d_m2d, d_con = flat[:2 * n].view(n, 2), flat[2 * n:5 * n].view(n, 3)
        d_opac, d_col = flat[5 * n:6 * n], flat[6 * n:].view(n, 3)
        with Transfer(rt) as tr:
            # every slot is written by its tile's work-group (zeros past the tile's last
            # contributor): no fill
            slot_grads = rt.alloc(4 * NG * m)
            tr.launch("backward", rt.kernel("blend_bwd", "blend_bwd" + suffix,
                                            {**var, **rows_var}),
                      *_launch_shape(ctx.rows, s),
                      *_common_args(tr, ctx.recs, bg, b, s),
                      tr.input(final_T), tr.input(n_contrib),
                      tr.input(g_image.contiguous()), tr.input(g_T.contiguous()),
                      tr.input(b.slots), slot_grads)
            tr.launch_items("backward", rt.kernel("blend_bwd", "reduce_slots", var), n,
                      i32(n), tr.input(b.slot_offset), tr.input(b.tiles), slot_grads,
                      tr.output(flat))
        return (d_m2d if need[0] else None, d_con if need[1] else None,
                d_opac if opac else None, d_col if col else None, g_bg, None, None)


@staged
def blend(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor | None,
          colors: torch.Tensor, bg: torch.Tensor, binning: Binning, settings: RasterSettings):
    """Blend the binned splats front to back.

    Returns ``image[3,H,W]``, ``final_T[H,W]`` (transmittance left, 1 - alpha) and
    ``n_contrib[H,W]``. ``image`` and ``final_T`` are differentiable in means2d, conics,
    opacities, colors and bg.
    ``opacities`` is ignored (and may be None) when ``settings.fixed_opacity`` is set.
    The tensors may lie on any torch device, all on one; the results go back to it.
    """
    return _Blend.apply(means2d, conics, opacities, colors, bg, binning, settings)
