"""Pure-torch twin of stage 4 (blending), differentiable by autograd.

Unlike the kernel it evaluates every pixel of a tile against every splat of the tile's list
(graphdeco's loop, vectorised per batch of tiles), so it also checks the kernel's
per-row column filter. The T stop is a cumulative mask; the 0.99 cap is a clamp (exact) or
a straight-through clamp (graphdeco's gradient).
"""

from __future__ import annotations

import torch

from gavatar_cl.binning import Binning
from gavatar_cl.constants import ALPHA_MAX, ALPHA_MIN, T_MIN, TILE
from gavatar_cl.settings import RasterSettings

_BATCH_ELEMS = 1 << 22  # pixels x splats per batch of tiles: bounds the memory of a batch


def blend(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor | None,
          colors: torch.Tensor, bg: torch.Tensor, binning: Binning, settings: RasterSettings):
    """See gavatar_cl.ops.blend.blend."""
    return _blend(means2d, conics, opacities, colors, bg, binning, settings, None)


def threshold_band(means2d, conics, opacities, colors, bg, binning: Binning,
                   settings: RasterSettings, rel: float):
    """Where a float32 and a float64 blend may take different branches.

    Returns ``(pixels[H,W], gaussians[N])``: the pixels where some splat sits within
    relative distance ``rel`` of a discontinuity -- alpha at 1/255, the transmittance at the
    1e-4 stop, the exponent at 0, and (with ``exact_alpha_grad``, whose gradient jumps
    there) alpha at the 0.99 cap -- and the Gaussians that reach such a pixel, whose
    gradients a flipped branch changes. Tests compare the rest tightly.
    """
    with torch.no_grad():
        return _blend(means2d, conics, opacities, colors, bg, binning, settings, rel)


def _blend(means2d, conics, opacities, colors, bg, binning, settings, band_rel):
    dt, dev = means2d.dtype, means2d.device
    H, W = settings.image_height, settings.image_width
    gx, gy = settings.grid
    ranges = binning.ranges.to(torch.int64)
    counts = ranges[:, 1] - ranges[:, 0]
    if settings.fixed_opacity is not None:
        opac = torch.full((means2d.shape[0],), float(settings.fixed_opacity), dtype=dt,
                          device=dev)
    else:
        opac = opacities.reshape(-1)
    bg = bg.to(dt)
    # Per tile, the pixel grid; partial tiles are computed whole and cropped.
    ly, lx = torch.meshgrid(torch.arange(TILE, device=dev), torch.arange(TILE, device=dev),
                            indexing="ij")
    lx, ly = lx.reshape(-1), ly.reshape(-1)
    color_t = torch.zeros(gy * TILE, gx * TILE, 3, dtype=dt, device=dev)
    T_t = torch.ones(gy * TILE, gx * TILE, dtype=dt, device=dev)
    nc_t = torch.zeros(gy * TILE, gx * TILE, dtype=torch.int32, device=dev)
    color_t = color_t + bg  # tiles without splats show the background
    gauss_band = torch.zeros(means2d.shape[0], dtype=torch.bool, device=dev)
    tiles_nz = torch.nonzero(counts > 0).reshape(-1)
    order = tiles_nz[torch.argsort(counts[tiles_nz], descending=True)]  # largest first
    i = 0
    rows, cols, vals_c, vals_T, vals_n = [], [], [], [], []
    while i < order.numel():
        kmax = int(counts[order[i]])
        nb = max(1, _BATCH_ELEMS // (TILE * TILE * max(kmax, 1)))
        batch = order[i : i + nb]
        i += batch.numel()
        k = torch.arange(kmax, device=dev)
        valid = k[None, :] < counts[batch, None]                       # [B,K]
        idx = torch.where(valid, ranges[batch, 0:1] + k[None, :], torch.zeros_like(k))
        g = binning.gid.to(torch.int64)[idx]                             # [B,K]
        tx, ty = batch % gx, batch // gx
        pxs = (tx[:, None] * TILE + lx[None, :]).to(dt)                  # [B,P]
        pys = (ty[:, None] * TILE + ly[None, :]).to(dt)
        m = means2d[g]                                                   # [B,K,2]
        con = conics[g]
        dx = m[:, None, :, 0] - pxs[:, :, None]                          # [B,P,K]
        dy = m[:, None, :, 1] - pys[:, :, None]
        a, b, c = (con[:, None, :, j] for j in range(3))
        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
        raw = opac[g][:, None, :] * torch.exp(torch.clamp_max(power, 0.0))
        if settings.exact_alpha_grad:
            alpha = torch.clamp_max(raw, ALPHA_MAX)
        else:
            alpha = raw - torch.clamp_min(raw - ALPHA_MAX, 0.0).detach()
        with torch.no_grad():
            use = (power <= 0) & (alpha >= ALPHA_MIN) & valid[:, None, :]
            T_incl = torch.cumprod(torch.where(use, 1 - alpha, torch.ones_like(alpha)), -1)
            stop = use & (T_incl < T_MIN)
            use = use & (torch.cumsum(stop.to(torch.int32), -1) == 0)
            last = torch.where(use, k + 1, torch.zeros_like(k)).amax(-1)
            if band_rel is not None:
                reached = valid[:, None, :] & (torch.cumsum(stop.to(torch.int32), -1)
                                                - stop.to(torch.int32) == 0)
                near = ((raw / ALPHA_MIN - 1).abs() < band_rel) \
                    | ((T_incl / T_MIN - 1).abs() < band_rel) | (power.abs() < band_rel)
                if settings.exact_alpha_grad:
                    near = near | ((raw / ALPHA_MAX - 1).abs() < band_rel)
                pix_band = (near & reached).any(-1)                      # [B,P]
                touch = pix_band[:, :, None] & reached & (raw >= ALPHA_MIN * (1 - band_rel))
                hit = touch.any(1) & valid                               # [B,K]
                gauss_band[g[hit]] = True
                last = pix_band.to(torch.int32)
        alpha = torch.where(use, alpha, torch.zeros_like(alpha))
        trans = torch.cumprod(1 - alpha, -1)
        T_before = torch.cat([torch.ones_like(trans[..., :1]), trans[..., :-1]], -1)
        wgt = alpha * T_before                                           # [B,P,K]
        col = torch.einsum("bpk,bkc->bpc", wgt, colors[g])
        T_final = trans[..., -1]
        rows.append(pys.to(torch.int64))
        cols.append(pxs.to(torch.int64))
        vals_c.append(col + T_final[..., None] * bg)
        vals_T.append(T_final)
        vals_n.append(last.to(torch.int32))
    if rows:
        r, c = torch.cat(rows).reshape(-1), torch.cat(cols).reshape(-1)
        color_t = color_t.index_put((r, c), torch.cat(vals_c).reshape(-1, 3))
        T_t = T_t.index_put((r, c), torch.cat(vals_T).reshape(-1))
        nc_t = nc_t.index_put((r, c), torch.cat(vals_n).reshape(-1))
    if band_rel is not None:
        return nc_t[:H, :W] > 0, gauss_band
    if not rows:
        # no splat anywhere: the image is the background, yet it must stay a function of
        # the inputs (zero gradients), as the OpenCL op's output is
        link = sum(t.sum() * 0 for t in (means2d, conics, colors, bg) if t.requires_grad)
        color_t = color_t + link
    image = color_t[:H, :W].permute(2, 0, 1).contiguous()
    return image, T_t[:H, :W].contiguous(), nc_t[:H, :W].contiguous()
