/* ssim.cl -- the SSIM loss (Wang et al. 2004), forward and backward, as the project's torch
 * SSIM (gavatar_cl/reference/ssim.py): a WIN x WIN Gaussian window (11, sigma 1.5) applied
 * as two separable WIN-tap passes with zero padding ("same" size, as F.conv2d with
 * padding WIN / 2), C1 = 0.01^2, C2 = 0.03^2, the mean over channels and pixels per image.
 * Images are P = B * C planes of H x W floats. Every sum runs in a fixed order and no
 * work-item writes what another reads in the same launch: bitwise deterministic, no
 * atomics.
 *
 * The pixel kernels take VEC (8 or 16) neighbouring pixels of a row as one vector: every
 * tap is a vector load and a vector fma, so a CPU device runs them on its SIMD lanes (PoCL
 * does not vectorise a tap loop across work-items). A lane past the image's edge reads 0,
 * which is the zero padding itself, so borders take the same code and the same order of
 * operations as the interior, and every VEC gives the same bits. A work-item takes RUN
 * such vectors along its row: a whole row on a CPU (one dispatch per row, local (1,1,1)),
 * one on a GPU (work-groups of up to 256 from the device's limits). XV = ceil(W / VEC).
 * The horizontal passes first copy the work-item's stretch of the row, zero-padded, to
 * private memory (pad_row): the taps then read it unaligned, with no border test.
 *
 * ssim_hpass       global (XV / RUN, H, P), any local size.
 *   in : a[P,H,W], b[P,H,W], w[WIN] (the normalised 1D window)
 *   out: h[5,P,H,W]: the horizontal pass of a, b, a*a, b*b, a*b
 * ssim_vpass       global (XV / RUN, H, P), any local size.
 *   in : h[5,P,H,W], w[WIN], inv_count (1 / (C H W))
 *   out: m[P,H,W] (the SSIM map); with COEF, coef[4,P,H,W]: d(mean SSIM)/d of mu_a, mu_b,
 *        E[a a] (= that of E[b b]) and E[a b] at each pixel
 * ssim_rowsum      global (H, P), any local size: rows[P*H] = sum over x of m, in order;
 *   with STATS (training's photometric loss: one pass over a and b for all its terms) also
 *   rows[P*H + ...] = sum of |a - b| and rows[2*P*H + ...] = sum of (clamp(a, 0, 1) - b)^2
 *   over the row: 8 lanes (every 8th pixel each, in order), the lanes pairwise, then the
 *   last W % 8 pixels in order (row_stats). in: m[P,H,W], a, b (read only with STATS).
 * ssim_forward_rows  global (NB, P), local (1, 1) (a band a work-group: any local size is
 *   correct); the CPU layout only (RUN * VEC >= W: a work-item passes whole rows): the
 *   three above in one launch. Work-item (band, p) takes
 *   rows [band * band_rows, + band_rows) of plane p: the horizontal pass of each row it
 *   needs (its own and HALF either side) into its slice of ring[NB*P][5][WIN][W] (row yy at
 *   yy % WIN, the last WIN rows: in L2, no map written and read back), then for each row
 *   the vertical pass, coef and rows as those kernels write them. The same operations per
 *   pixel and sums in the same order: the same bits. in: a, b, w, inv_count, band_rows.
 *   The host (gavatar_cl/ops/ssim.py) then sums each image's C*H row sums in row order in
 *   float32 and scales the SSIM's by inv_count: out[B] (and the two sums per image).
 * ssim_hpass_grad  global (XV / RUN, H, P): hc[4,P,H,W] = the horizontal pass of coef (the window
 *   is symmetric, so the transposed filter is the filter; zero padding again).
 * ssim_vpass_grad  global (XV / RUN, H, P): da = g[b] (V mu_a + 2 a V E + b V Eab), with GRAD_B
 *   also db = g[b] (V mu_b + 2 b V E + a V Eab), V the vertical pass of hc; with L1 the sum
 *   of |a - b|'s gradient is added after: da += gl[b] sign(a - b), db -= gl[b] sign(a - b)
 *   (the two terms autograd adds for torch's L1 mean beside this SSIM: the same bits).
 *   in : hc[4,P,H,W], a, b, g[B] (dL/d out), gl[B] (dL/d the |a - b| sum, read with L1),
 *        w, C (planes per image); out: da, db.
 * ssim_backward_rows global (NB, P), local (1, 1), the CPU layout only: the two above in
 *   one launch, as ssim_forward_rows: work-item (band, p) passes the coef rows its band
 *   needs horizontally into its slice of ring[NB*P][4][WIN][W], then its rows vertically
 *   into da (and db). in: coef, a, b, g, gl, w, C, band_rows; out: da, db; the same bits.
 *
 * Variants (-D): WIN (odd window size), COEF (forward keeps the backward's coefficients),
 * GRAD_B, STATS, L1, VEC, RUN, CLANG_BUILTINS (PoCL: the compiler's fma and vector
 * accesses instead of out-of-line builtins, the same bits). What limits it on a CPU: the
 * horizontal passes' unaligned loads (so a*a, b*b and a*b are formed at each tap: forming
 * them once into private memory, five loads a tap instead of two, measured slower), the
 * vertical pass's seven divisions a pixel with COEF, and the maps each pass writes for the
 * next (~16 MB of traffic a 3x256x256 forward and backward; the CPU's forward keeps its
 * horizontal rows in a ring instead).
 */

#ifndef WIN
#define WIN 11
#endif
#ifndef COEF
#define COEF 0
#endif
#ifndef GRAD_B
#define GRAD_B 0
#endif
#ifndef STATS
#define STATS 0
#endif
#ifndef L1
#define L1 0
#endif
#define HALF (WIN / 2)
#ifndef VEC
#define VEC 8       /* pixels per vector: 8 or 16 */
#endif
#if VEC == 16
#define floatV float16
#define intV int16
#define as_floatV as_float16
#else
#define floatV float8
#define intV int8
#define as_floatV as_float8
#endif
#ifndef CLANG_BUILTINS
#define CLANG_BUILTINS 0
#endif
/* PoCL's distro builds call fma, vloadN and vstoreN out of line, passing each vector
 * through memory: that was most of these kernels' time. With PoCL's clang
 * (-DCLANG_BUILTINS=1) they are the compiler's: an element-wise fma (the same fused
 * operation, so the same bits) and plain vector accesses through a 4-byte-aligned vector
 * type (an unaligned load or store). Elsewhere the OpenCL builtins. */
#if CLANG_BUILTINS
/* lane by lane with the scalar builtin, which the compiler joins into one vector fma */
#define FMA_LANE(i) r.s##i = __builtin_fmaf(a.s##i, b.s##i, c.s##i)
inline floatV fmaV(const floatV a, const floatV b, const floatV c)
{
    floatV r;
    FMA_LANE(0); FMA_LANE(1); FMA_LANE(2); FMA_LANE(3);
    FMA_LANE(4); FMA_LANE(5); FMA_LANE(6); FMA_LANE(7);
#if VEC == 16
    FMA_LANE(8); FMA_LANE(9); FMA_LANE(a); FMA_LANE(b);
    FMA_LANE(c); FMA_LANE(d); FMA_LANE(e); FMA_LANE(f);
#endif
    return r;
}
#define FMA(a, b, c) fmaV(a, b, c)
#else
#define FMA(a, b, c) fma(a, b, c)
#endif
#if CLANG_BUILTINS
typedef float floatV_u __attribute__((ext_vector_type(VEC), aligned(4)));
#define VLOAD(i, p) (*(const floatV_u *)((p) + (i) * VEC))
#define VLOAD_G(i, p) (*(__global const floatV_u *)((p) + (i) * VEC))
#define VSTORE(v, i, p) (*(floatV_u *)((p) + (i) * VEC) = (v))
#define VSTORE_G(v, i, p) (*(__global floatV_u *)((p) + (i) * VEC) = (v))
#elif VEC == 16
#define VLOAD vload16
#define VLOAD_G vload16
#define VSTORE vstore16
#define VSTORE_G vstore16
#else
#define VLOAD vload8
#define VLOAD_G vload8
#define VSTORE vstore8
#define VSTORE_G vstore8
#endif
#ifndef RUN
#define RUN 1       /* vectors per work-item */
#endif
/* SSIM_C1, SSIM_C2: -D options from gavatar_cl/constants.py, as every shared constant */

/* row[start .. start + VEC) with 0 for the lanes outside [0, W) (the zero padding) */
inline floatV load_row(__global const float *row, const int start, const int W)
{
    if (start >= 0 && start + VEC <= W) return VLOAD_G(0, row + start);
    float t[VEC];
    for (int j = 0; j < VEC; ++j) {
        const int x = start + j;
        t[j] = (x >= 0 && x < W) ? row[x] : 0.f;
    }
    return VLOAD(0, t);
}

/* the first n (1..VEC) lanes of v to p */
inline void store_row(const floatV v, __global float *p, const int n)
{
    if (n >= VEC) { VSTORE_G(v, 0, p); return; }
    float t[VEC];
    VSTORE(v, 0, t);
    for (int j = 0; j < n; ++j) p[j] = t[j];
}

/* A work-item's RUN vectors of a row read the row from x0 - HALF to x0 + SPAN + HALF: a
 * zero-padded copy of that stretch in PADV vectors of private memory (pad_row), which the
 * taps then read unaligned. */
#define SPAN (RUN * VEC)
#define PADV ((SPAN + 2 * HALF + VEC - 1) / VEC)
#define PADN (PADV * VEC)

/* out[i] = row[xs - HALF + i] for i in [0, PADN), 0 outside [0, W): zeros, then the row's
 * part in vectors and its last W % VEC pixels one by one */
inline void pad_row(__global const float *row, const int xs, const int W, float *out)
{
    for (int i = 0; i < PADV; ++i) VSTORE((floatV)(0.f), i, out);
    const int lo = (xs - HALF > 0 ? xs - HALF : 0);
    const int hi = (xs - HALF + PADN < W ? xs - HALF + PADN : W);
    int x = lo;
    for (; x + VEC <= hi; x += VEC) VSTORE(VLOAD_G(0, row + x), 0, out + x - xs + HALF);
    for (; x < hi; ++x) out[x - xs + HALF] = row[x];
}

/* The horizontal pass of a row's a and b from x = xs (RUN vectors): the 5 maps' values to
 * out + x + k * mstride, k = 0..4 (a, b, a*a, b*b, a*b). */
inline void hpass_row(__global const float *ra, __global const float *rb, const int W,
                      const int xs, __constant float *w, __global float *out,
                      const size_t mstride)
{
    /* a*a, b*b and a*b are formed at each tap (the same bits as once a pixel) */
    float pa[PADN], pb[PADN];
    pad_row(ra, xs, W, pa);
    pad_row(rb, xs, W, pb);
    for (int v = 0; v < RUN; ++v) {
        const int x0 = xs + v * VEC;
        if (x0 >= W) break;
        floatV sa = 0.f, sb = 0.f, saa = 0.f, sbb = 0.f, sab = 0.f;
        for (int k = 0; k < WIN; ++k) {
            const int j = v * VEC + k;       /* pixel x0 + k - HALF */
            const floatV wk = (floatV)(w[k]);
            const floatV va = VLOAD(0, pa + j), vb = VLOAD(0, pb + j);
            sa = FMA(wk, va, sa);
            sb = FMA(wk, vb, sb);
            saa = FMA(wk, va * va, saa);
            sbb = FMA(wk, vb * vb, sbb);
            sab = FMA(wk, va * vb, sab);
        }
        const int n = (W - x0 < VEC ? W - x0 : VEC);
        store_row(sa, out + x0, n);
        store_row(sb, out + mstride + x0, n);
        store_row(saa, out + 2 * mstride + x0, n);
        store_row(sbb, out + 3 * mstride + x0, n);
        store_row(sab, out + 4 * mstride + x0, n);
    }
}

__kernel void ssim_hpass(const int W, const int H, __global const float *a,
                         __global const float *b, __constant float *w, __global float *h)
{
    const int y = get_global_id(1), p = get_global_id(2);
    const int xs = get_global_id(0) * SPAN;
    if (y >= H || xs >= W) return;
    const size_t plane = (size_t)W * H, off = (size_t)p * plane + (size_t)y * W;
    hpass_row(a + off, b + off, W, xs, w, h + off, plane * get_global_size(2));
}

/* The vertical pass and the SSIM of row y from x = xs (RUN vectors), from the horizontal
 * pass's rows: map k's row yy at hp + k * mstride + (ring ? yy % WIN : yy) * W. The map to
 * mrow + x where store_map, with COEF the coefficients to crow + x + k * np. Returns the
 * row's sum of the map, pixel by pixel in order (callers that do not use it drop it). */
inline float vpass_row(__global const float *hp, const size_t mstride, const int ring,
                       const int W, const int H, const int y, const int xs,
                       __constant float *w, const float inv_count, const int store_map,
                       __global float *mrow, __global float *crow, const size_t np)
{
    /* the taps' rows, once for all the row's vectors; -1: outside the image */
    int tap[WIN];
    for (int k = 0; k < WIN; ++k) {
        const int yy = y + k - HALF;
        tap[k] = (yy < 0 || yy >= H) ? -1 : (ring ? yy % WIN : yy);
    }
    float rs = 0.f;
    for (int v = 0; v < RUN; ++v) {
        const int x0 = xs + v * VEC;
        if (x0 >= W) break;
        const int n = (W - x0 < VEC ? W - x0 : VEC);
        floatV mu_a = 0.f, mu_b = 0.f, eaa = 0.f, ebb = 0.f, eab = 0.f;
        for (int k = 0; k < WIN; ++k) {
            if (tap[k] < 0) continue;      /* zero padding (the same for all lanes) */
            __global const float *r = hp + (size_t)tap[k] * W + x0;
            const floatV wk = (floatV)(w[k]);
            mu_a = FMA(wk, load_row(r, 0, n), mu_a);
            mu_b = FMA(wk, load_row(r + mstride, 0, n), mu_b);
            eaa = FMA(wk, load_row(r + 2 * mstride, 0, n), eaa);
            ebb = FMA(wk, load_row(r + 3 * mstride, 0, n), ebb);
            eab = FMA(wk, load_row(r + 4 * mstride, 0, n), eab);
        }
        const floatV a1 = 2.f * mu_a * mu_b + SSIM_C1;
        const floatV a2 = 2.f * (eab - mu_a * mu_b) + SSIM_C2;
        const floatV b1 = mu_a * mu_a + mu_b * mu_b + SSIM_C1;
        const floatV b2 = (eaa - mu_a * mu_a) + (ebb - mu_b * mu_b) + SSIM_C2;
        const floatV den = b1 * b2;
        const floatV s = (a1 * a2) / den;
        if (store_map) store_row(s, mrow + x0, n);
        if (n == VEC) {
            rs += s.s0; rs += s.s1; rs += s.s2; rs += s.s3;
            rs += s.s4; rs += s.s5; rs += s.s6; rs += s.s7;
        #if VEC == 16
            rs += s.s8; rs += s.s9; rs += s.sa; rs += s.sb;
            rs += s.sc; rs += s.sd; rs += s.se; rs += s.sf;
        #endif
        } else {
            float t[VEC];
            VSTORE(s, 0, t);
            for (int j = 0; j < n; ++j) rs += t[j];
        }
    #if COEF
        /* d s / d(mu_a, mu_b, E[aa] = E[bb], E[ab]), times 1 / (C H W) of the mean */
        const floatV q = (1.f / b1 - 1.f / b2) * 2.f * s;
        __global float *c = crow + x0;
        store_row(inv_count * (2.f * mu_b * (a2 - a1) / den - mu_a * q), c, n);
        store_row(inv_count * (2.f * mu_a * (a2 - a1) / den - mu_b * q), c + np, n);
        store_row(inv_count * (-s / b2), c + 2 * np, n);
        store_row(inv_count * (2.f * a1 / den), c + 3 * np, n);
    #endif
    }
    return rs;
}

__kernel void ssim_vpass(const int W, const int H, __global const float *h,
                         __constant float *w, const float inv_count, __global float *m,
                         __global float *coef)
{
    const int y = get_global_id(1), p = get_global_id(2);
    const int xs = get_global_id(0) * SPAN;
    if (y >= H || xs >= W) return;
    const size_t plane = (size_t)W * H, off = (size_t)p * plane + (size_t)y * W;
    const size_t np = plane * get_global_size(2);
    vpass_row(h + (size_t)p * plane, np, 0, W, H, y, xs, w, inv_count, 1, m + off,
              coef + off, np);
}

/* the photometric sums run in 8 lanes whatever VEC (the same bits in both layouts) */
#if CLANG_BUILTINS
typedef float float8_u __attribute__((ext_vector_type(8), aligned(4)));
#define LOAD8(p) (*(__global const float8_u *)(p))
#else
#define LOAD8(p) vload8(0, p)
#endif
#define SUM8(v) ((((v).s0 + (v).s1) + ((v).s2 + (v).s3)) + (((v).s4 + (v).s5) + ((v).s6 + (v).s7)))
/* |x| from its bits (PoCL's fabs is out of line too) */
#define ABS8(v) as_float8(as_int8(v) & 0x7fffffff)
#define ABS1(v) as_float(as_int(v) & 0x7fffffff)

/* a row's sums of |a - b| (.x) and of (clamp(a, 0, 1) - b)^2 (.y): 8 lanes (every 8th
 * pixel each, in order), the lanes pairwise, then the last W % 8 pixels in order */
inline float2 row_stats(__global const float *ra, __global const float *rb, const int W)
{
    float8 l1 = 0.f, se = 0.f;
    int x = 0;
    for (; x + 8 <= W; x += 8) {
        const float8 va = LOAD8(ra + x), vb = LOAD8(rb + x);
        const float8 d = va - vb;
        const float8 c = (va < 0.f ? 0.f : (va > 1.f ? 1.f : va)) - vb;
        l1 += ABS8(d);
        se += c * c;
    }
    float t = 0.f, u = 0.f;
    for (; x < W; ++x) {
        const float d = ra[x] - rb[x];
        const float c = (ra[x] < 0.f ? 0.f : (ra[x] > 1.f ? 1.f : ra[x])) - rb[x];
        t += ABS1(d);
        u += c * c;
    }
    return (float2)(SUM8(l1) + t, SUM8(se) + u);
}

/* row r's sums: the map's rs, with STATS those of a and b (row_stats); nr = P * H */
inline void put_rows(__global float *rows, const size_t r, const size_t nr, const float rs,
                     __global const float *a, __global const float *b, const int W)
{
    rows[r] = rs;
#if STATS
    const float2 st = row_stats(a + r * W, b + r * W, W);
    rows[nr + r] = st.x;
    rows[2 * nr + r] = st.y;
#endif
}

/* Both passes and the row sums in one launch, for a CPU: a work-item takes a band of rows
 * of one plane and keeps the horizontal pass's last WIN rows in its slice of ring (the
 * rows in L2, not a map written and read back). The same operations as ssim_hpass then
 * ssim_vpass and ssim_rowsum: the same bits. */
__kernel void ssim_forward_rows(const int W, const int H, const int band_rows,
                                __global const float *a, __global const float *b,
                                __constant float *w, const float inv_count,
                                __global float *coef, __global float *rows,
                                __global float *ring)
{
    const int band = get_global_id(0), p = get_global_id(1);
    const int y0 = band * band_rows;
    if (y0 >= H) return;
    const int y1 = (y0 + band_rows < H ? y0 + band_rows : H);
    const size_t plane = (size_t)W * H, pp = (size_t)p * plane;
    const size_t np = plane * get_global_size(1), nr = (size_t)get_global_size(1) * H;
    const size_t rstride = (size_t)WIN * W;      /* a map's WIN rows in the ring */
    __global float *rg = ring + ((size_t)p * get_global_size(0) + band) * 5 * rstride;
    int next = (y0 - HALF > 0 ? y0 - HALF : 0);  /* the next row to pass horizontally */
    for (int y = y0; y < y1; ++y) {
        const int need = (y + HALF < H ? y + HALF : H - 1);
        for (; next <= need; ++next) {
            const size_t off = pp + (size_t)next * W;
            hpass_row(a + off, b + off, W, 0, w, rg + (size_t)(next % WIN) * W, rstride);
        }
        const size_t off = pp + (size_t)y * W;
        const float rs = vpass_row(rg, rstride, 1, W, H, y, 0, w, inv_count, 0, rows,
                                   coef + off, np);
        put_rows(rows, (size_t)p * H + y, nr, rs, a, b, W);
    }
}

__kernel void ssim_rowsum(const int W, const int H, __global const float *m,
                          __global const float *a, __global const float *b,
                          __global float *rows)
{
    const int y = get_global_id(0), p = get_global_id(1);
    if (y >= H) return;
    const size_t r = (size_t)p * H + y;
    __global const float *row = m + r * W;
    float s = 0.f;
    for (int x = 0; x < W; ++x) s += row[x];
    put_rows(rows, r, (size_t)get_global_size(1) * H, s, a, b, W);
}

/* The horizontal pass of a row of the 4 coefficient maps (map k at c + k * cstride) from
 * x = xs (RUN vectors), map k's values to out + x + k * ostride. */
inline void hgrad_row(__global const float *c, const size_t cstride, const int W,
                      const int xs, __constant float *w, __global float *out,
                      const size_t ostride)
{
    float c0[PADN], c1[PADN], c2[PADN], c3[PADN];
    pad_row(c, xs, W, c0);
    pad_row(c + cstride, xs, W, c1);
    pad_row(c + 2 * cstride, xs, W, c2);
    pad_row(c + 3 * cstride, xs, W, c3);
    for (int v = 0; v < RUN; ++v) {
        const int x0 = xs + v * VEC;
        if (x0 >= W) break;
        floatV s0 = 0.f, s1 = 0.f, s2 = 0.f, s3 = 0.f;
        for (int k = 0; k < WIN; ++k) {
            const int j = v * VEC + k;
            const floatV wk = (floatV)(w[k]);
            s0 = FMA(wk, VLOAD(0, c0 + j), s0);
            s1 = FMA(wk, VLOAD(0, c1 + j), s1);
            s2 = FMA(wk, VLOAD(0, c2 + j), s2);
            s3 = FMA(wk, VLOAD(0, c3 + j), s3);
        }
        const int n = (W - x0 < VEC ? W - x0 : VEC);
        store_row(s0, out + x0, n);
        store_row(s1, out + ostride + x0, n);
        store_row(s2, out + 2 * ostride + x0, n);
        store_row(s3, out + 3 * ostride + x0, n);
    }
}

__kernel void ssim_hpass_grad(const int W, const int H, __global const float *coef,
                              __constant float *w, __global float *hc)
{
    const int y = get_global_id(1), p = get_global_id(2);
    const int xs = get_global_id(0) * SPAN;
    if (y >= H || xs >= W) return;
    const size_t plane = (size_t)W * H, off = (size_t)p * plane + (size_t)y * W;
    const size_t np = plane * get_global_size(2);
    hgrad_row(coef + off, np, W, xs, w, hc + off, np);
}

/* The vertical pass of the horizontal coefficient rows (map k's row yy at hp + k * mstride
 * + (ring ? yy % WIN : yy) * W) for row y from x = xs (RUN vectors) and the gradients:
 * da, db, a, b point at the row, gi and gli are the image's g and gl. */
inline void vgrad_row(__global const float *hp, const size_t mstride, const int ring,
                      const int W, const int H, const int y, const int xs,
                      __constant float *w, __global const float *a, __global const float *b,
                      const float g_img, const float gl_img, __global float *da,
                      __global float *db)
{
    int tap[WIN];
    for (int k = 0; k < WIN; ++k) {
        const int yy = y + k - HALF;
        tap[k] = (yy < 0 || yy >= H) ? -1 : (ring ? yy % WIN : yy);
    }
    for (int v = 0; v < RUN; ++v) {
        const int x0 = xs + v * VEC;
        if (x0 >= W) break;
        const int n = (W - x0 < VEC ? W - x0 : VEC);
        floatV v0 = 0.f, v1 = 0.f, v2 = 0.f, v3 = 0.f;
        for (int k = 0; k < WIN; ++k) {
            if (tap[k] < 0) continue;
            __global const float *r = hp + (size_t)tap[k] * W + x0;
            const floatV wk = (floatV)(w[k]);
            v0 = FMA(wk, load_row(r, 0, n), v0);
            v1 = FMA(wk, load_row(r + mstride, 0, n), v1);
            v2 = FMA(wk, load_row(r + 2 * mstride, 0, n), v2);
            v3 = FMA(wk, load_row(r + 3 * mstride, 0, n), v3);
        }
        const floatV gi = (floatV)(g_img);
        const floatV va = load_row(a + x0, 0, n), vb = load_row(b + x0, 0, n);
        floatV ga = gi * (v0 + 2.f * va * v2 + vb * v3);
    #if GRAD_B
        floatV gb = gi * (v1 + 2.f * vb * v2 + va * v3);
    #endif
    #if L1
        /* torch's sign: -1, 0 or 1 (0 where a == b; a comparison's true lane is all ones,
         * so masking 1.0's bits with it gives 1.0 or 0), times the sum's gradient */
        const floatV d = va - vb, gli = (floatV)(gl_img);
        const intV one = (intV)(0x3f800000);
        const floatV sl = gli * (as_floatV((d > 0.f) & one) - as_floatV((d < 0.f) & one));
        ga = ga + sl;
    #if GRAD_B
        gb = gb - sl;
    #endif
    #endif
        store_row(ga, da + x0, n);
    #if GRAD_B
        store_row(gb, db + x0, n);
    #endif
    }
}

/* dL/d the |a - b| sum of image p / C (read only with L1) */
#if L1
#define GL_IMG(gl, i) ((gl)[i])
#else
#define GL_IMG(gl, i) 0.f
#endif

__kernel void ssim_vpass_grad(const int W, const int H, const int C,
                              __global const float *hc, __global const float *a,
                              __global const float *b, __global const float *g,
                              __global const float *gl, __constant float *w,
                              __global float *da, __global float *db)
{
    const int y = get_global_id(1), p = get_global_id(2);
    const int xs = get_global_id(0) * SPAN;
    if (y >= H || xs >= W) return;
    const size_t plane = (size_t)W * H, off = (size_t)p * plane + (size_t)y * W;
    vgrad_row(hc + (size_t)p * plane, plane * get_global_size(2), 0, W, H, y, xs, w, a + off,
              b + off, g[p / C], GL_IMG(gl, p / C), da + off, db + off);
}

/* The backward's two passes in one launch, for a CPU (as ssim_forward_rows): work-item
 * (band, p) passes the coefficient rows its band needs horizontally into its slice of
 * ring[NB*P][4][WIN][W], then each of its rows vertically into da (and db). */
__kernel void ssim_backward_rows(const int W, const int H, const int C, const int band_rows,
                                 __global const float *coef, __global const float *a,
                                 __global const float *b, __global const float *g,
                                 __global const float *gl, __constant float *w,
                                 __global float *da, __global float *db,
                                 __global float *ring)
{
    const int band = get_global_id(0), p = get_global_id(1);
    const int y0 = band * band_rows;
    if (y0 >= H) return;
    const int y1 = (y0 + band_rows < H ? y0 + band_rows : H);
    const size_t plane = (size_t)W * H, pp = (size_t)p * plane;
    const size_t np = plane * get_global_size(1);
    const size_t rstride = (size_t)WIN * W;
    __global float *rg = ring + ((size_t)p * get_global_size(0) + band) * 4 * rstride;
    const float g_img = g[p / C], gl_img = GL_IMG(gl, p / C);
    int next = (y0 - HALF > 0 ? y0 - HALF : 0);
    for (int y = y0; y < y1; ++y) {
        const int need = (y + HALF < H ? y + HALF : H - 1);
        for (; next <= need; ++next)
            hgrad_row(coef + pp + (size_t)next * W, np, W, 0, w,
                      rg + (size_t)(next % WIN) * W, rstride);
        const size_t off = pp + (size_t)y * W;
        vgrad_row(rg, rstride, 1, W, H, y, 0, w, a + off, b + off, g_img, gl_img, da + off,
                  db + off);
    }
}
