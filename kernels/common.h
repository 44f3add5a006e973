/* common.h -- math shared by every stage (graphdeco's auxiliary.h).
 *
 * The rasterizer's constants (TILE, NEAR_Z, W_EPS, FRUSTUM_CLAMP, LOWPASS, SIGMA_EXTENT,
 * MIN_LAMBDA, RADIUS_MAX, ALPHA_MIN, ALPHA_MAX, T_MIN, the SH constants SH_C0, SH_C1,
 * SH_C2_0..4, SH_C3_0..6) and the record layouts the kernels write (the splat record: REC
 * floats, slots R_*; the blend gradient: NG floats, slots GSLOT_*; the backward's per-splat
 * moments: NM floats, GM_*) are defined once, with their reasons, in gavatar_cl/constants.py,
 * which passes them to every build as -D options (gavatar_cl/cl/program.py). Nothing here
 * restates a number of theirs.
 */
#ifndef GAVATAR_COMMON_H
#define GAVATAR_COMMON_H

#if !defined(TILE) || !defined(REC) || !defined(NG)
#error "build through gavatar_cl.cl.program: the constants come from gavatar_cl/constants.py"
#endif

/* The forward and backward blends must make the same skip/stop decisions bit for bit, so
 * no kernel may fuse a*b+c differently from another: contraction is off everywhere. */
#pragma OPENCL FP_CONTRACT OFF

/* Where the host knows the compiler is PoCL's clang (-DCLANG_BUILTINS=1): the large
 * per-Gaussian helpers are always inlined (an out-of-line call blocks the runtime's
 * vectorisation across work-items), and sqrt/floor/ceil are the compiler's one-instruction
 * builtins. Elsewhere plain `inline` and the OpenCL builtins. */
#if CLANG_BUILTINS
#define INLINE inline __attribute__((always_inline))
#define F_SQRT(x) __builtin_sqrtf(x)
#define F_FLOOR(x) __builtin_floorf(x)
#define F_CEIL(x) __builtin_ceilf(x)
#else
#define INLINE inline
#define F_SQRT(x) sqrt(x)
#define F_FLOOR(x) floor(x)
#define F_CEIL(x) ceil(x)
#endif

/* Plain-C forms of min/max/clamp/select/any/isfinite/vload/vstore for the hot loops: some OpenCL CPU runtimes
 * (PoCL's distro builds) call their builtins out of line, which costs more than the
 * arithmetic around them. The semantics are the builtins' for non-NaN inputs. */
inline int imin(int a, int b) { return a < b ? a : b; }
inline int imax(int a, int b) { return a > b ? a : b; }
inline float fclamp(float v, float lo, float hi) { return v < lo ? lo : (v > hi ? hi : v); }
inline float16 sel16(float16 a, float16 b, int16 m)   /* m lanes -1: b, 0: a */
{
    return as_float16((as_int16(a) & ~m) | (as_int16(b) & m));
}
inline int16 seli16(int16 a, int16 b, int16 m) { return (a & ~m) | (b & m); }
inline int finite(float x) { return x == x && x != INFINITY && x != -INFINITY; }
inline int is_nan(float x) { return x != x; }
inline float2 ld2(__global const float *p, size_t i) { return (float2)(p[2 * i], p[2 * i + 1]); }
inline float3 ld3(__global const float *p, size_t i)
{
    return (float3)(p[3 * i], p[3 * i + 1], p[3 * i + 2]);
}
inline void st2(float2 v, size_t i, __global float *p) { p[2 * i] = v.x; p[2 * i + 1] = v.y; }
inline void st3(float3 v, size_t i, __global float *p)
{
    p[3 * i] = v.x; p[3 * i + 1] = v.y; p[3 * i + 2] = v.z;
}
/* argument order of vloadn / vstoren */
#define LD2(i, p) ld2((p), (i))
#define LD3(i, p) ld3((p), (i))
#define ST2(v, i, p) st2((v), (i), (p))
#define ST3(v, i, p) st3((v), (i), (p))
inline int any16(int16 m)
{
    int8 a = m.lo | m.hi;
    int4 b = a.lo | a.hi;
    int2 c = b.lo | b.hi;
    return (c.x | c.y) != 0;
}

/* graphdeco's ndc2Pix: pixel (x, y) has its centre at integer (x, y). A macro: the same
 * operations for a float or, lane by lane, a vector (project_math.h). */
#define NDC2PIX(v, size) ((((v) + 1.0f) * (float)(size) - 1.0f) * 0.5f)

/* One axis of the tile rectangle [min, max) touched by a splat at pixel coordinate p with
 * radius r, clamped to [0, g] by CLAMP (fclamp; project_math.h's vclamp for vectors, so
 * project_fwd's tile counts and bin's rectangles come from the same operations). Clamping
 * happens in float, before the conversion, so huge or far-off splats cannot overflow the
 * int conversion (undefined behaviour in C). Truncation toward zero as graphdeco. */
#define TILE_MIN(p, r, g, CLAMP) CLAMP(((p) - (r)) / (float)TILE, 0.0f, (g))
#define TILE_MAX(p, r, g, CLAMP) CLAMP(((p) + (r) + (float)(TILE - 1)) / (float)TILE, 0.0f, (g))

inline void tile_rect(float2 p, float r, int grid_x, int grid_y, int2 *rmin, int2 *rmax)
{
    float gx = (float)grid_x, gy = (float)grid_y;
    (*rmin).x = (int)TILE_MIN(p.x, r, gx, fclamp);
    (*rmin).y = (int)TILE_MIN(p.y, r, gy, fclamp);
    (*rmax).x = (int)TILE_MAX(p.x, r, gx, fclamp);
    (*rmax).y = (int)TILE_MAX(p.y, r, gy, fclamp);
}

/* The exponent of a splat at offset d = mean - pixel: -0.5 (a dx^2 + c dy^2) - b dx dy. */
inline float splat_power(float3 con, float dx, float dy)
{
    return -0.5f * (con.x * dx * dx + con.z * dy * dy) - con.y * dx * dy;
}

/* The pixels a blend work-item owns: the rows [*py0, *py0 + *nrows) (nrows >= 0) and the
 * columns [*x0, *x0 + *ncols) of `rows` rows from row `row0` of tile `tile`, clipped to the
 * image. One definition, so the forward and backward passes cover the same pixels. */
inline void tile_block(int tile, int row0, int rows, int grid_x, int W, int H, int *x0,
                       int *py0, int *ncols, int *nrows)
{
    *x0 = (tile % grid_x) * TILE;
    *py0 = (tile / grid_x) * TILE + row0;
    *ncols = imin(TILE, W - *x0);
    *nrows = imax(0, imin(rows, H - *py0));
}

/* A splat as the blend reads it: one REC-float record per Gaussian (blend_fwd.cl:
 * pack_splats; slots R_* from constants.py's SPLAT_RECORD), so a tile's walk touches one
 * cache line per splat. The walks read the j-th sorted intersection's record through gid
 * (SPLAT_REC), not a copy of every record in sorted order: on a CPU that copy (64 bytes
 * written and read again per intersection) cost more than the walks' indirect reads, given
 * that each walk prefetches the record REC_AHEAD intersections ahead of the one it blends
 * (the records a tile reads are scattered, so the hardware's stream prefetcher sees no
 * pattern: without it the forward walk was ~40% slower). On other devices PREFETCH_REC is
 * nothing: a GPU hides the latency with its other work-groups. */
#define SPLAT_REC(recs, gid, j) ((recs) + (size_t)(gid)[j] * REC)
#define REC_AHEAD 4
#if CLANG_BUILTINS
#define PREFETCH_REC(recs, gid, j) __builtin_prefetch(SPLAT_REC(recs, gid, j))
#else
#define PREFETCH_REC(recs, gid, j) ((void)0)
#endif

/* Bits of the columns [lo, hi] (0 <= lo, hi < 32); 0 when lo > hi. */
inline uint col_bits(int lo, int hi)
{
    return lo > hi ? 0u : (uint)((2ul << hi) - (1ul << lo));
}

/* Columns (bits, relative to x0, within [0, ncols)) the splat's reach spans on any row. */
inline uint splat_cols(__global const float *rec, int x0, int ncols)
{
    float a = fclamp(rec[R_XLO] - (float)x0, -1.0f, (float)ncols);
    float b = fclamp(rec[R_XHI] - (float)x0, -1.0f, (float)ncols);
    return col_bits(imax((int)a, 0), imin((int)b, ncols - 1));
}

/* Columns (bits, as splat_cols) of the row at offset dy = my - row that the splat may reach.
 * For fixed dy, a dx^2 + 2 b dy dx + c dy^2 <= t  <=>  |dx + b dy / a| <= F_SQRT(a t - det
 * dy^2) / a, and the pixel column is mx - dx. */
inline uint splat_row_cols(__global const float *rec, float dy, int x0, int ncols)
{
    float inva = rec[R_INVA];
    if (inva == 0.0f) return col_bits(0, ncols - 1);
    float disc = rec[R_A] * rec[R_T] - rec[R_DET] * dy * dy;
    if (disc < 0.0f) return 0u;
    float hw = F_SQRT(disc) * inva;
    float cx = rec[R_MX] + rec[R_B] * dy * inva - (float)x0;
    float fl = F_FLOOR(cx - hw) - 1.0f, fh = F_CEIL(cx + hw) + 1.0f;
    if (is_nan(fl) || is_nan(fh)) return col_bits(0, ncols - 1);
    return col_bits(imax((int)fclamp(fl, -1.0f, (float)ncols), 0),
                    imin((int)fclamp(fh, -1.0f, (float)ncols), ncols - 1));
}

/* Rows [*r0, *r1] of the rows [py0, py0 + nrows) that a splat's reach covers. */
inline int splat_rows(__global const float *rec, int py0, int nrows, int *r0, int *r1)
{
    if (rec[R_T] < 0.0f) return 0;
    float a = fclamp(rec[R_YLO] - (float)py0, -1.0f, (float)nrows);
    float b = fclamp(rec[R_YHI] - (float)py0, -1.0f, (float)nrows);
    *r0 = imax((int)a, 0);
    *r1 = imin((int)b, nrows - 1);
    return *r0 <= *r1;
}

/* Index of the highest set bit of a non-zero mask (OpenCL 1.2 has clz, not ctz). */
inline int top_bit(uint bits) { return 31 - (int)clz(bits); }

/* One splat's alpha at a pixel, graphdeco's rule. Returns 0 when the pair is skipped
 * (power > 0 or alpha < 1/255); *g receives exp(power). */
inline float splat_alpha(float3 con, float opacity, float dx, float dy, float *g)
{
    float power = splat_power(con, dx, dy);
    if (power > 0.0f) return 0.0f;
    *g = exp(power);
    float alpha = opacity * *g;
    alpha = alpha < ALPHA_MAX ? alpha : ALPHA_MAX;
    return alpha < ALPHA_MIN ? 0.0f : alpha;
}

/* Row-vector form (blend_*_vec, CPUs): a tile row is one float16, lane c = column x0 + c.
 * The forward and backward both take alpha from splat_alpha16, so they agree bit for bit
 * (they must not mix it with the scalar splat_alpha: exp's vector and scalar forms may
 * differ in the last ulp). */
#define LANES ((float16)(0.f, 1.f, 2.f, 3.f, 4.f, 5.f, 6.f, 7.f, 8.f, 9.f, 10.f, 11.f, 12.f, \
                         13.f, 14.f, 15.f))

/* Lanes (-1 = set) of the columns the splat's reach spans, as splat_cols. */
inline int16 splat_cols16(__global const float *rec, int x0)
{
    float16 x = LANES + (float)x0;
    return (x >= rec[R_XLO]) & (x <= rec[R_XHI]);
}

/* Lanes the splat may reach on the row at offset dy = my - row (splat_row_cols' span as a
 * lane mask): the exact ellipse, so the vector alpha runs only where it can matter. */
inline int16 splat_row_lanes(__global const float *rec, float dy, int x0)
{
    float inva = rec[R_INVA];
    if (inva == 0.0f) return (int16)(-1);
    float disc = rec[R_A] * rec[R_T] - rec[R_DET] * dy * dy;
    if (disc < 0.0f) return (int16)(0);
    float hw = F_SQRT(disc) * inva;
    float cx = rec[R_MX] + rec[R_B] * dy * inva - (float)x0;
    float lo = F_FLOOR(cx - hw) - 1.0f, hi = F_CEIL(cx + hw) + 1.0f;
    if (is_nan(lo) || is_nan(hi)) return (int16)(-1);
    return (LANES >= lo) & (LANES <= hi);
}

/* The lane kernels' whole-row forms. A tile row's columns as bits (bit c = column x0 + c)
 * and the tile's sixteen rows as the lanes of one vector (lane r = row py0 + r): a splat's
 * reach on every row is computed at once, and a walk visits only the rows that hold a
 * candidate pixel, with no branch per row. PoCL (CLANG_BUILTINS) gets the compiler's vector
 * sqrt/floor/ceil/convert/reduce and plain vector accesses to private arrays (its distro
 * build calls the OpenCL builtins out of line, each vector through memory); elsewhere the
 * OpenCL builtins. Every one is exact, so both forms give the same bits. */
#define ILANES ((int16)(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15))
#define POW2_16 ((int16)(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096, 8192, \
                         16384, 32768))
#if CLANG_BUILTINS
#define SQRT_LANE_(i) r.s##i = __builtin_sqrtf(x.s##i)
inline float16 sqrt16(float16 x)   /* lane by lane: the compiler joins it into one vsqrtps */
{
    float16 r;
    SQRT_LANE_(0); SQRT_LANE_(1); SQRT_LANE_(2); SQRT_LANE_(3);
    SQRT_LANE_(4); SQRT_LANE_(5); SQRT_LANE_(6); SQRT_LANE_(7);
    SQRT_LANE_(8); SQRT_LANE_(9); SQRT_LANE_(a); SQRT_LANE_(b);
    SQRT_LANE_(c); SQRT_LANE_(d); SQRT_LANE_(e); SQRT_LANE_(f);
    return r;
}
#define FLOOR16(x) __builtin_elementwise_floor(x)
#define CEIL16(x) __builtin_elementwise_ceil(x)
#define TO_INT16(x) __builtin_convertvector((x), int16)
#define OR16(m) __builtin_reduce_or(m)
#define LOW_BIT(b) __builtin_ctz(b)
typedef float f16_u __attribute__((ext_vector_type(16), aligned(4)));
typedef float f8_u __attribute__((ext_vector_type(8), aligned(4)));
typedef int i16_u __attribute__((ext_vector_type(16), aligned(4)));
#define LD16F(p) (*(const f16_u *)(p))
#define LD16I(p) (*(const i16_u *)(p))
#define ST16F(v, p) (*(f16_u *)(p) = (v))
#define ST16I(v, p) (*(i16_u *)(p) = (v))
#define ST8F(v, p) (*(f8_u *)(p) = (v))
#define LD8F(p) (*(const f8_u *)(p))
typedef int i8_u __attribute__((ext_vector_type(8), aligned(4)));
#define LD8I(p) (*(const i8_u *)(p))
#define ST8I(v, p) (*(i8_u *)(p) = (v))
#define LD8F_GLOBAL(p) (*(__global const f8_u *)(p))
#else
#define sqrt16(x) sqrt(x)
#define FLOOR16(x) floor(x)
#define CEIL16(x) ceil(x)
#define TO_INT16(x) convert_int16(x)
inline int OR16(int16 m)
{
    int8 a = m.lo | m.hi;
    int4 b = a.lo | a.hi;
    int2 c = b.lo | b.hi;
    return c.x | c.y;
}
#define LOW_BIT(b) (31 - (int)clz((uint)(b) & -(uint)(b)))
#define LD16F(p) vload16(0, p)
#define LD16I(p) vload16(0, p)
#define ST16F(v, p) vstore16((v), 0, p)
#define ST16I(v, p) vstore16((v), 0, p)
#define ST8F(v, p) vstore8((v), 0, p)
#define LD8F(p) vload8(0, p)
#define LD8I(p) vload8(0, p)
#define ST8I(v, p) vstore8((v), 0, p)
#define LD8F_GLOBAL(p) vload8(0, p)
#endif

/* A vector of per-row bits, read one row at a time: on AVX-512 a permute from the register
 * (a store and narrow reloads would wait on store forwarding every splat), else a private
 * array. ROW_BITS(name); ROW_BITS_SET(name, v); ROW_BITS_GET(name, r). */
#if CLANG_BUILTINS && defined(__AVX512F__)
#define ROW_BITS(name) int16 name
#define ROW_BITS_SET(name, v) ((name) = (v))
#define ROW_BITS_GET(name, r) (as_int16(__builtin_ia32_permvarsi512((name), (int16)(r))).s0)
#else
#define ROW_BITS(name) int name[TILE]
#define ROW_BITS_SET(name, v) ST16I((v), (name))
#define ROW_BITS_GET(name, r) ((name)[r])
#endif

/* lane mask (lanes -1 / 0) <-> bits (bit c = lane c); AVX-512's one-instruction form where
 * the compiler targets it */
#if CLANG_BUILTINS && defined(__AVX512DQ__)
inline int bits16(int16 m) { return (int)(ushort)__builtin_ia32_cvtd2mask512(m); }
#else
inline int bits16(int16 m) { return OR16(m & POW2_16); }
#endif
inline int16 lanes16(int bits) { return ((int16)(bits) & POW2_16) != 0; }

/* splat_row_lanes for all sixteen rows py0 .. py0 + 15 at once, as bits: lane r holds the
 * columns the splat may reach on row py0 + r (the same arithmetic, lane by lane, as
 * splat_row_lanes, so the same columns; and'ed with splat_cols16's), 0 for rows outside
 * splat_rows' span. Needs rec[R_T] >= 0 (splat_rows' first test). (float)py0 + r is
 * (float)(py0 + r): both exact. */
INLINE int16 splat_row_bits16(__global const float *rec, int x0, int py0)
{
    const int cols = bits16(splat_cols16(rec, x0));
    /* splat_rows' rows as lanes (its bounds are whole numbers or infinite, so comparing
     * the row itself decides as its clamp does); rows past the image are the callers' */
    const float16 y = (float)py0 + LANES;
    const int16 rows = (y >= rec[R_YLO]) & (y <= rec[R_YHI]) & (int16)(cols);
    float inva = rec[R_INVA];
    if (inva == 0.0f) return rows;
    float16 dy = rec[R_MY] - y;
    float16 disc = rec[R_A] * rec[R_T] - rec[R_DET] * dy * dy;
    float16 hw = sqrt16(disc) * inva;
    float16 cx = rec[R_MX] + rec[R_B] * dy * inva - (float)x0;
    float16 lo = FLOOR16(cx - hw) - 1.0f, hi = CEIL16(cx + hw) + 1.0f;
    int16 nan = (lo != lo) | (hi != hi);       /* NaN bounds: every column, as the scalar */
    /* column c is in [lo, hi] iff it is in [clamp(lo, 0, 16), clamp(hi, -1, 15)] (NaN
     * bounds made 0 first: the conversion is then defined) */
    lo = sel16(lo, (float16)(0.0f), (lo < 0.0f) | nan);
    lo = sel16(lo, (float16)(16.0f), lo > 16.0f);
    hi = sel16(hi, (float16)(-1.0f), (hi < -1.0f) | nan);
    hi = sel16(hi, (float16)(15.0f), hi > 15.0f);
    int16 il = TO_INT16(lo), ih = TO_INT16(hi);
    int16 span = (((int16)(1) << (ih + 1)) - ((int16)(1) << il)) & (il <= ih);
    span = seli16(span, (int16)(0xffff), nan);
    span &= ~(disc < 0.0f);                    /* checked first in splat_row_lanes */
    return span & rows;
}

/* exp over 16 lanes, inline (Cephes' expf: Cody-Waite reduction by ln 2, a degree-6
 * polynomial, scaling by 2^n through the exponent bits; about 1 ulp). The library exp is an
 * out-of-line call on some CPU runtimes, and a call makes every live vector register be
 * saved and restored around it, in the blend's innermost loop. Inputs below -87 (results
 * below 1.6e-38, far under the 1/255 cut) are clamped. Both blend passes use this one
 * function, so they agree bit for bit. Contraction is on in here only: the reduction and
 * Horner steps a * b + c become fused multiply-adds where the device has them (about a
 * tenth of each blend pass on this CPU), the same in every kernel that inlines it. */
inline float16 exp16(float16 x)
{
#pragma OPENCL FP_CONTRACT ON
    const float16 magic = (float16)(12582912.0f);          /* 1.5 * 2^23: round to int */
    x = sel16(x, (float16)(-87.0f), x < -87.0f);
    float16 nm = x * 1.44269504088896341f + magic;
    float16 n = nm - magic;
    float16 r = x - n * 0.693359375f;
    r = r - n * -2.12194440e-4f;
    float16 p = (float16)(1.9875691500e-4f);
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * (r * r) + r + 1.0f;
    int16 e = (as_int16(nm) - as_int16(magic)) + 127;
    return p * as_float16(e << 23);
}

/* alpha over a row (0 where skipped: power > 0 or alpha < 1/255); *g gets exp(power). */
inline float16 splat_alpha16(float3 con, float opacity, float mx, int x0, float dy,
                             float16 *dx, float16 *g)
{
    *dx = (mx - (float)x0) - LANES;
    float16 power = -0.5f * (con.x * *dx * *dx + con.z * dy * dy) - con.y * *dx * dy;
    *g = exp16(power);
    float16 alpha = opacity * *g;
    alpha = sel16(alpha, (float16)(ALPHA_MAX), alpha > ALPHA_MAX);
    return sel16(alpha, (float16)(0.0f), (power > 0.0f) | (alpha < ALPHA_MIN));
}

/* splat_alpha16 over lanes of any rows and columns: (dx, dy) per lane, the same operations
 * lane by lane (so the same bits as splat_alpha16 for the same pixel). */
inline float16 splat_alpha16v(float3 con, float opacity, float16 dx, float16 dy, float16 *g)
{
    float16 power = -0.5f * (con.x * dx * dx + con.z * dy * dy) - con.y * dx * dy;
    *g = exp16(power);
    float16 alpha = opacity * *g;
    alpha = sel16(alpha, (float16)(ALPHA_MAX), alpha > ALPHA_MAX);
    return sel16(alpha, (float16)(0.0f), (power > 0.0f) | (alpha < ALPHA_MIN));
}

/* Sum of the 16 lanes, in a fixed order. */
inline float hsum16(float16 v)
{
    float8 a = v.lo + v.hi;
    float4 b = a.lo + a.hi;
    float2 c = b.lo + b.hi;
    return c.x + c.y;
}

/* hsum16 of eight vectors at once: the same additions in the same order (lane i + lane i+8,
 * then + 4, + 2, + 1), each level's pairs of vectors packed into one, so eight sums take
 * eight vector additions instead of thirty-two. Returns (hsum16(v[0]), ..., hsum16(v[7])). */
inline float8 hsum16x8(float16 v0, float16 v1, float16 v2, float16 v3, float16 v4,
                       float16 v5, float16 v6, float16 v7)
{
    float16 p0 = (float16)(v0.lo, v1.lo) + (float16)(v0.hi, v1.hi);  /* [v0 8 | v1 8] */
    float16 p1 = (float16)(v2.lo, v3.lo) + (float16)(v2.hi, v3.hi);
    float16 p2 = (float16)(v4.lo, v5.lo) + (float16)(v4.hi, v5.hi);
    float16 p3 = (float16)(v6.lo, v7.lo) + (float16)(v6.hi, v7.hi);
    float16 q0 = (float16)(p0.s0123, p0.s89ab, p1.s0123, p1.s89ab)      /* 4 lanes each */
               + (float16)(p0.s4567, p0.scdef, p1.s4567, p1.scdef);
    float16 q1 = (float16)(p2.s0123, p2.s89ab, p3.s0123, p3.s89ab)
               + (float16)(p2.s4567, p2.scdef, p3.s4567, p3.scdef);
    float16 r = (float16)(q0.s01, q0.s45, q0.s89, q0.scd, q1.s01, q1.s45, q1.s89, q1.scd)
              + (float16)(q0.s23, q0.s67, q0.sab, q0.sef, q1.s23, q1.s67, q1.sab, q1.sef);
    return r.even + r.odd;
}

#endif
