/* sort_bucket.cl -- the second half of a split sort: sort each bucket of pairs, stable.
 *
 * gavatar_cl/ops/sort.py's split plan first runs one reduce-then-scan pass of sort.cl on the
 * TOP digit of the keys (bits [low_bits, key_bits)): the pairs then lie in num_buckets
 * contiguous buckets, bucket d holding the pairs whose top digit is d, in input order. This
 * kernel sorts every bucket by the remaining low_bits bits, which finishes the sort:
 *
 *   radix_bucket_sort  global (num_buckets,), local (1,) or any
 *                      in/out:  keys[n], vals[n]: bucket-ordered in, sorted out
 *                      scratch: keys_tmp[n], vals_tmp[n] (a bucket uses only its own range)
 *                      in:      hist, the split pass's scanned digit-major matrix
 *                               (num_buckets rows of num_blocks): bucket d spans
 *                               [hist[d * num_blocks], hist[(d + 1) * num_blocks]), the last
 *                               one ends at n
 *
 * One work-item sorts one bucket with LSD passes of LOCAL_BITS bits, sequentially, so it is
 * stable with no atomics or barriers. A bucket of random keys is small (n / num_buckets
 * pairs: ~6 KiB at n = 2^20), so its passes run in cache; only the split pass scatters
 * across the whole array (on a CPU that scatter, one DRAM miss per output line, is what a
 * pass of plain LSD costs). Every pass's digit counts are order independent, so one read of
 * the bucket counts all of them; a pass whose digit is the same for the whole bucket (equal
 * keys, a constant key field) is skipped. Positions come from counts of the bucket itself, so
 * stores stay inside [begin, end) whatever hist holds (hist is clamped to n).
 * Skewed keys make big buckets: still correct, but a bucket's passes then stream through
 * memory on one work-item.
 *
 * Defines: KEY64 (0/1), LOCAL_BITS (digit width, 8 in use), LOCAL_PASSES (passes for
 * low_bits: ceil(low_bits / LOCAL_BITS), at least 1).
 * OpenCL C 1.2; no atomics, no subgroups, no fixed work-group size.
 */

#ifndef KEY64
#define KEY64 0
#endif
#ifndef LOCAL_BITS
#define LOCAL_BITS 8
#endif
#ifndef LOCAL_PASSES
#define LOCAL_PASSES 4
#endif
#define LRADIX (1u << LOCAL_BITS)

#if KEY64
typedef ulong sort_key_t;
#else
typedef uint sort_key_t;
#endif

/* One stable counting-sort pass of [begin, end) from src to dst; first[] holds each digit's
 * first slot and is advanced. */
static void bucket_pass(__global const sort_key_t *sk, __global const uint *sv,
                        __global sort_key_t *dk, __global uint *dv, uint begin, uint end,
                        uint shift, uint mask, uint *first)
{
    for (uint i = begin; i < end; ++i) {
        sort_key_t k = sk[i];
        uint q = first[(uint)(k >> shift) & mask]++;
        dk[q] = k;
        dv[q] = sv[i];
    }
}

__kernel void radix_bucket_sort(__global sort_key_t *keys, __global uint *vals,
                                __global sort_key_t *keys_tmp, __global uint *vals_tmp,
                                __global const uint *hist, uint n, uint num_blocks,
                                uint num_buckets, uint low_bits)
{
    uint d = (uint)get_global_id(0);
    if (d >= num_buckets)
        return;
    uint begin = hist[(size_t)d * num_blocks];
    uint end = d + 1u < num_buckets ? hist[(size_t)(d + 1u) * num_blocks] : n;
    begin = begin < n ? begin : n;
    end = end < n ? end : n;
    if (end <= begin + 1u)
        return;
    uint m = end - begin;

    uint mask[LOCAL_PASSES];
    for (uint p = 0u; p < LOCAL_PASSES; ++p) {
        uint shift = p * LOCAL_BITS;
        uint width = shift < low_bits ? low_bits - shift : 0u;
        mask[p] = (1u << (width < LOCAL_BITS ? width : LOCAL_BITS)) - 1u;
    }
    uint cnt[LOCAL_PASSES][LRADIX];
    for (uint p = 0u; p < LOCAL_PASSES; ++p)
        for (uint r = 0u; r < LRADIX; ++r)
            cnt[p][r] = 0u;
    for (uint i = begin; i < end; ++i) {
        sort_key_t k = keys[i];
#pragma unroll
        for (uint p = 0u; p < LOCAL_PASSES; ++p)
            cnt[p][(uint)(k >> (p * LOCAL_BITS)) & mask[p]]++;
    }

    /* Ping-pong between the data and the scratch range; in_tmp: the bucket is in scratch. */
    int in_tmp = 0;
#pragma unroll
    for (uint p = 0u; p < LOCAL_PASSES; ++p) {
        /* counts -> first slot of each digit; a digit holding all m pairs: nothing moves */
        uint run = begin;
        int trivial = 0;
        for (uint r = 0u; r < LRADIX; ++r) {
            uint c = cnt[p][r];
            trivial |= c == m;
            cnt[p][r] = run;
            run += c;
        }
        if (trivial)
            continue;
        if (in_tmp)
            bucket_pass(keys_tmp, vals_tmp, keys, vals, begin, end, p * LOCAL_BITS, mask[p],
                        cnt[p]);
        else
            bucket_pass(keys, vals, keys_tmp, vals_tmp, begin, end, p * LOCAL_BITS, mask[p],
                        cnt[p]);
        in_tmp = !in_tmp;
    }
    if (in_tmp) {
        for (uint i = begin; i < end; ++i) {
            keys[i] = keys_tmp[i];
            vals[i] = vals_tmp[i];
        }
    }
}
