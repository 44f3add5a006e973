/* sort.cl -- stable LSD radix sort of (key, value) pairs, one digit per pass.
 *
 * Keys: uint (KEY64=0) or ulong (KEY64=1); values: uint. A pass sorts by the digit
 * (key >> shift) & mask, with mask < RADIX = 2^RADIX_BITS; gavatar_cl/ops/sort.py runs the
 * passes from the low digit up (as many as key_bits needs), ping-ponging buffer pairs.
 *
 * The n pairs are cut into num_blocks contiguous blocks of block_size (the last may be short
 * or empty). One work-item owns one block and walks it sequentially, which is what makes the
 * pass stable and deterministic with no atomics:
 *
 *   radix_hist     global (num_blocks,), local (1,) or any
 *                  in:  keys[n]
 *                  out: hist[d * num_blocks + b] = count of digit d in block b
 *                       (hist holds RADIX * num_blocks uints)
 *   (exclusive scan of hist[RADIX * num_blocks], digit-major: kernels/scan.cl)
 *                  hist[d * num_blocks + b] = first output slot of digit d from block b
 *   radix_scatter  global (num_blocks,), local (1,) or any
 *                  in:  keys_in[n], vals_in[n], scanned hist (raw hist if SCAN_IN_SCATTER)
 *                  out: keys_out[n], vals_out[n], pairs ordered by digit, ties in input order
 *
 * Digit-major order means every block's digit-d run lands after all smaller digits and after
 * the digit-d runs of the blocks before it: exactly the stable order. On a CPU device a
 * work-item is a plain loop, so a few blocks per compute unit stream their input in order and
 * keep RADIX private counters hot in L1. Every store is bounds-checked against n, so a
 * histogram that does not match the data (a caller's error) cannot write out of bounds.
 *
 * The split plan of ops/sort.py runs one pass of these on the top digit only (bucketing the
 * pairs), then kernels/sort_bucket.cl sorts each bucket.
 *
 * Defines: KEY64 (0/1), RADIX_BITS (digit width, 1..11 in use), SCAN_IN_SCATTER (0/1: the
 * scatter scans the raw histogram itself, so the scan launch is skipped; for few blocks).
 * OpenCL C 1.2; no atomics, no subgroups, no fixed work-group size.
 */

#ifndef KEY64
#define KEY64 0
#endif
#ifndef RADIX_BITS
#define RADIX_BITS 8
#endif
#define RADIX (1u << RADIX_BITS)
#ifndef SCAN_IN_SCATTER
#define SCAN_IN_SCATTER 0
#endif

#if KEY64
typedef ulong sort_key_t;
#else
typedef uint sort_key_t;
#endif

/* Block b covers [begin, end), clamped to n; 64-bit product so b * block_size cannot wrap. */
static uint block_edge(uint b, uint block_size, uint n)
{
    ulong e = (ulong)b * (ulong)block_size;
    return e < (ulong)n ? (uint)e : n;
}

static uint digit_of(sort_key_t k, uint shift, uint mask)
{
    return (uint)(k >> shift) & mask;
}

__kernel void radix_hist(__global const sort_key_t *keys, __global uint *hist,
                         uint n, uint block_size, uint num_blocks, uint shift, uint mask)
{
    uint b = (uint)get_global_id(0);
    if (b >= num_blocks)
        return;
    uint begin = block_edge(b, block_size, n);
    uint end = block_edge(b + 1u, block_size, n);

    /* Two interleaved counter sets: runs of equal digits (sorted or constant keys) would
     * otherwise chain every increment through the same memory word. */
    uint cnt0[RADIX];
    uint cnt1[RADIX];
    for (uint d = 0u; d < RADIX; ++d) {
        cnt0[d] = 0u;
        cnt1[d] = 0u;
    }
    uint i = begin;
    for (; i + 1u < end; i += 2u) {
        cnt0[digit_of(keys[i], shift, mask)]++;
        cnt1[digit_of(keys[i + 1u], shift, mask)]++;
    }
    if (i < end)
        cnt0[digit_of(keys[i], shift, mask)]++;
    for (uint d = 0u; d < RADIX; ++d)
        hist[d * num_blocks + b] = cnt0[d] + cnt1[d];
}

__kernel void radix_scatter(__global const sort_key_t *keys_in, __global const uint *vals_in,
                            __global sort_key_t *keys_out, __global uint *vals_out,
                            __global const uint *hist,
                            uint n, uint block_size, uint num_blocks, uint shift, uint mask)
{
    uint b = (uint)get_global_id(0);
    if (b >= num_blocks)
        return;
    uint begin = block_edge(b, block_size, n);
    uint end = block_edge(b + 1u, block_size, n);

    uint pos[RADIX];
#if SCAN_IN_SCATTER
    /* hist holds raw counts: every block scans the whole digit-major matrix itself and keeps
     * its own column. That is RADIX * num_blocks adds per block, cheaper than a separate
     * scan launch when there are only a few blocks (CPU); the host picks this only then. */
    uint running = 0u;
    for (uint d = 0u; d < RADIX; ++d) {
        __global const uint *row = hist + d * num_blocks;
        for (uint c = 0u; c < num_blocks; ++c) {
            if (c == b)
                pos[d] = running;
            running += row[c];
        }
    }
#else
    for (uint d = 0u; d < RADIX; ++d)
        pos[d] = hist[d * num_blocks + b];
#endif
    for (uint i = begin; i < end; ++i) {
        sort_key_t k = keys_in[i];
        uint p = pos[digit_of(k, shift, mask)]++;
        if (p < n) {
            keys_out[p] = k;
            vals_out[p] = vals_in[i];
        }
    }
}
