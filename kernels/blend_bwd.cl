/* blend_bwd.cl -- stage 4 backward: the forward blend walked back to front.
 *
 * blend_bwd     global (TILE / ROWS, num_tiles), local (TILE / ROWS, 1), as blend_fwd. Each
 *   pixel recovers T by division by (1 - alpha) from final_T, starting at its last
 *   contributor (graphdeco's recursion, with the background term). Splats are taken in
 *   batches of TILE, back to front: each work-item writes its partial gradient of each splat
 *   of the batch to local memory, then item i sums splat i's partials over the items in a
 *   fixed order and stores it in the splat's intersection slot. (With ROWS = TILE there is
 *   one item: it stores its sums directly.) No atomics: identical inputs give
 *   bitwise-identical gradients.
 *   in : srecs[m,REC], ranges, bg (as blend_fwd), final_T[H,W], n_contrib[H,W],
 *        dL/dimage[3,H,W], dL/dfinal_T[H,W], slots[m]
 *   out: grads[m, NG] per intersection slot: dmean2d(2) dconic(3) dopacity dcolor(3), at
 *        the offsets GSLOT_* (constants.py: GRAD_SLOTS; zero-filled by the host; slots of
 *        splats no pixel used stay zero).
 * reduce_slots  one work-item per Gaussian: sums its contiguous slots in order into
 *   out[n,NG].
 *
 * Variants: ROWS, EXACT_ALPHA_GRAD (1: no gradient through the 0.99 cap, like
 * gsplat; 0: graphdeco's, the cap is ignored in the backward), GRAD_GEOM (means2d, conics),
 * GRAD_OPACITY, GRAD_COLOR.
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

inline void store_grad(__global float *dst, const float *s)
{
#if GRAD_GEOM
    dst[GSLOT_MEAN2D_X] = s[GSLOT_MEAN2D_X]; dst[GSLOT_MEAN2D_Y] = s[GSLOT_MEAN2D_Y];
    dst[GSLOT_CONIC_A] = s[GSLOT_CONIC_A]; dst[GSLOT_CONIC_B] = s[GSLOT_CONIC_B];
    dst[GSLOT_CONIC_C] = s[GSLOT_CONIC_C];
#endif
#if GRAD_OPACITY
    dst[GSLOT_OPACITY] = s[GSLOT_OPACITY];
#endif
#if GRAD_COLOR
    dst[GSLOT_COLOR_R] = s[GSLOT_COLOR_R]; dst[GSLOT_COLOR_G] = s[GSLOT_COLOR_G];
    dst[GSLOT_COLOR_B] = s[GSLOT_COLOR_B];
#endif
}

__kernel void blend_bwd(const int W, const int H, const int grid_x,
                        __global const float *recs, __global const int *ranges,
                        const float bg_r,
                        const float bg_g, const float bg_b, __global const float *final_T,
                        __global const int *n_contrib, __global const float *dimage,
                        __global const float *dfinal_T,
                        __global const uint *slots, __global float *grads)
{
#if NITEMS > 1
    __local float part[TILE][NITEMS][NG];   /* [splat in batch][item][gradient] */
    __local int item_last[NITEMS];
#endif
    const int item = get_local_id(0);
    const int tile = get_global_id(1);
    int x0, py0, ncols, nrows;
    tile_block(tile, item * ROWS, ROWS, grid_x, W, H, &x0, &py0, &ncols, &nrows);
    const int start = ranges[2 * tile];
    const int hw = H * W;

    float T[NPIX], dr[NPIX], dg[NPIX], db[NPIX], acc_r[NPIX], acc_g[NPIX], acc_b[NPIX];
    float last_a[NPIX], last_r[NPIX], last_g[NPIX], last_b[NPIX], Tfin[NPIX], bgdot[NPIX];
    int last[NPIX];
    int my_last = 0;
    for (int r = 0; r < ROWS; ++r)
        for (int c = 0; c < TILE; ++c) {
            int p = r * TILE + c;
            int pix = (py0 + r) * W + x0 + c;
            int ok = r < nrows && c < ncols;
            T[p] = ok ? final_T[pix] : 1.f;
            Tfin[p] = T[p];
            last[p] = ok ? n_contrib[pix] : 0;
            dr[p] = ok ? dimage[pix] : 0.f;
            dg[p] = ok ? dimage[hw + pix] : 0.f;
            db[p] = ok ? dimage[2 * hw + pix] : 0.f;
            /* final_T enters the image through T bg and is an output itself: both give
             * dL/dalpha_j the term -final_T / (1 - alpha_j) times this */
            bgdot[p] = BWD_BGDOT(bg_r, bg_g, bg_b, dr[p], dg[p], db[p], ok ? dfinal_T[pix] : 0.f);
            acc_r[p] = 0.f; acc_g[p] = 0.f; acc_b[p] = 0.f;
            last_a[p] = 0.f; last_r[p] = 0.f; last_g[p] = 0.f; last_b[p] = 0.f;
            my_last = imax(my_last, last[p]);
        }
#if NITEMS > 1
    item_last[item] = my_last;
    barrier(CLK_LOCAL_MEM_FENCE);
    int tile_last = 0;
    for (int i = 0; i < NITEMS; ++i) tile_last = imax(tile_last, item_last[i]);
#else
    int tile_last = my_last;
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
            float gsum[NG];
            for (int q = 0; q < NG; ++q) gsum[q] = 0.f;
            __global const float *rec = recs + (size_t)(start + k) * REC;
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
                        acc_r[p] = BWD_BEHIND(acc_r[p], last_a[p], last_r[p]);
                        acc_g[p] = BWD_BEHIND(acc_g[p], last_a[p], last_g[p]);
                        acc_b[p] = BWD_BEHIND(acc_b[p], last_a[p], last_b[p]);
                        last_r[p] = col.x; last_g[p] = col.y; last_b[p] = col.z;
                        float dL_da = BWD_DL_DALPHA(col, acc_r[p], acc_g[p], acc_b[p], dr[p],
                                                    dg[p], db[p], T[p],
                                                    BWD_OVER_1MA(-Tfin[p], alpha), bgdot[p]);
                        last_a[p] = alpha;
#if EXACT_ALPHA_GRAD
                        if (BWD_CAPPED(o, G)) continue;   /* capped: alpha does not move */
#endif
                        BWD_ADD_GEOM_GRAD(float, gsum, G, dL_da, o, dx, dy, con);
                    }
                }
            }
#if NITEMS > 1
            for (int q = 0; q < NG; ++q) part[b][item][q] = gsum[q];
#else
            if (k < my_last) store_grad(grads + (size_t)slots[start + k] * NG, gsum);
#endif
        }
#if NITEMS > 1
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int b = item; b < kn; b += NITEMS) {
            float s[NG];
            for (int q = 0; q < NG; ++q) s[q] = 0.f;
            for (int i = 0; i < NITEMS; ++i)
                for (int q = 0; q < NG; ++q) s[q] += part[b][i][q];
            store_grad(grads + (size_t)slots[start + kb - 1 - b] * NG, s);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
#endif
    }
}

__kernel void reduce_slots(const int n, __global const int *slot_offset,
                           __global const int *tiles, __global const float *grads,
                           __global float *out)
{
    int g = get_global_id(0);
    if (g >= n) return;
    float s[NG];
    for (int q = 0; q < NG; ++q) s[q] = 0.f;
    int cnt = tiles[g];
    __global const float *src = grads + (size_t)(cnt > 0 ? slot_offset[g] : 0) * NG;
    for (int k = 0; k < cnt; ++k)
        for (int q = 0; q < NG; ++q) s[q] += src[k * NG + q];
    for (int q = 0; q < NG; ++q) out[g * NG + q] = s[q];
}

/* blend_bwd_vec  global (1, num_tiles), local (1, 1): the CPU form, mirror of blend_fwd_vec.
 * Rows are float16 (lane = column); a splat's gradient is accumulated lane-wise over its
 * rows, then summed over the lanes in a fixed order (hsum16) into its slot. Same inputs,
 * outputs and variants as blend_bwd (ROWS does not apply). */
__kernel void blend_bwd_vec(const int W, const int H, const int grid_x,
                            __global const float *recs,
                            __global const int *ranges, const float bg_r, const float bg_g,
                            const float bg_b, __global const float *final_T,
                            __global const int *n_contrib, __global const float *dimage,
                            __global const float *dfinal_T, __global const uint *slots,
                            __global float *grads)
{
    const int tile = get_global_id(1);
    int x0, py0, ncols, nrows;
    tile_block(tile, 0, TILE, grid_x, W, H, &x0, &py0, &ncols, &nrows);
    const int start = ranges[2 * tile];
    const int hw = H * W;

    float16 T[TILE], dr[TILE], dg[TILE], db[TILE], acc_r[TILE], acc_g[TILE], acc_b[TILE];
    float16 last_a[TILE], last_r[TILE], last_g[TILE], last_b[TILE], Tfin[TILE], bgdot[TILE];
    int16 last[TILE];
    int tile_last = 0;
    for (int r = 0; r < TILE; ++r) {
        float t[TILE], a[TILE], b[TILE], c3[TILE], e[TILE];
        int l[TILE];
        for (int c = 0; c < TILE; ++c) {
            int pix = (py0 + r) * W + x0 + c;
            int ok = r < nrows && c < ncols;
            t[c] = ok ? final_T[pix] : 1.f;
            l[c] = ok ? n_contrib[pix] : 0;
            a[c] = ok ? dimage[pix] : 0.f;
            b[c] = ok ? dimage[hw + pix] : 0.f;
            c3[c] = ok ? dimage[2 * hw + pix] : 0.f;
            e[c] = ok ? dfinal_T[pix] : 0.f;
            tile_last = imax(tile_last, l[c]);
        }
        T[r] = vload16(0, t); Tfin[r] = T[r]; last[r] = vload16(0, l);
        dr[r] = vload16(0, a); dg[r] = vload16(0, b); db[r] = vload16(0, c3);
        /* final_T enters through T bg and as an output: see blend_bwd */
        bgdot[r] = BWD_BGDOT(bg_r, bg_g, bg_b, dr[r], dg[r], db[r], vload16(0, e));
        acc_r[r] = (float16)(0.f); acc_g[r] = (float16)(0.f); acc_b[r] = (float16)(0.f);
        last_a[r] = (float16)(0.f); last_r[r] = (float16)(0.f); last_g[r] = (float16)(0.f);
        last_b[r] = (float16)(0.f);
    }

    for (int k = tile_last - 1; k >= 0; --k) {
        __global const float *rec = recs + (size_t)(start + k) * REC;
        int r0, r1;
        if (!splat_rows(rec, py0, nrows, &r0, &r1)) continue;
        int16 cols = splat_cols16(rec, x0);
        float mx = rec[R_MX], my = rec[R_MY], o = rec[R_O];
        float3 con = (float3)(rec[R_A], rec[R_B], rec[R_C]);
        float3 col = (float3)(rec[R_COL_R], rec[R_COL_G], rec[R_COL_B]);
        const int16 kv = (int16)(k);
        float16 g[NG];                               /* lane-wise partial sums, GSLOT_* */
        for (int q = 0; q < NG; ++q) g[q] = (float16)(0.f);
        int touched = 0;
        for (int r = r0; r <= r1; ++r) {
            int16 cand = cols & (kv < last[r]);
            if (!any16(cand)) continue;
            float dy = my - (float)(py0 + r);
            cand &= splat_row_lanes(rec, dy, x0);
            if (!any16(cand)) continue;
            float16 dx, G;
            float16 alpha = splat_alpha16(con, o, mx, x0, dy, &dx, &G);
            int16 use = cand & (alpha > 0.0f);
            if (!any16(use)) continue;
            touched = 1;
            float16 inv = BWD_RECIP_1MA(alpha);      /* one division serves both uses */
            T[r] = sel16(T[r], T[r] * inv, use);
            float16 wgt = sel16((float16)(0.f), FWD_WEIGHT(T[r], alpha), use);
            BWD_ADD_COLOR_GRAD(g, wgt, dr[r], dg[r], db[r]);
            acc_r[r] = sel16(acc_r[r], BWD_BEHIND(acc_r[r], last_a[r], last_r[r]), use);
            acc_g[r] = sel16(acc_g[r], BWD_BEHIND(acc_g[r], last_a[r], last_g[r]), use);
            acc_b[r] = sel16(acc_b[r], BWD_BEHIND(acc_b[r], last_a[r], last_b[r]), use);
            last_r[r] = sel16(last_r[r], (float16)(col.x), use);
            last_g[r] = sel16(last_g[r], (float16)(col.y), use);
            last_b[r] = sel16(last_b[r], (float16)(col.z), use);
            float16 dL_da = BWD_DL_DALPHA(col, acc_r[r], acc_g[r], acc_b[r], dr[r], dg[r], db[r],
                                          T[r], -Tfin[r] * inv, bgdot[r]);
            last_a[r] = sel16(last_a[r], alpha, use);
#if EXACT_ALPHA_GRAD
            use &= ~BWD_CAPPED(o, G);   /* capped: alpha does not move */
#endif
            dL_da = sel16((float16)(0.f), dL_da, use);
            BWD_ADD_GEOM_GRAD(float16, g, G, dL_da, o, dx, dy, con);
        }
        if (touched) {
            float s[NG];
            for (int q = 0; q < NG; ++q) s[q] = hsum16(g[q]);
            store_grad(grads + (size_t)slots[start + k] * NG, s);
        }
    }
}
