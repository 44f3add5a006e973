/* bin.cl -- stage 2: tile binning. Turns projected Gaussians into (tile, depth)-ordered
 * intersection lists. All kernels are 1D, one work-item per element, any local size.
 *
 * Two layouts share these kernels (ops/bin.py strings them together):
 *  depth-first (default): visible Gaussians are compacted (mark_visible + scan +
 *    compact_depth), sorted by the 31 bits of their depth (positive floats: the sign bit is
 *    always 0), then emitted in depth order (gather_counts + scan + emit_tiles) with 32-bit
 *    tile keys, and stably sorted by only bits(num_tiles) bits.
 *  key64 (graphdeco's): emit_keys64 writes tile << 32 | depth bits per intersection, in
 *    Gaussian order, sorted on 32 + bits(num_tiles) bits.
 * Either way each intersection's value is its slot: the position where it was emitted.
 * Every Gaussian's slots are contiguous ([slot_offset[g], + tiles[g])), which lets the
 * backward sum per-intersection gradients per Gaussian in a fixed order, without atomics.
 * tile_ranges then maps sorted intersections to Gaussians and marks each tile's [start, end).
 */
#include "common.h"

__kernel void mark_visible(const int n, __global const int *tiles, __global int *flags)
{
    int i = get_global_id(0);
    if (i < n) flags[i] = tiles[i] > 0 ? 1 : 0;
}

/* in: tiles[n], pos[n] (exclusive scan of mark_visible), depths[n]
 * out: keys[V] (depth bits), ids[V] (Gaussian index), in index order */
__kernel void compact_depth(const int n, __global const int *tiles, __global const int *pos,
                            __global const float *depths, __global uint *keys,
                            __global uint *ids)
{
    int i = get_global_id(0);
    if (i >= n || tiles[i] == 0) return;
    int p = pos[i];
    keys[p] = as_uint(depths[i]);
    ids[p] = (uint)i;
}

/* counts[r] = tiles[ids[r]] for the depth-sorted visible Gaussians */
__kernel void gather_counts(const int v, __global const uint *ids, __global const int *tiles,
                            __global int *counts)
{
    int r = get_global_id(0);
    if (r < v) counts[r] = tiles[ids[r]];
}

inline void rect_of(int g, __global const float *means2d, __global const int *radii,
                    int grid_x, int grid_y, int2 *rmin, int2 *rmax)
{
    tile_rect(LD2(g, means2d), (float)radii[g], grid_x, grid_y, rmin, rmax);
}

/* Depth-first emission: rank r (depth order) writes its tiles (row-major) at offsets[r]. */
__kernel void emit_tiles(const int v, __global const uint *ids, __global const int *offsets,
                         __global const float *means2d, __global const int *radii,
                         const int grid_x, const int grid_y, __global uint *keys,
                         __global uint *slots, __global int *isect_gid,
                         __global int *slot_offset)
{
    int r = get_global_id(0);
    if (r >= v) return;
    int g = (int)ids[r];
    int off = offsets[r];
    slot_offset[g] = off;
    int2 rmin, rmax;
    rect_of(g, means2d, radii, grid_x, grid_y, &rmin, &rmax);
    for (int y = rmin.y; y < rmax.y; ++y)
        for (int x = rmin.x; x < rmax.x; ++x, ++off) {
            keys[off] = (uint)(y * grid_x + x);
            slots[off] = (uint)off;
            isect_gid[off] = g;
        }
}

/* graphdeco's layout: Gaussian g writes tile << 32 | depth bits at offsets[g]. */
__kernel void emit_keys64(const int n, __global const int *offsets,
                          __global const int *tiles, __global const float *means2d,
                          __global const int *radii, __global const float *depths,
                          const int grid_x, const int grid_y, __global ulong *keys,
                          __global uint *slots, __global int *isect_gid)
{
    int g = get_global_id(0);
    if (g >= n || tiles[g] == 0) return;
    int off = offsets[g];
    ulong d = (ulong)as_uint(depths[g]);
    int2 rmin, rmax;
    rect_of(g, means2d, radii, grid_x, grid_y, &rmin, &rmax);
    for (int y = rmin.y; y < rmax.y; ++y)
        for (int x = rmin.x; x < rmax.x; ++x, ++off) {
            keys[off] = ((ulong)(y * grid_x + x) << 32) | d;
            slots[off] = (uint)off;
            isect_gid[off] = g;
        }
}

/* in: sorted keys[m] (tile in the low 32 bits, or in the high 32 with KEY64), sorted
 * slots[m], isect_gid[m] (by slot). out: gid[m] (Gaussian of each sorted intersection),
 * ranges[num_tiles, 2] (must be zeroed before: empty tiles stay [0, 0)). */
#ifdef KEY64
#define KEY_T ulong
#define TILE_OF(k) ((int)((k) >> 32))
#else
#define KEY_T uint
#define TILE_OF(k) ((int)(k))
#endif
__kernel void tile_ranges(const int m, __global const KEY_T *keys, __global const uint *slots,
                          __global const int *isect_gid, __global int *gid,
                          __global int *ranges)
{
    int j = get_global_id(0);
    if (j >= m) return;
    gid[j] = isect_gid[slots[j]];
    int t = TILE_OF(keys[j]);
    if (j == 0) ranges[2 * t] = 0;
    else {
        int tp = TILE_OF(keys[j - 1]);
        if (tp != t) {
            ranges[2 * tp + 1] = j;
            ranges[2 * t] = j;
        }
    }
    if (j == m - 1) ranges[2 * t + 1] = m;
}
