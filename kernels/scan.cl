/* scan.cl -- exclusive prefix sum of 32-bit integers (int32 or uint32: the bits are the same
 * under two's-complement addition, so one kernel serves both; sums wrap modulo 2^32).
 *
 * Inputs:  src[n]                       32-bit integers
 * Outputs: dst[n]   dst[i] = src[0] + ... + src[i-1], dst[0] = 0 (dst may alias src)
 *          total[0] src[0] + ... + src[n-1] (written by scan_block)
 *
 * Two ways to run it (gavatar_cl/ops/scan.py picks one from n and the device):
 *
 *  - small n: one launch of scan_block over the whole array, global = local = (WG,).
 *  - large n: reduce-then-scan over C contiguous chunks of `chunk` entries each,
 *      scan_chunk_sums   global (C,), any local size  sums[c] = sum of chunk c
 *      scan_block        global = local = (WG,)       sums -> exclusive sums, total
 *      scan_chunk_apply  global (C,), any local size  sequential scan of chunk c from sums[c]
 *    Each work-item walks its own contiguous chunk sequentially: on a CPU device a
 *    work-item is a thread's loop, so this streams memory in order, and C only needs to be
 *    a few per compute unit. C and WG come from the device's limits at run time.
 *
 * Defines: WG (work-group size of scan_block, a power of two that the device allows).
 * OpenCL C 1.2, no atomics, no subgroups.
 */

#ifndef WG
#define WG 1
#endif

/* Sum of src[begin, end). */
static uint range_sum(__global const uint *src, uint begin, uint end)
{
    uint s = 0u;
    for (uint i = begin; i < end; ++i)
        s += src[i];
    return s;
}

/* dst[begin, end) = exclusive scan of src[begin, end) starting at `running`.
 * Reads each src[i] before writing dst[i], so dst may alias src. */
static uint range_scan(__global const uint *src, __global uint *dst,
                       uint begin, uint end, uint running)
{
    for (uint i = begin; i < end; ++i) {
        uint v = src[i];
        dst[i] = running;
        running += v;
    }
    return running;
}

/* Chunk boundaries clamped to n; computed in 64 bits so c * chunk cannot wrap. */
static uint chunk_begin(uint c, uint chunk, uint n)
{
    ulong b = (ulong)c * (ulong)chunk;
    return b < (ulong)n ? (uint)b : n;
}

__kernel void scan_chunk_sums(__global const uint *src, __global uint *sums,
                              uint n, uint chunk, uint num_chunks)
{
    uint c = (uint)get_global_id(0);
    if (c >= num_chunks)
        return;
    sums[c] = range_sum(src, chunk_begin(c, chunk, n), chunk_begin(c + 1u, chunk, n));
}

__kernel void scan_chunk_apply(__global const uint *src, __global uint *dst,
                               __global const uint *offsets,
                               uint n, uint chunk, uint num_chunks)
{
    uint c = (uint)get_global_id(0);
    if (c >= num_chunks)
        return;
    range_scan(src, dst, chunk_begin(c, chunk, n), chunk_begin(c + 1u, chunk, n), offsets[c]);
}

/* One work-group scans data[0, n) (in place when src == dst) and writes the total.
 * Work-item t owns the contiguous segment [t*seg, (t+1)*seg): it sums it, the WG partial
 * sums are scanned in local memory (Hillis-Steele, log2(WG) steps), then each work-item
 * rescans its segment from its offset. With WG == 1 (CPU) this is one sequential pass. */
__kernel void scan_block(__global const uint *src, __global uint *dst,
                         __global uint *total, uint n)
{
    uint t = (uint)get_local_id(0);
    uint seg = (n + WG - 1u) / WG;
    uint begin = chunk_begin(t, seg, n);
    uint end = chunk_begin(t + 1u, seg, n);
#if WG == 1
    uint offset = 0u;
    uint sum = range_scan(src, dst, begin, end, offset);
    total[0] = sum;
#else
    __local uint part[2][WG];
    uint own = range_sum(src, begin, end);
    part[0][t] = own;
    barrier(CLK_LOCAL_MEM_FENCE);
    uint cur = 0u;
    for (uint d = 1u; d < WG; d <<= 1) {
        uint v = part[cur][t];
        if (t >= d)
            v += part[cur][t - d];
        part[cur ^ 1u][t] = v;
        cur ^= 1u;
        barrier(CLK_LOCAL_MEM_FENCE);
    }
    uint inclusive = part[cur][t];
    range_scan(src, dst, begin, end, inclusive - own);
    if (t == WG - 1u)
        total[0] = inclusive;
#endif
}
