/* blend_fwd.cl -- stage 4: front-to-back alpha blending of each tile's depth-sorted splats.
 *
 * pack_splats   global >= ceil(n / GLANES), local GLANES or any (lanes.h: 16 Gaussians per
 *   work-item on a CPU, as vector lanes, else one): recs[n,REC] (common.h), each splat's
 *   mean, conic, opacity, colour and reach (the rows and the bound inside which it can
 *   reach alpha >= 1/255) in one record. The walks read a tile's records through gid
 *   (common.h: SPLAT_REC), prefetched a few intersections ahead on CPUs.
 * blend_fwd     global (TILE / ROWS, num_tiles), local (TILE / ROWS, 1): one work-group per
 *   tile, each work-item owns ROWS consecutive rows of it (ROWS = TILE on CPUs: one item
 *   per tile walks the list once; ROWS = 1 on GPUs: sixteen items). No barriers. An item
 *   walks its tile's list in depth order and visits, per splat, only the rows and columns
 *   the splat can reach: splat order instead of pixel order, so the work follows the
 *   pixels each splat covers. The per-pixel rules are graphdeco's exactly (common.h:
 *   splat_alpha, the T_MIN stop without blending).
 *   in : recs[n,REC] (pack_splats' records: means2d, conics, opacities -- or the
 *        FIXED_OPACITY scalar -- and colors), gid[m] (the sorted intersections'
 *        Gaussians), ranges[num_tiles,2], bg
 *   out: image[3,H,W] (C + T bg), final_T[H,W], n_contrib[H,W] (1 + the position in the
 *        tile's list of the last splat blended; 0 if none) -- the backward's starting points.
 *
 * blend_fwd and blend_fwd_vec differ only in layout (pixels by branches, or rows as lane
 * masks): the per-pair arithmetic of both is blend_math.h's.
 *
 * What limits blend_fwd_vec (PoCL on this CPU, the avatar scene of bench/peak.py: 224k
 * splat-tile visits, 680k (splat, row) pairs with a candidate pixel, 91% of them within
 * eight columns): vector arithmetic, with no out-of-line call and no branch per row left.
 * Per visited splat ~60 operations of splat_row_bits16 (one vector sqrt, floor, ceil, the
 * bit masks) and the row loop; per float16 of work (one wide row or two half rows) ~70:
 * exp16's ~28 dependent operations (no fma: contraction is off, so both passes round
 * alike), the power and the blend's selects, and for a pair the ten half-row loads and
 * stores. Half of each half-row's lanes are still idle for the avatar's ~4-column
 * candidates. Around it pack_splats (a 64-byte record per Gaussian: ~1.4 ms of the group's
 * ~12 on that scene, was ~2.2 as one Gaussian per work-item, which PoCL ran one lane at a
 * time, with a scalar log call). A copy of every record in sorted order (gather_recs, 64
 * bytes written and read again per intersection, ~1.4 ms) is gone: the walk's indirect,
 * prefetched reads cost less than it did.
 */
#include "lanes.h"
#include "blend_math.h"

#ifndef FIXED_OPACITY
#define FIXED_OPACITY 0
#endif
#ifndef ROWS
#define ROWS TILE
#endif
#define NPIX (ROWS * TILE)

/* The reach of GLANES splats (lanes.h): inside q <= t, opacity * exp(-q/2) may reach
 * ALPHA_MIN. These are pure filters -- the exact per-pixel tests decide -- so t is widened by
 * 1% + 0.01 and rows and columns by one each side, to stay a superset despite rounding (and
 * despite the last bits of log, which differ between a device's scalar and vector forms). A
 * splat below ALPHA_MIN reaches nothing (t = -1, empty bounds); a conic that is not positive
 * definite, or bounds that are not numbers, get every pixel of the splat's tiles (infinite
 * bounds, inva = 0). Every case is a select of lanes: no branch per Gaussian. */
INLINE void splat_reach(vf a, vf c, vf det, vf o, vf mx, vf my, vf *t, vf *ylo, vf *yhi,
                        vf *xlo, vf *xhi, vf *inva)
{
    const vf inf = (vf)(INFINITY), one = (vf)(1.0f), zero = (vf)(0.0f);
    vi lit = o >= ALPHA_MIN;                     /* false for NaN */
    vf tt = 2.0f * log(255.0f * o) * 1.01f + 0.01f;
    /* the ellipse q <= t spans |dy| <= sqrt(a t / det) and |dx| <= sqrt(c t / det) */
    vf hy = VSQRT(a * tt / det), hx = VSQRT(c * tt / det);
    vf y0 = VFLOOR(my - hy) - 1.0f, y1 = VCEIL(my + hy) + 1.0f;
    vf x0 = VFLOOR(mx - hx) - 1.0f, x1 = VCEIL(mx + hx) + 1.0f;
    vf ia = 1.0f / a;
    vi bounded = lit && a > 0.0f && det > 0.0f && y0 == y0 && y1 == y1 && x0 == x0
                 && x1 == x1 && vfinite(ia);
    *t = lit ? tt : -one;
    *ylo = bounded ? y0 : (lit ? -inf : one);
    *yhi = bounded ? y1 : (lit ? inf : zero);
    *xlo = bounded ? x0 : (lit ? -inf : one);
    *xhi = bounded ? x1 : (lit ? inf : zero);
    *inva = bounded ? ia : zero;
}

__kernel void pack_splats(const int n, __global const float *means2d,
                          __global const float *conics, __global const float *opacities,
                          const float opac, __global const float *colors, __global float *recs)
{
    const int i0 = get_global_id(0) * GLANES;
    if (i0 >= n) return;
#if FIXED_OPACITY
    vf o = (vf)(opac);
#else
    vf o = gather(opacities, 1, 0, i0, n);
#endif
    vf mx = gather(means2d, 2, 0, i0, n), my = gather(means2d, 2, 1, i0, n);
    vf a = gather(conics, 3, 0, i0, n), b = gather(conics, 3, 1, i0, n);
    vf c = gather(conics, 3, 2, i0, n);
    vf f[REC];
    f[R_MX] = mx; f[R_MY] = my; f[R_A] = a; f[R_B] = b; f[R_C] = c; f[R_O] = o;
    for (int k = 0; k < 3; ++k) f[R_COL_R + k] = gather(colors, 3, k, i0, n);
    f[R_DET] = a * c - b * b;
    splat_reach(a, c, f[R_DET], o, mx, my, &f[R_T], &f[R_YLO], &f[R_YHI], &f[R_XLO],
                &f[R_XHI], &f[R_INVA]);
    for (int q = 0; q < REC; ++q) scatter(f[q], recs, REC, q, i0, n);
}

__kernel void blend_fwd(const int W, const int H, const int grid_x,
                        __global const float *recs, __global const int *gid,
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
        __global const float *rec = SPLAT_REC(recs, gid, j);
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

/* One blend step over 16 lanes of pixel state (the lanes of a row, or of two half rows):
 * alpha per lane (0 where skipped), cand the lanes the splat may reach. Returns the lanes
 * that stopped, as bits. Every update is a select by lanes: no branch. */
INLINE int blend_lanes(float16 *T, float16 *Cr, float16 *Cg, float16 *Cb, int16 *last,
                       float16 alpha, int16 cand, float3 col, int16 pos)
{
    int16 use = cand & (alpha > 0.0f);
    float16 test_T = FWD_T_AFTER(*T, alpha);
    int16 stop = use & (test_T < T_MIN);
    int16 blend = use & ~stop;
    float16 w = FWD_WEIGHT(*T, alpha);
    *Cr = sel16(*Cr, FWD_ADD(*Cr, col.x, w), blend);
    *Cg = sel16(*Cg, FWD_ADD(*Cg, col.y, w), blend);
    *Cb = sel16(*Cb, FWD_ADD(*Cb, col.z, w), blend);
    *T = sel16(*T, test_T, blend);
    *last = seli16(*last, pos, blend);
    return bits16(stop);
}

/* blend_fwd_vec  global (1, num_tiles), local (1, 1): the CPU form. One work-item per tile;
 * each of its rows is a float16 (lane = column), so every (splat, row) pair is a handful of
 * 16-wide vector operations instead of a scalar loop over columns. A splat's candidate
 * columns on all sixteen rows come at once as bits (common.h: splat_row_bits16), and the
 * walk visits only the rows that have any. Two rows whose candidates each fit in eight
 * consecutive columns share one float16 (lanes 0-7: the first row's window, 8-15: the
 * second's): the avatar's ~8-pixel splats fill a row's lanes about half. Every lane's
 * arithmetic is the same whichever layout carries it, so the bits are. Same rules, inputs
 * and outputs as blend_fwd. */
__kernel void blend_fwd_vec(const int W, const int H, const int grid_x,
                            __global const float *recs, __global const int *gid,
                            __global const int *ranges, const float bg_r, const float bg_g,
                            const float bg_b, __global float *image, __global float *final_T,
                            __global int *n_contrib)
{
    const int tile = get_global_id(1);
    int x0, py0, ncols, nrows;
    tile_block(tile, 0, TILE, grid_x, W, H, &x0, &py0, &ncols, &nrows);
    const int start = ranges[2 * tile], end = ranges[2 * tile + 1];

    /* the tile's state, row r at [TILE r, TILE r + TILE): whole rows and half windows */
    float T[TILE * TILE], Cr[TILE * TILE], Cg[TILE * TILE], Cb[TILE * TILE];
    int last[TILE * TILE];
    for (int p = 0; p < TILE * TILE; ++p) {
        T[p] = 1.f; Cr[p] = 0.f; Cg[p] = 0.f; Cb[p] = 0.f; last[p] = 0;
    }
    /* lane r: the columns of row r not yet stopped, as bits (in a register: no store to
     * load forwarding between splats) */
    int16 live = (ILANES < nrows) & (int16)((1 << ncols) - 1);
    const float16 win = (float16)(LANES.lo, LANES.lo);    /* 0..7, 0..7 */

    for (int j = start; j < end && any16(live); ++j) {
        __global const float *rec = SPLAT_REC(recs, gid, j);
        if (j + REC_AHEAD < end) PREFETCH_REC(recs, gid, j + REC_AHEAD);
        if (rec[R_T] < 0.0f) continue;           /* reaches no pixel (splat_rows) */
        /* the candidate columns of every row at once (live: rows inside the image); then
         * only the rows that have any */
        ROW_BITS(cand_bits);
        int16 cb = splat_row_bits16(rec, x0, py0) & live;
        int rows = bits16(cb != 0);
        if (!rows) continue;
        ROW_BITS_SET(cand_bits, cb);
        float mx = rec[R_MX], my = rec[R_MY], o = rec[R_O];
        float3 con = (float3)(rec[R_A], rec[R_B], rec[R_C]);
        float3 col = (float3)(rec[R_COL_R], rec[R_COL_G], rec[R_COL_B]);
        const int16 pos = (int16)(j - start + 1);
        const float mx0 = mx - (float)x0;
        int pend = -1, ps = 0, pbits = 0;        /* a narrow row waiting for a partner */
        while (rows || pend >= 0) {
            int r, bits = 0;
            if (rows) {
                r = LOW_BIT(rows);
                rows &= rows - 1;
                bits = ROW_BITS_GET(cand_bits, r);
                int s = imin(LOW_BIT(bits), 8);
                if ((bits >> s) < 256) {         /* fits in columns s .. s + 7 */
                    if (pend < 0) { pend = r; ps = s; pbits = bits; continue; }
                    /* the pair: lanes 0-7 row pend from column ps, 8-15 row r from s */
                    const int pa = TILE * pend + ps, pb = TILE * r + s;
                    float16 dx = mx0 - (win + (float16)((float8)((float)ps),
                                                        (float8)((float)s)));
                    float16 dy = (float16)((float8)(my - (float)(py0 + pend)),
                                           (float8)(my - (float)(py0 + r)));
                    float16 G;
                    float16 alpha = splat_alpha16v(con, o, dx, dy, &G);
                    int16 cand = lanes16(((pbits >> ps) & 255) | ((bits >> s) << 8));
                    float16 t = (float16)(LD8F(T + pa), LD8F(T + pb));
                    float16 cr = (float16)(LD8F(Cr + pa), LD8F(Cr + pb));
                    float16 cg = (float16)(LD8F(Cg + pa), LD8F(Cg + pb));
                    float16 cbl = (float16)(LD8F(Cb + pa), LD8F(Cb + pb));
                    int16 l = (int16)(LD8I(last + pa), LD8I(last + pb));
                    int stop = blend_lanes(&t, &cr, &cg, &cbl, &l, alpha, cand, col, pos);
                    ST8F(t.lo, T + pa); ST8F(t.hi, T + pb);
                    ST8F(cr.lo, Cr + pa); ST8F(cr.hi, Cr + pb);
                    ST8F(cg.lo, Cg + pa); ST8F(cg.hi, Cg + pb);
                    ST8F(cbl.lo, Cb + pa); ST8F(cbl.hi, Cb + pb);
                    ST8I(l.lo, last + pa); ST8I(l.hi, last + pb);
                    live &= ~(((ILANES == pend) & (int16)((stop & 255) << ps))
                              | ((ILANES == r) & (int16)((stop >> 8) << s)));
                    pend = -1;
                    continue;
                }
            } else {                             /* the last narrow row, alone */
                r = pend;
                bits = pbits;
                pend = -1;
            }
            /* a whole row */
            const int pr = TILE * r;
            float dy = my - (float)(py0 + r);
            float16 dx, G;
            float16 alpha = splat_alpha16(con, o, mx, x0, dy, &dx, &G);
            float16 t = LD16F(T + pr), cr = LD16F(Cr + pr), cg = LD16F(Cg + pr);
            float16 cbl = LD16F(Cb + pr);
            int16 l = LD16I(last + pr);
            int stop = blend_lanes(&t, &cr, &cg, &cbl, &l, alpha, lanes16(bits), col, pos);
            ST16F(t, T + pr); ST16F(cr, Cr + pr); ST16F(cg, Cg + pr); ST16F(cbl, Cb + pr);
            ST16I(l, last + pr);
            live &= ~((ILANES == r) & (int16)(stop));
        }
    }
    const int hw = H * W;
    for (int r = 0; r < nrows; ++r)
        for (int c = 0; c < ncols; ++c) {
            int p = TILE * r + c;
            int pix = (py0 + r) * W + x0 + c;
            image[pix] = Cr[p] + T[p] * bg_r;
            image[hw + pix] = Cg[p] + T[p] * bg_g;
            image[2 * hw + pix] = Cb[p] + T[p] * bg_b;
            final_T[pix] = T[p];
            n_contrib[pix] = last[p];
        }
}
