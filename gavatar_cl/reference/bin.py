"""Pure-torch twin of stage 2 (binning + sort): two stable torch sorts, depth then tile."""

from __future__ import annotations

import torch

from gavatar_cl.binning import Binning, count_intersections
from gavatar_cl.reference.project import tile_rect
from gavatar_cl.settings import RasterSettings


def bin_gaussians(means2d: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor,
                  tiles: torch.Tensor, settings: RasterSettings) -> Binning:
    """See gavatar_cl.ops.bin.bin_gaussians."""
    dev = means2d.device
    n = means2d.shape[0]
    m = count_intersections(tiles, settings.max_intersections)
    gx, gy = settings.grid
    i32 = dict(dtype=torch.int32, device=dev)
    tiles64 = tiles.to(torch.int64)
    slot_offset = (torch.cumsum(tiles64, 0) - tiles64).to(torch.int32)
    if m == 0:
        return Binning(torch.zeros(0, **i32), torch.zeros(settings.num_tiles, 2, **i32),
                       torch.zeros(0, **i32), slot_offset, tiles)
    rmin, rmax = tile_rect(means2d.detach(), radii.to(means2d.dtype), gx, gy)
    width = (rmax[:, 0] - rmin[:, 0]).clamp_min(1)
    g = torch.repeat_interleave(torch.arange(n, device=dev), tiles64)
    local = torch.arange(m, device=dev) - slot_offset.to(torch.int64)[g]
    tile_y = rmin[g, 1] + local // width[g]
    tile_x = rmin[g, 0] + local % width[g]
    tile_id = tile_y * gx + tile_x
    # slots are emission positions in Gaussian order; order = (tile, depth, Gaussian index)
    order = torch.sort(depths.detach()[g], stable=True).indices
    order = order[torch.sort(tile_id[order], stable=True).indices]
    sorted_tiles = tile_id[order]
    counts = torch.bincount(sorted_tiles, minlength=settings.num_tiles)
    ends = torch.cumsum(counts, 0)
    ranges = torch.stack([ends - counts, ends], 1).to(torch.int32)
    return Binning(g[order].to(torch.int32), ranges, order.to(torch.int32), slot_offset, tiles)
