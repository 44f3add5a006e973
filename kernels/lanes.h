/* lanes.h -- GLANES Gaussians per work-item, as the lanes of one vector (vf, vi).
 *
 * On a CPU device (GLANES 16) a work-item takes Gaussians i0 ... i0 + 15 as the lanes of a
 * float16; elsewhere (GLANES 1) one Gaussian, as plain floats. PoCL does not run a
 * one-Gaussian kernel on its SIMD lanes when clang's SLP pass has already paired its x and
 * y arithmetic into short vectors (a work-group loop holding vector values is not
 * vectorised), so the per-Gaussian stages (project.cl, project_bwd.cl, blend_fwd.cl's
 * pack_splats) write their arithmetic once over vf and get the lanes explicitly. Each lane
 * does what a one-Gaussian work-item does, as the same expressions (contraction is off,
 * common.h), so every GLANES gives the same bits. Lanes past n compute on a copy of
 * Gaussian n - 1 and store nothing: gather clamps the index, scatter stops at n.
 */
#ifndef GAVATAR_LANES_H
#define GAVATAR_LANES_H

#include "common.h"

#ifndef GLANES
#define GLANES 1
#endif
#if GLANES == 16
typedef float16 vf;
typedef int16 vi;
#define VSQRT(x) sqrt16(x)
#define VCEIL(x) CEIL16(x)
#define VFLOOR(x) FLOOR16(x)
#define VTOINT(x) TO_INT16(x)
#elif GLANES == 1
typedef float vf;
typedef int vi;
#define VSQRT(x) F_SQRT(x)
#define VCEIL(x) F_CEIL(x)
#define VFLOOR(x) F_FLOOR(x)
#define VTOINT(x) ((int)(x))
#else
#error "GLANES must be 1 or 16"
#endif

/* lane k = p[(i0 + k) * stride + off], the Gaussian index clamped to n - 1 (offsets from
 * the work-item's first Gaussian are small ints: one 16-lane gather on AVX-512) */
INLINE vf gather(__global const float *p, int stride, int off, int i0, int n)
{
#if GLANES == 1
    return p[(size_t)i0 * stride + off];
#else
    __global const float *base = p + (size_t)i0 * stride + off;
    const int last = n - 1 - i0;
    float t[GLANES];
    for (int k = 0; k < GLANES; ++k) t[k] = base[imin(k, last) * stride];
    return LD16F(t);
#endif
}

INLINE vi gather_int(__global const int *p, int i0, int n)
{
#if GLANES == 1
    return p[i0];
#else
    const int last = n - 1 - i0;
    int t[GLANES];
    for (int k = 0; k < GLANES; ++k) t[k] = p[i0 + imin(k, last)];
    return LD16I(t);
#endif
}

/* p[(i0 + k) * stride + off] = lane k, for the lanes below n */
INLINE void scatter(vf v, __global float *p, int stride, int off, int i0, int n)
{
#if GLANES == 1
    p[(size_t)i0 * stride + off] = v;
#else
    __global float *base = p + (size_t)i0 * stride + off;
    float t[GLANES];
    ST16F(v, t);
    const int m = imin(GLANES, n - i0);
    for (int k = 0; k < m; ++k) base[k * stride] = t[k];
#endif
}

INLINE void scatter_int(vi v, __global int *p, int i0, int n)
{
#if GLANES == 1
    p[i0] = v;
#else
    int t[GLANES];
    ST16I(v, t);
    const int m = imin(GLANES, n - i0);
    for (int k = 0; k < m; ++k) p[i0 + k] = t[k];
#endif
}

/* min, max, common.h's fclamp and finite, lane by lane */
INLINE vf vmin2(vf a, vf b) { return a < b ? a : b; }
INLINE vf vmax2(vf a, vf b) { return a > b ? a : b; }
INLINE vf vclamp(vf v, float lo, float hi) { return v < lo ? (vf)(lo) : (v > hi ? (vf)(hi) : v); }
INLINE vi vfinite(vf x) { return x == x && x != INFINITY && x != -INFINITY; }

#endif
