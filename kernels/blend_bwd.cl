/* blend_bwd.cl -- stage 4 backward: the forward blend walked back to front.
 *
 * blend_bwd     global (TILE / ROWS, num_tiles), local (TILE / ROWS, 1), as blend_fwd. Each
 *   pixel recovers T by division by (1 - alpha) from final_T, starting at its last
 *   contributor (graphdeco's recursion, with the background term). Splats are taken in
 *   batches of TILE, back to front: each work-item writes its partial sums of each splat of
 *   the batch to local memory, then item i sums splat i's partials over the items in a
 *   fixed order and stores the splat's gradient in its intersection slot. (With ROWS = TILE
 *   there is one item: it stores its sums directly.) No atomics: identical inputs give
 *   bitwise-identical gradients.
 *   in : recs[n,REC], gid[m], ranges, bg (as blend_fwd), final_T[H,W], n_contrib[H,W],
 *        dL/dimage[3,H,W], dL/dfinal_T[H,W], slots[m]
 *   out: grads[m, NG] per intersection slot: dmean2d(2) dconic(3) dopacity dcolor(3), at
 *        the offsets GSLOT_* (constants.py: GRAD_SLOTS). Every slot is written by its
 *        tile (zeros for splats no pixel used), so the host fills nothing; gradients the
 *        variant does not compute are zeros.
 * reduce_slots  one work-item per Gaussian: sums its contiguous slots in order and writes
 *   dL/dmeans2d[n,2], dL/dconics[n,3], dL/dopacities[n], dL/dcolors[n,3] one after another
 *   into out[9n] (the variant's ones; the host returns views).
 *
 * Per pixel-splat pair the backward does the forward's alpha (exp included), one division,
 * and the terms below; graphdeco's per-pair work is cut three ways (blend_math.h):
 *   - the colour behind a splat is carried as one number per pixel, (colour behind) .
 *     dL/dpixel, not three channels and the deferred previous splat's four values;
 *   - the geometric gradient is summed as six moments of h = G dL/dalpha (h, h dx, h dy,
 *     h dx^2, h dx dy, h dy^2; constants.py: BWD_MOMENTS), which the splat's conic and
 *     opacity turn into dL/dmean2d and dL/dconic once per splat (store_grad), not per pair;
 *   - in the lane kernel, lanes the splat does not reach get alpha = 0, which leaves T and
 *     the colour behind unchanged by the arithmetic itself: one select per row, not one per
 *     state; and its eight moment sums are reduced across lanes together (hsum16x8).
 * Every pair before a pixel's last contributor (n_contrib) inside the splat's reach is
 * visited, the same pairs as the forward (which also visits the pair that stops a pixel).
 *
 * The lane kernel takes a splat's candidate columns on all sixteen rows at once as bits
 * (common.h: splat_row_bits16, cut to the rows with a pixel whose last contributor lies
 * past the splat), visits only the rows that have any, in order, and puts two consecutive
 * rows whose candidates fit in eight columns each into one float16. Its terms are added
 * into the lane sums as they lie (a lane's sum then mixes columns, which the per-splat sum
 * over the lanes does not mind): the order of a splat's additions depends on which rows
 * were paired, which the inputs decide, so the gradients stay bitwise deterministic but
 * are not an unpaired walk's to the last bit (within rounding: up to ~1e-6 of the largest
 * gradient on the bench scenes; putting the terms back to their columns cost 18 permutes
 * and 18 selects a pair, ~15 % of the kernel). Lanes with alpha = 0 leave every state and
 * sum as it was -- T times 1 / (1 - 0) = 1, accd + 0 dd, sums + 0 (a sum that starts at
 * +0 is never -0) -- for finite dL/dimage, so a half row with no candidate costs nothing
 * but lanes.
 * On the avatar scene of bench/peak.py: 249k pairs and 139k whole rows (83k of them narrow
 * rows left without a narrow neighbour), for 638k (splat, row) pairs with a candidate.
 *
 * What limits it now (PoCL on this CPU, the avatar scene of bench/peak.py): vector
 * arithmetic per float16 of work, ~110 operations for a wide row and ~120 for a pair --
 * the forward's alpha (exp16's ~28 dependent operations), one division (vdivps, ~10
 * cycles' throughput; an rcp14 + Newton step measured no faster), the six moments and
 * three colour sums, and for a pair the ten half-row loads; then per visited splat
 * splat_row_bits16 and the per-splat tail: the lane reduction (hsum16x8) and the slot
 * write (a scattered 36-byte store per intersection; stores in sorted order measured no
 * faster), and reduce_slots' gather of each Gaussian's slots. On
 * GPUs (ROWS = 1) the local-memory partials (TILE x NITEMS x NM floats) and the two
 * barriers per batch of TILE splats.
 *
 * Variants: ROWS, EXACT_ALPHA_GRAD (1: no gradient through the 0.99 cap, like
 * gsplat; 0: graphdeco's, the cap is ignored in the backward), GRAD_GEOM (means2d, conics),
 * GRAD_OPACITY, GRAD_COLOR (only the requested moments are summed).
 *
 * blend_bwd and blend_bwd_vec differ only in layout: the per-pair arithmetic of both is
 * blend_math.h's (the one deliberate difference, division by 1 - alpha, is named there).
 */
#include "common.h"
#include "blend_math.h"

#ifndef EXACT_ALPHA_GRAD
#define EXACT_ALPHA_GRAD 0
#endif
#ifndef ROWS
#define ROWS TILE
#endif
#define NPIX (ROWS * TILE)
#define NITEMS (TILE / ROWS)

/* A splat's gradients (GRAD_SLOTS) from its moments m (BWD_MOMENTS, blend_math.h) and its
 * conic and opacity, all NG of them (those the variant does not compute are zeros), so
 * reduce_slots sums whole rows. */
inline void store_grad(__global float *dst, const float *m, float3 con, float o)
{
    dst[GSLOT_MEAN2D_X] = -o * (con.x * m[GM_HX] + con.y * m[GM_HY]);
    dst[GSLOT_MEAN2D_Y] = -o * (con.y * m[GM_HX] + con.z * m[GM_HY]);
    dst[GSLOT_CONIC_A] = -0.5f * o * m[GM_HXX];
    dst[GSLOT_CONIC_B] = -o * m[GM_HXY];
    dst[GSLOT_CONIC_C] = -0.5f * o * m[GM_HYY];
    dst[GSLOT_OPACITY] = m[GM_H];
    dst[GSLOT_COLOR_R] = m[GM_COLOR_R];
    dst[GSLOT_COLOR_G] = m[GM_COLOR_G];
    dst[GSLOT_COLOR_B] = m[GM_COLOR_B];
}

inline void store_zero(__global float *dst)
{
    for (int q = 0; q < NG; ++q) dst[q] = 0.f;
}

/* Zero gradients in the slots of a tile's splats from position k0 on (no pixel reached
 * them: past the tile's last contributor), items item, item + step, ...: every slot is
 * written by its tile, so the host fills nothing. */
inline void zero_tail(__global float *grads, __global const uint *slots, int start, int k0,
                      int end, int item, int step)
{
    for (int j = start + k0 + item; j < end; j += step)
        store_zero(grads + (size_t)slots[j] * NG);
}

__kernel void blend_bwd(const int W, const int H, const int grid_x,
                        __global const float *recs, __global const int *gid,
                        __global const int *ranges, const float bg_r,
                        const float bg_g, const float bg_b, __global const float *final_T,
                        __global const int *n_contrib, __global const float *dimage,
                        __global const float *dfinal_T,
                        __global const uint *slots, __global float *grads)
{
#if NITEMS > 1
    __local float part[TILE][NITEMS][NM];   /* [splat in batch][item][moment] */
    __local int item_last[NITEMS];
#endif
    const int item = get_local_id(0);
    const int tile = get_global_id(1);
    int x0, py0, ncols, nrows;
    tile_block(tile, item * ROWS, ROWS, grid_x, W, H, &x0, &py0, &ncols, &nrows);
    const int start = ranges[2 * tile], end = ranges[2 * tile + 1];
    const int hw = H * W;

    float T[NPIX], dr[NPIX], dg[NPIX], db[NPIX], accd[NPIX], tb[NPIX];
    int last[NPIX];
    int my_last = 0;
    for (int r = 0; r < ROWS; ++r)
        for (int c = 0; c < TILE; ++c) {
            int p = r * TILE + c;
            int pix = (py0 + r) * W + x0 + c;
            int ok = r < nrows && c < ncols;
            T[p] = ok ? final_T[pix] : 1.f;
            last[p] = ok ? n_contrib[pix] : 0;
            dr[p] = ok ? dimage[pix] : 0.f;
            dg[p] = ok ? dimage[hw + pix] : 0.f;
            db[p] = ok ? dimage[2 * hw + pix] : 0.f;
            tb[p] = BWD_TB(T[p], bg_r, bg_g, bg_b, dr[p], dg[p], db[p],
                           ok ? dfinal_T[pix] : 0.f);
            accd[p] = 0.f;
            my_last = imax(my_last, last[p]);
        }
#if NITEMS > 1
    item_last[item] = my_last;
    barrier(CLK_LOCAL_MEM_FENCE);
    int tile_last = 0;
    for (int i = 0; i < NITEMS; ++i) tile_last = imax(tile_last, item_last[i]);
    zero_tail(grads, slots, start, tile_last, end, item, NITEMS);
#else
    int tile_last = my_last;
    zero_tail(grads, slots, start, tile_last, end, 0, 1);
#endif

    uint live[ROWS];          /* pixels with a contributor in the current batch, per row */
    for (int kb = tile_last; kb > 0; kb -= TILE) {
        int kn = imin(TILE, kb);
        for (int r = 0; r < ROWS; ++r) {
            uint bits = 0u;
            for (int c = 0; c < TILE; ++c)
                bits |= (last[r * TILE + c] > kb - kn) ? (1u << c) : 0u;
            live[r] = bits;
        }
        for (int b = 0; b < kn; ++b) {
            int k = kb - 1 - b;                 /* position in the tile's list */
            float gsum[NM];
            for (int q = 0; q < NM; ++q) gsum[q] = 0.f;
            __global const float *rec = SPLAT_REC(recs, gid, start + k);
            int r0, r1;
            if (k < my_last && splat_rows(rec, py0, nrows, &r0, &r1)) {
                uint cols = splat_cols(rec, x0, ncols);
                float mx = rec[R_MX], my = rec[R_MY], o = rec[R_O];
                float3 con = (float3)(rec[R_A], rec[R_B], rec[R_C]);
                float3 col = (float3)(rec[R_COL_R], rec[R_COL_G], rec[R_COL_B]);
                for (int r = r0; r <= r1; ++r) {
                    if (!(cols & live[r])) continue;
                    float dy = my - (float)(py0 + r);
                    uint todo = splat_row_cols(rec, dy, x0, ncols) & live[r];
                    while (todo) {
                        int c = top_bit(todo);
                        todo &= ~(1u << c);
                        int p = r * TILE + c;
                        if (k >= last[p]) continue;
                        float dx = mx - (float)(x0 + c);
                        float G;
                        float alpha = splat_alpha(con, o, dx, dy, &G);
                        if (alpha == 0.0f) continue;
                        T[p] = BWD_OVER_1MA(T[p], alpha);
                        float wgt = FWD_WEIGHT(T[p], alpha);
                        BWD_ADD_COLOR_GRAD(gsum, wgt, dr[p], dg[p], db[p]);
                        float dd = BWD_COL_DOT(col, dr[p], dg[p], db[p]);
                        float dL_da = BWD_DL_DALPHA(dd, accd[p], T[p],
                                                    BWD_OVER_1MA(tb[p], alpha));
                        accd[p] = BWD_BEHIND(accd[p], alpha, dd);
#if EXACT_ALPHA_GRAD
                        if (BWD_CAPPED(o, G)) continue;   /* capped: alpha does not move */
#endif
                        BWD_ADD_MOMENTS(float, gsum, G * dL_da, dx, dy);
                    }
                }
            }
#if NITEMS > 1
            for (int q = 0; q < NM; ++q) part[b][item][q] = gsum[q];
#else
            store_grad(grads + (size_t)slots[start + k] * NG, gsum,
                       (float3)(rec[R_A], rec[R_B], rec[R_C]), rec[R_O]);
#endif
        }
#if NITEMS > 1
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int b = item; b < kn; b += NITEMS) {
            float s[NM];
            for (int q = 0; q < NM; ++q) s[q] = 0.f;
            for (int i = 0; i < NITEMS; ++i)
                for (int q = 0; q < NM; ++q) s[q] += part[b][i][q];
            __global const float *rec = SPLAT_REC(recs, gid, start + kb - 1 - b);
            store_grad(grads + (size_t)slots[start + kb - 1 - b] * NG, s,
                       (float3)(rec[R_A], rec[R_B], rec[R_C]), rec[R_O]);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
#endif
    }
}

/* reduce_slots: see the header. Whole rows, summed over the Gaussian's slots in order. */
__kernel void reduce_slots(const int n, __global const int *slot_offset,
                           __global const int *tiles, __global const float *grads,
                           __global float *out)
{
    int g = get_global_id(0);
    if (g >= n) return;
    float s[NG];
    int cnt = tiles[g];
    __global const float *src = grads + (size_t)(cnt > 0 ? slot_offset[g] : 0) * NG;
#if NG == 9
    /* the first eight of a slot's sums as one vector (the same adds, in slot order) */
    float8 s8 = (float8)(0.f);
    float s9 = 0.f;
    for (int k = 0; k < cnt; ++k) {
        s8 += LD8F_GLOBAL(src + k * NG);
        s9 += src[k * NG + 8];
    }
    ST8F(s8, s);
    s[8] = s9;
#else
    for (int q = 0; q < NG; ++q) s[q] = 0.f;
    for (int k = 0; k < cnt; ++k)
        for (int q = 0; q < NG; ++q) s[q] += src[k * NG + q];
#endif
    /* out: one allocation, four contiguous arrays (the host's views: no copies after) */
    __global float *d_mean2d = out, *d_conic = out + 2 * (size_t)n;
    __global float *d_opacity = out + 5 * (size_t)n, *d_color = out + 6 * (size_t)n;
#if GRAD_GEOM
    ST2((float2)(s[GSLOT_MEAN2D_X], s[GSLOT_MEAN2D_Y]), g, d_mean2d);
    ST3((float3)(s[GSLOT_CONIC_A], s[GSLOT_CONIC_B], s[GSLOT_CONIC_C]), g, d_conic);
#endif
#if GRAD_OPACITY
    d_opacity[g] = s[GSLOT_OPACITY];
#endif
#if GRAD_COLOR
    ST3((float3)(s[GSLOT_COLOR_R], s[GSLOT_COLOR_G], s[GSLOT_COLOR_B]), g, d_color);
#endif
}

/* blend_bwd_vec  global (1, num_tiles), local (1, 1): the CPU form, mirror of blend_fwd_vec.
 * Rows are float16 (lane = column); a splat's moments are accumulated lane-wise over its
 * rows, then summed over the lanes in a fixed order (hsum16) into its slot. Lanes a splat
 * does not reach get alpha = 0, which leaves T (times 1 / (1 - 0) = 1) and accd exactly as
 * they were and adds zeros to the colour sums: one select per row instead of one per
 * state. Rows and row pairs as the header says. Same inputs, outputs and variants as
 * blend_bwd (ROWS does not apply). */
__kernel void blend_bwd_vec(const int W, const int H, const int grid_x,
                            __global const float *recs, __global const int *gid,
                            __global const int *ranges, const float bg_r, const float bg_g,
                            const float bg_b, __global const float *final_T,
                            __global const int *n_contrib, __global const float *dimage,
                            __global const float *dfinal_T, __global const uint *slots,
                            __global float *grads)
{
    const int tile = get_global_id(1);
    int x0, py0, ncols, nrows;
    tile_block(tile, 0, TILE, grid_x, W, H, &x0, &py0, &ncols, &nrows);
    const int start = ranges[2 * tile], end = ranges[2 * tile + 1];
    const int hw = H * W;

    /* the tile's state, row r at [TILE r, TILE r + TILE): whole rows and half windows */
    float T[TILE * TILE], dr[TILE * TILE], dg[TILE * TILE], db[TILE * TILE];
    float accd[TILE * TILE], tb[TILE * TILE];
    int last[TILE * TILE];
    int tile_last = 0;
    int row_last[TILE];                   /* per row, the largest n_contrib */
    for (int r = 0; r < TILE; ++r) {
        row_last[r] = 0;
        for (int c = 0; c < TILE; ++c) {
            int p = TILE * r + c;
            int pix = (py0 + r) * W + x0 + c;
            int ok = r < nrows && c < ncols;
            T[p] = ok ? final_T[pix] : 1.f;
            last[p] = ok ? n_contrib[pix] : 0;
            dr[p] = ok ? dimage[pix] : 0.f;
            dg[p] = ok ? dimage[hw + pix] : 0.f;
            db[p] = ok ? dimage[2 * hw + pix] : 0.f;
            tb[p] = BWD_TB(T[p], bg_r, bg_g, bg_b, dr[p], dg[p], db[p],
                           ok ? dfinal_T[pix] : 0.f);
            accd[p] = 0.f;
            row_last[r] = imax(row_last[r], last[p]);
        }
        tile_last = imax(tile_last, row_last[r]);
    }
    const int16 rows_last = LD16I(row_last);
    const float16 win = (float16)(LANES.lo, LANES.lo);    /* 0..7, 0..7 */
    zero_tail(grads, slots, start, tile_last, end, 0, 1);

    for (int k = tile_last - 1; k >= 0; --k) {
        __global const float *rec = SPLAT_REC(recs, gid, start + k);
        if (k >= REC_AHEAD) PREFETCH_REC(recs, gid, start + k - REC_AHEAD);
        __global float *slot = grads + (size_t)slots[start + k] * NG;
        if (rec[R_T] < 0.0f) {                   /* reaches no pixel (splat_rows) */
            store_zero(slot);
            continue;
        }
        const int16 kv = (int16)(k);
        /* the candidate columns of every row at once, the rows with a pixel whose last
         * contributor lies past k (none past the image); then only those rows, in order */
        ROW_BITS(cand_bits);
        int16 cb = splat_row_bits16(rec, x0, py0) & (kv < rows_last);
        int rows = bits16(cb != 0);
        if (!rows) {
            store_zero(slot);
            continue;
        }
        ROW_BITS_SET(cand_bits, cb);
        float mx = rec[R_MX], my = rec[R_MY], o = rec[R_O];
        float3 con = (float3)(rec[R_A], rec[R_B], rec[R_C]);
        float3 col = (float3)(rec[R_COL_R], rec[R_COL_G], rec[R_COL_B]);
        const float mx0 = mx - (float)x0;
        float16 g[NM];                               /* lane-wise partial sums, GM_* */
        #pragma unroll
        for (int q = 0; q < NM; ++q) g[q] = (float16)(0.f);
        int touched = 0;
        /* rows in ascending order (the sums' order); a row's candidates: its reach and the
         * pixels whose last contributor lies past k */
        int r = LOW_BIT(rows);
        rows &= rows - 1;
        int bits = ROW_BITS_GET(cand_bits, r) & bits16(kv < LD16I(last + TILE * r));
        while (r >= 0) {
            int rn = -1, bn = 0;                     /* the next row */
            if (rows) {
                rn = LOW_BIT(rows);
                rows &= rows - 1;
                bn = ROW_BITS_GET(cand_bits, rn) & bits16(kv < LD16I(last + TILE * rn));
            }
            if (!bits) { r = rn; bits = bn; continue; }
            const int s = imin(LOW_BIT(bits), 8);
            const int sn = bn ? imin(LOW_BIT(bn), 8) : 0;
            if ((bits >> s) < 256 && bn && (bn >> sn) < 256) {
                /* two consecutive rows whose candidates fit in eight columns each: lanes
                 * 0-7 row r from column s, 8-15 row rn from sn. Lanes alpha = 0 leave
                 * every state and sum as it was (see the header), so this is the two
                 * rows' steps, one after the other, lane by lane. */
                const int pa = TILE * r + s, pb = TILE * rn + sn;
                float16 dx = mx0 - (win + (float16)((float8)((float)s), (float8)((float)sn)));
                float dya = my - (float)(py0 + r), dyb = my - (float)(py0 + rn);
                float16 dy = (float16)((float8)(dya), (float8)(dyb));
                float16 G;
                float16 alpha = splat_alpha16v(con, o, dx, dy, &G);
                int16 cand = lanes16(((bits >> s) & 255) | (((bn >> sn) & 255) << 8));
                alpha = sel16((float16)(0.f), alpha, cand);
                int16 use = alpha > 0.0f;
                if (any16(use)) {
                    touched = 1;
                    float16 t = (float16)(LD8F(T + pa), LD8F(T + pb));
                    float16 ac = (float16)(LD8F(accd + pa), LD8F(accd + pb));
                    float16 vr = (float16)(LD8F(dr + pa), LD8F(dr + pb));
                    float16 vg = (float16)(LD8F(dg + pa), LD8F(dg + pb));
                    float16 vb = (float16)(LD8F(db + pa), LD8F(db + pb));
                    float16 vt = (float16)(LD8F(tb + pa), LD8F(tb + pb));
                    float16 inv = BWD_RECIP_1MA(alpha);
                    t = t * inv;
                    BWD_ADD_COLOR_GRAD(g, FWD_WEIGHT(t, alpha), vr, vg, vb);
                    float16 dd = BWD_COL_DOT(col, vr, vg, vb);
                    float16 dL_da = BWD_DL_DALPHA(dd, ac, t, vt * inv);
                    ac = BWD_BEHIND(ac, alpha, dd);
#if EXACT_ALPHA_GRAD
                    use &= ~BWD_CAPPED(o, G);
#endif
                    BWD_ADD_MOMENTS(float16, g, sel16((float16)(0.f), G * dL_da, use), dx, dy);
                    ST8F(t.lo, T + pa); ST8F(t.hi, T + pb);
                    ST8F(ac.lo, accd + pa); ST8F(ac.hi, accd + pb);
                }
                if (!rows) break;
                r = LOW_BIT(rows);
                rows &= rows - 1;
                bits = ROW_BITS_GET(cand_bits, r) & bits16(kv < LD16I(last + TILE * r));
                continue;
            }
            /* a whole row */
            const int pr = TILE * r;
            float dy = my - (float)(py0 + r);
            float16 dx, G;
            float16 alpha = splat_alpha16(con, o, mx, x0, dy, &dx, &G);
            alpha = sel16((float16)(0.f), alpha, lanes16(bits));
            int16 use = alpha > 0.0f;
            if (any16(use)) {
                touched = 1;
                float16 vr = LD16F(dr + pr), vg = LD16F(dg + pr), vb = LD16F(db + pr);
                float16 ac = LD16F(accd + pr);
                float16 inv = BWD_RECIP_1MA(alpha);  /* one division serves both uses */
                float16 t = LD16F(T + pr) * inv;
                ST16F(t, T + pr);
                BWD_ADD_COLOR_GRAD(g, FWD_WEIGHT(t, alpha), vr, vg, vb);
                float16 dd = BWD_COL_DOT(col, vr, vg, vb);
                float16 dL_da = BWD_DL_DALPHA(dd, ac, t, LD16F(tb + pr) * inv);
                ST16F(BWD_BEHIND(ac, alpha, dd), accd + pr);
#if EXACT_ALPHA_GRAD
                use &= ~BWD_CAPPED(o, G);   /* capped: alpha does not move */
#endif
                BWD_ADD_MOMENTS(float16, g, sel16((float16)(0.f), G * dL_da, use), dx, dy);
            }
            r = rn;
            bits = bn;
        }
        if (!touched) {
            store_zero(slot);
            continue;
        }
        float s[NM];
#if NM == 9 && GM_H == 0
        s[GM_H] = hsum16(g[GM_H]);
        ST8F(hsum16x8(g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8]), s + 1);
#else
        for (int q = 0; q < NM; ++q) s[q] = hsum16(g[q]);
#endif
        store_grad(slot, s, con, o);
    }
}
