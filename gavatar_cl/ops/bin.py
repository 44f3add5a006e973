"""Stage 2, tile binning and sorting (no gradients): kernels/bin.cl + ops/scan + ops/sort."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import torch

from gavatar_cl.binning import Binning, count_intersections
from gavatar_cl.cl import get_runtime
from gavatar_cl.cl.bridge import Transfer, host_zeros, i32
from gavatar_cl.cl.staging import staged
from gavatar_cl.ops.scan import exclusive_scan
from gavatar_cl.ops.sort import sort_pairs
from gavatar_cl.settings import RasterSettings


@staged
def bin_gaussians(means2d: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor,
                  tiles: torch.Tensor, settings: RasterSettings) -> Binning:
    """Sorted (tile, depth) intersection lists of the projected Gaussians.

    The inputs may lie on any torch device; the ``Binning`` stays in host memory, where
    the OpenCL blend reads it.
    """
    rt = get_runtime()
    n = int(means2d.shape[0])
    num_tiles = settings.num_tiles
    gx, gy = settings.grid
    m = count_intersections(tiles, settings.max_intersections)
    i32t = dict(dtype=torch.int32)
    gid = torch.empty(m, **i32t)
    ranges = host_zeros(num_tiles, 2, dtype=torch.int32)
    slots = torch.empty(m, **i32t)
    slot_offset = host_zeros(n, dtype=torch.int32)
    out = Binning(gid, ranges, slots, slot_offset, tiles)
    if m == 0:
        return out
    v = int(np.count_nonzero(tiles.numpy()))
    with Transfer(rt) as tr:
        b_tiles, b_m2d = tr.input(tiles), tr.input(means2d.detach())
        b_radii, b_depth = tr.input(radii), tr.input(depths.detach())
        isect_gid = rt.alloc(4 * m)
        b_slot_off = tr.output(slot_offset)
        if settings.sort_mode == "key64":
            offsets = b_slot_off  # Gaussian order: the emission offsets are the slots
            exclusive_scan(tr, b_tiles, offsets, n)
            keys, vals = rt.alloc(8 * m), rt.alloc(4 * m)
            tr.launch_items("bin", rt.kernel("bin", "emit_keys64"), n, i32(n), offsets,
                      b_tiles, b_m2d, b_radii, b_depth, i32(gx), i32(gy), keys, vals,
                      isect_gid)
            keys, vals = sort_pairs(tr, keys, vals, m, 32 + settings.tile_bits, key64=True)
            ranges_k = rt.kernel("bin", "tile_ranges", {"KEY64": 1})
        else:
            flags, pos = rt.alloc(4 * n), rt.alloc(4 * n)
            tr.launch_items("bin", rt.kernel("bin", "mark_visible"), n, i32(n), b_tiles,
                      flags)
            exclusive_scan(tr, flags, pos, n)
            dkeys, ids = rt.alloc(4 * v), rt.alloc(4 * v)
            tr.launch_items("bin", rt.kernel("bin", "compact_depth"), n, i32(n), b_tiles,
                      pos, b_depth, dkeys, ids)
            # positive floats: the sign bit is always 0, so 31 bits order the depths. Their
            # top bits (the exponent) take few values in a scene: plain LSD, not buckets.
            dkeys, ids = sort_pairs(tr, dkeys, ids, v, 31, key64=False, split=False)
            counts, offs = rt.alloc(4 * v), rt.alloc(4 * v)
            tr.launch_items("bin", rt.kernel("bin", "gather_counts"), v, i32(v), ids,
                      b_tiles, counts)
            exclusive_scan(tr, counts, offs, v)
            keys, vals = rt.alloc(4 * m), rt.alloc(4 * m)
            tr.launch_items("bin", rt.kernel("bin", "emit_tiles"), v, i32(v), ids, offs,
                      b_m2d, b_radii, i32(gx), i32(gy), keys, vals, isect_gid, b_slot_off)
            if settings.tile_bits:
                keys, vals = sort_pairs(tr, keys, vals, m, settings.tile_bits, key64=False)
            ranges_k = rt.kernel("bin", "tile_ranges")
        b_ranges = tr.output(ranges)
        b_slots = tr.output(slots)
        tr.launch_items("bin", ranges_k, m, i32(m), keys, vals, isect_gid, tr.output(gid),
                  b_ranges)
        cl.enqueue_copy(rt.queue, b_slots, vals, byte_count=4 * m)
    return out
