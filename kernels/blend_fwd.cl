/* blend_fwd.cl -- stage 4: front-to-back alpha blending of each tile's depth-sorted splats.
 *
 * pack_splats   one work-item per Gaussian: recs[n,REC] (common.h), each splat's mean, conic,
 *   opacity, colour and reach (the rows and the bound inside which it can reach alpha >=
 *   1/255) in one record.
 * gather_recs   one work-item per sorted intersection: srecs[m,REC] = recs[gid[m]], so a
 *   tile's walk reads its splats in memory order. Shared with blend_bwd.
 * blend_fwd     global (TILE / ROWS, num_tiles), local (TILE / ROWS, 1): one work-group per
 *   tile, each work-item owns ROWS consecutive rows of it (ROWS = TILE on CPUs: one item
 *   per tile walks the list once; ROWS = 1 on GPUs: sixteen items). No barriers. An item
 *   walks its tile's list in depth order and visits, per splat, only the rows and columns
 *   the splat can reach: splat order instead of pixel order, so the work follows the
 *   pixels each splat covers. The per-pixel rules are graphdeco's exactly (common.h:
 *   splat_alpha, the T_MIN stop without blending).
 *   in : srecs[m,REC] (gather_recs of pack_splats' records: means2d, conics, opacities --
 *        or the FIXED_OPACITY scalar -- and colors), ranges[num_tiles,2], bg
 *   out: image[3,H,W] (C + T bg), final_T[H,W], n_contrib[H,W] (1 + the position in the
 *        tile's list of the last splat blended; 0 if none) -- the backward's starting points.
 *
 * blend_fwd and blend_fwd_vec differ only in layout (pixels by branches, or rows as lane
 * masks): the per-pair arithmetic of both is blend_math.h's.
 */
#include "common.h"
#include "blend_math.h"

#ifndef FIXED_OPACITY
#define FIXED_OPACITY 0
#endif
#ifndef ROWS
#define ROWS TILE
#endif
#define NPIX (ROWS * TILE)

__kernel void pack_splats(const int n, __global const float *means2d,
                          __global const float *conics, __global const float *opacities,
                          const float opac, __global const float *colors, __global float *recs)
{
    int g = get_global_id(0);
    if (g >= n) return;
#if FIXED_OPACITY
    float o = opac;
#else
    float o = opacities[g];
#endif
    float rec[REC];
    float2 m = LD2(g, means2d);
    float3 con = LD3(g, conics), col = LD3(g, colors);
    rec[R_MX] = m.x; rec[R_MY] = m.y;
    rec[R_A] = con.x; rec[R_B] = con.y; rec[R_C] = con.z; rec[R_O] = o;
    rec[R_COL_R] = col.x; rec[R_COL_G] = col.y; rec[R_COL_B] = col.z;
    splat_reach(con, o, m.x, m.y, rec);
    for (int q = 0; q < REC; ++q) recs[(size_t)g * REC + q] = rec[q];
}

/* One record per sorted intersection, so a tile's walk reads memory in order. */
__kernel void gather_recs(const int m, __global const int *gid, __global const float *recs,
                          __global float *out)
{
    int j = get_global_id(0);
    if (j >= m) return;
    __global const float16 *src = (__global const float16 *)recs;
    ((__global float16 *)out)[j] = src[gid[j]];
}

__kernel void blend_fwd(const int W, const int H, const int grid_x,
                        __global const float *recs,
                        __global const int *ranges, const float bg_r, const float bg_g,
                        const float bg_b, __global float *image, __global float *final_T,
                        __global int *n_contrib)
{
    const int item = get_global_id(0);
    const int tile = get_global_id(1);
    int x0, py0, ncols, nrows;
    tile_block(tile, item * ROWS, ROWS, grid_x, W, H, &x0, &py0, &ncols, &nrows);
    if (nrows <= 0) return;
    const int start = ranges[2 * tile], end = ranges[2 * tile + 1];

    float T[NPIX], Cr[NPIX], Cg[NPIX], Cb[NPIX];
    int last[NPIX];
    uint live[ROWS];                             /* pixels not yet stopped, per row */
    const uint row_full = col_bits(0, ncols - 1);
    int rows_left = nrows;
    for (int p = 0; p < NPIX; ++p) { T[p] = 1.f; Cr[p] = 0.f; Cg[p] = 0.f; Cb[p] = 0.f; last[p] = 0; }
    for (int r = 0; r < ROWS; ++r) live[r] = r < nrows ? row_full : 0u;

    for (int j = start; j < end && rows_left > 0; ++j) {
        __global const float *rec = recs + (size_t)j * REC;
        int r0, r1;
        if (!splat_rows(rec, py0, nrows, &r0, &r1)) continue;
        uint cols = splat_cols(rec, x0, ncols);
        float mx = rec[R_MX], my = rec[R_MY], o = rec[R_O];
        float3 con = (float3)(rec[R_A], rec[R_B], rec[R_C]);
        float3 col = (float3)(rec[R_COL_R], rec[R_COL_G], rec[R_COL_B]);
        for (int r = r0; r <= r1; ++r) {
            if (!(cols & live[r])) continue;      /* cheap reject before the exact span */
            float dy = my - (float)(py0 + r);
            uint todo = splat_row_cols(rec, dy, x0, ncols) & live[r];
            while (todo) {
                int c = top_bit(todo);
                todo &= ~(1u << c);
                float G;
                float alpha = splat_alpha(con, o, mx - (float)(x0 + c), dy, &G);
                if (alpha == 0.0f) continue;
                int p = r * TILE + c;
                float test_T = FWD_T_AFTER(T[p], alpha);
                if (test_T < T_MIN) {
                    live[r] &= ~(1u << c);
                    if (!live[r]) --rows_left;
                    continue;
                }
                float w = FWD_WEIGHT(T[p], alpha);
                Cr[p] = FWD_ADD(Cr[p], col.x, w);
                Cg[p] = FWD_ADD(Cg[p], col.y, w);
                Cb[p] = FWD_ADD(Cb[p], col.z, w);
                T[p] = test_T;
                last[p] = j - start + 1;
            }
        }
    }
    const int hw = H * W;
    for (int r = 0; r < nrows; ++r)
        for (int c = 0; c < ncols; ++c) {
            int p = r * TILE + c;
            int pix = (py0 + r) * W + x0 + c;
            image[pix] = Cr[p] + T[p] * bg_r;
            image[hw + pix] = Cg[p] + T[p] * bg_g;
            image[2 * hw + pix] = Cb[p] + T[p] * bg_b;
            final_T[pix] = T[p];
            n_contrib[pix] = last[p];
        }
}

/* blend_fwd_vec  global (1, num_tiles), local (1, 1): the CPU form. One work-item per tile;
 * each of its rows is a float16 (lane = column), so every (splat, row) pair is a handful of
 * 16-wide vector operations instead of a scalar loop over columns. Same rules, inputs and
 * outputs as blend_fwd. */
__kernel void blend_fwd_vec(const int W, const int H, const int grid_x,
                            __global const float *recs,
                            __global const int *ranges, const float bg_r, const float bg_g,
                            const float bg_b, __global float *image, __global float *final_T,
                            __global int *n_contrib)
{
    const int tile = get_global_id(1);
    int x0, py0, ncols, nrows;
    tile_block(tile, 0, TILE, grid_x, W, H, &x0, &py0, &ncols, &nrows);
    const int start = ranges[2 * tile], end = ranges[2 * tile + 1];

    float16 T[TILE], Cr[TILE], Cg[TILE], Cb[TILE];
    int16 last[TILE];
    for (int r = 0; r < TILE; ++r) {
        T[r] = (float16)(1.f); Cr[r] = (float16)(0.f); Cg[r] = (float16)(0.f);
        Cb[r] = (float16)(0.f); last[r] = (int16)(0);
    }
    /* lane r: the columns of row r not yet stopped, as bits (in a register: no store to
     * load forwarding between splats) */
    int16 live = (ILANES < nrows) & (int16)((1 << ncols) - 1);

    for (int j = start; j < end && any16(live); ++j) {
        __global const float *rec = recs + (size_t)j * REC;
        int r0, r1;
        if (!splat_rows(rec, py0, nrows, &r0, &r1)) continue;
        /* the candidate columns of every row at once; then only the rows that have any */
        int cand_bits[TILE];
        int16 cb = splat_row_bits16(rec, x0, py0, r0, r1) & live;
        int rows = bits16(cb != 0);
        if (!rows) continue;
        ST16I(cb, cand_bits);
        float mx = rec[R_MX], my = rec[R_MY], o = rec[R_O];
        float3 con = (float3)(rec[R_A], rec[R_B], rec[R_C]);
        float3 col = (float3)(rec[R_COL_R], rec[R_COL_G], rec[R_COL_B]);
        const int16 pos = (int16)(j - start + 1);
        while (rows) {
            int r = LOW_BIT(rows);
            rows &= rows - 1;
            int16 cand = lanes16(cand_bits[r]);
            float dy = my - (float)(py0 + r);
            float16 dx, G;
            float16 alpha = splat_alpha16(con, o, mx, x0, dy, &dx, &G);
            /* no branch on an empty row: every update below is a select by lanes */
            int16 use = cand & (alpha > 0.0f);
            float16 test_T = FWD_T_AFTER(T[r], alpha);
            int16 stop = use & (test_T < T_MIN);
            int16 blend = use & ~stop;
            float16 w = FWD_WEIGHT(T[r], alpha);
            Cr[r] = sel16(Cr[r], FWD_ADD(Cr[r], col.x, w), blend);
            Cg[r] = sel16(Cg[r], FWD_ADD(Cg[r], col.y, w), blend);
            Cb[r] = sel16(Cb[r], FWD_ADD(Cb[r], col.z, w), blend);
            T[r] = sel16(T[r], test_T, blend);
            last[r] = seli16(last[r], pos, blend);
            live &= ~((ILANES == r) & (int16)(bits16(stop)));
        }
    }
    const int hw = H * W;
    for (int r = 0; r < nrows; ++r) {
        float t[TILE], cr[TILE], cg[TILE], cb[TILE];
        int l[TILE];
        ST16F(T[r], t); ST16F(Cr[r], cr); ST16F(Cg[r], cg); ST16F(Cb[r], cb);
        ST16I(last[r], l);
        for (int c = 0; c < ncols; ++c) {
            int pix = (py0 + r) * W + x0 + c;
            image[pix] = cr[c] + t[c] * bg_r;
            image[hw + pix] = cg[c] + t[c] * bg_g;
            image[2 * hw + pix] = cb[c] + t[c] * bg_b;
            final_T[pix] = t[c];
            n_contrib[pix] = l[c];
        }
    }
}
