/* project.cl -- stage 1: per-Gaussian projection (EWA splatting), forward. The backward is
 * kernels/project_bwd.cl (the same arithmetic, LANES Gaussians per work-item).
 *
 * project_fwd   one work-item per Gaussian, global size >= n (1D, any local size).
 *   in : means[n,3], scales[n,3] (COV_MODE 0 and 3) or [n,1] (COV_MODE 1), quats[n,4]
 *        (w,x,y,z; COV_MODE 0, not normalised here), cov3d[n,6] (COV_MODE 2: xx xy xz yy yz
 *        zz),
 *        shs[n,SH_STRIDE,3] (SH_DEGREE >= 0) or rgb[n,3] (SH_DEGREE < 0, copied through by
 *        the host), viewm[16], projm[16] (row-vector matrices: p' = [p,1] @ M), campos[3].
 *   out: means2d[n,2] (pixels), conics[n,3] (a,b,c of the inverse 2D covariance), depths[n],
 *        radii[n] (0 = culled), tiles[n] (tiles touched, 0 = culled), rgb[n,3] (SH only).
 *
 * Variants (-D): COV_MODE (0 anisotropic, 1 isotropic, 2 precomputed, 3 axis-aligned: three
 * scales and no rotation -- COV_MODE 0 with identity quaternions, bit for bit, forward and
 * dL/dscales), SH_DEGREE (-1 RGB, 0..3), SH_STRIDE.
 */
#include "common.h"

#ifndef COV_MODE
#define COV_MODE 0
#endif
#ifndef SH_DEGREE
#define SH_DEGREE -1
#endif
#ifndef SH_STRIDE
#define SH_STRIDE 1
#endif

typedef struct { float m[6]; } sym3;   /* xx xy xz yy yz zz */

INLINE float s3(const sym3 *s, int i, int j)
{
    const int idx[9] = {0, 1, 2, 1, 3, 4, 2, 4, 5};
    return s->m[idx[i * 3 + j]];
}

/* Standard rotation matrix of an unnormalised quaternion (w, x, y, z), row-major. */
INLINE void quat_to_rot(float4 q, float R[9])
{
    float r = q.x, x = q.y, y = q.z, z = q.w;
    R[0] = 1.f - 2.f * (y * y + z * z); R[1] = 2.f * (x * y - r * z); R[2] = 2.f * (x * z + r * y);
    R[3] = 2.f * (x * y + r * z); R[4] = 1.f - 2.f * (x * x + z * z); R[5] = 2.f * (y * z - r * x);
    R[6] = 2.f * (x * z - r * y); R[7] = 2.f * (y * z + r * x); R[8] = 1.f - 2.f * (x * x + y * y);
}

INLINE sym3 cov3d_of(int i, __global const float *scales, __global const float *quats,
                     __global const float *cov3d, float mod, float R[9], float3 *s_out)
{
    sym3 S;
#if COV_MODE == 2
    for (int k = 0; k < 6; ++k) S.m[k] = cov3d[i * 6 + k];
#elif COV_MODE == 1
    float s = scales[i] * mod;
    *s_out = (float3)(s, s, s);
    float v = s * s;
    S.m[0] = v; S.m[1] = 0.f; S.m[2] = 0.f; S.m[3] = v; S.m[4] = 0.f; S.m[5] = v;
#elif COV_MODE == 3
    float3 s = LD3(i, scales) * mod;
    *s_out = s;
    S.m[0] = s.x * s.x; S.m[1] = 0.f; S.m[2] = 0.f;
    S.m[3] = s.y * s.y; S.m[4] = 0.f; S.m[5] = s.z * s.z;
#else
    float3 s = LD3(i, scales) * mod;
    *s_out = s;
    quat_to_rot(LD4(i, quats), R);
    /* Sigma = R diag(s^2) R^T */
    float M[9];
    for (int r = 0; r < 3; ++r) {
        M[r * 3 + 0] = R[r * 3 + 0] * s.x;
        M[r * 3 + 1] = R[r * 3 + 1] * s.y;
        M[r * 3 + 2] = R[r * 3 + 2] * s.z;
    }
    int k = 0;
    for (int a = 0; a < 3; ++a)
        for (int b = a; b < 3; ++b, ++k)
            S.m[k] = M[a * 3 + 0] * M[b * 3 + 0] + M[a * 3 + 1] * M[b * 3 + 1] + M[a * 3 + 2] * M[b * 3 + 2];
#endif
    return S;
}

/* Everything the forward computes for one Gaussian, kept for the backward's chain rule. */
typedef struct {
    float3 pv;          /* view-space mean */
    float4 ph;          /* homogeneous clip-space mean */
    float tx, ty;       /* clamped view x, y for the Jacobian */
    int xin, yin;       /* 1 where x/z, y/z were inside the clamp */
    float T[6];         /* T = J Rcam, 2x3 row-major */
    float a, b, c;      /* 2D covariance with the low-pass */
} proj_state;

/* View-space point [p, 1] @ V (row-vector form: p' = [p,1] @ M). */
INLINE float3 view_point(float3 p, __global const float *V)
{
    return (float3)(p.x * V[0] + p.y * V[4] + p.z * V[8] + V[12],
                    p.x * V[1] + p.y * V[5] + p.z * V[9] + V[13],
                    p.x * V[2] + p.y * V[6] + p.z * V[10] + V[14]);
}

/* Homogeneous clip-space point [p, 1] @ P (row-vector form, as view_point). */
INLINE float4 clip_point(float3 p, __global const float *P)
{
    return (float4)(p.x * P[0] + p.y * P[4] + p.z * P[8] + P[12],
                    p.x * P[1] + p.y * P[5] + p.z * P[9] + P[13],
                    p.x * P[2] + p.y * P[6] + p.z * P[10] + P[14],
                    p.x * P[3] + p.y * P[7] + p.z * P[11] + P[15]);
}

INLINE void cov2d_of(proj_state *st, const sym3 *S, __global const float *V, float fx, float fy,
                     float tanfovx, float tanfovy)
{
    float tz = st->pv.z;
    float limx = FRUSTUM_CLAMP * tanfovx, limy = FRUSTUM_CLAMP * tanfovy;
    float txtz = st->pv.x / tz, tytz = st->pv.y / tz;
    st->xin = (txtz >= -limx && txtz <= limx);
    st->yin = (tytz >= -limy && tytz <= limy);
    st->tx = fmin2(limx, fmax2(-limx, txtz)) * tz;
    st->ty = fmin2(limy, fmax2(-limy, tytz)) * tz;
    float j00 = fx / tz, j02 = -(fx * st->tx) / (tz * tz);
    float j11 = fy / tz, j12 = -(fy * st->ty) / (tz * tz);
    /* Rcam = V3^T: Rcam[r][c] = V[4c + r] */
    for (int c = 0; c < 3; ++c) {
        st->T[c] = j00 * V[4 * c + 0] + j02 * V[4 * c + 2];
        st->T[3 + c] = j11 * V[4 * c + 1] + j12 * V[4 * c + 2];
    }
    float u[3], w[3];
    for (int r = 0; r < 3; ++r) {
        u[r] = s3(S, r, 0) * st->T[0] + s3(S, r, 1) * st->T[1] + s3(S, r, 2) * st->T[2];
        w[r] = s3(S, r, 0) * st->T[3] + s3(S, r, 1) * st->T[4] + s3(S, r, 2) * st->T[5];
    }
    st->a = st->T[0] * u[0] + st->T[1] * u[1] + st->T[2] * u[2] + LOWPASS;
    st->b = st->T[0] * w[0] + st->T[1] * w[1] + st->T[2] * w[2];
    st->c = st->T[3] * w[0] + st->T[4] * w[1] + st->T[5] * w[2] + LOWPASS;
}

#if SH_DEGREE >= 0
/* Colour from SH on the viewing direction; *clamp_mask gets bit k when channel k was < 0. */
INLINE float3 sh_color(int i, float3 p, float3 cam, __global const float *shs, int *clamp_mask)
{
    __global const float *sh = shs + (size_t)i * SH_STRIDE * 3;
    float3 d = p - cam;
    d = d / F_SQRT(d.x * d.x + d.y * d.y + d.z * d.z);
    float x = d.x, y = d.y, z = d.z;
    float3 res = SH_C0 * LD3(0, sh);
#if SH_DEGREE > 0
    res += -SH_C1 * y * LD3(1, sh) + SH_C1 * z * LD3(2, sh) - SH_C1 * x * LD3(3, sh);
#endif
#if SH_DEGREE > 1
    float xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
    res += SH_C2_0 * xy * LD3(4, sh) + SH_C2_1 * yz * LD3(5, sh)
         + SH_C2_2 * (2.f * zz - xx - yy) * LD3(6, sh) + SH_C2_3 * xz * LD3(7, sh)
         + SH_C2_4 * (xx - yy) * LD3(8, sh);
#endif
#if SH_DEGREE > 2
    res += SH_C3_0 * y * (3.f * xx - yy) * LD3(9, sh) + SH_C3_1 * xy * z * LD3(10, sh)
         + SH_C3_2 * y * (4.f * zz - xx - yy) * LD3(11, sh)
         + SH_C3_3 * z * (2.f * zz - 3.f * xx - 3.f * yy) * LD3(12, sh)
         + SH_C3_4 * x * (4.f * zz - xx - yy) * LD3(13, sh) + SH_C3_5 * z * (xx - yy) * LD3(14, sh)
         + SH_C3_6 * x * (xx - 3.f * yy) * LD3(15, sh);
#endif
    res += 0.5f;
    *clamp_mask = (res.x < 0.f ? 1 : 0) | (res.y < 0.f ? 2 : 0) | (res.z < 0.f ? 4 : 0);
    return (float3)(fmax2(res.x, 0.0f), fmax2(res.y, 0.0f), fmax2(res.z, 0.0f));
}
#endif

__kernel void project_fwd(
    const int n, __global const float *means, __global const float *scales,
    __global const float *quats, __global const float *cov3d, __global const float *shs,
    __global const float *V, __global const float *P, const float camx, const float camy,
    const float camz, const int W, const int H, const float tanfovx, const float tanfovy,
    const float fx, const float fy, const float mod, const int grid_x, const int grid_y,
    __global float *means2d, __global float *conics, __global float *depths,
    __global int *radii, __global int *tiles, __global float *rgb)
{
    int i = get_global_id(0);
    if (i >= n) return;
    radii[i] = 0;
    tiles[i] = 0;
    ST2((float2)(0.f), i, means2d);
    ST3((float3)(0.f), i, conics);
    depths[i] = 0.f;
#if SH_DEGREE >= 0
    ST3((float3)(0.f), i, rgb);
#endif

    proj_state st;
    float3 p = LD3(i, means);
    st.pv = view_point(p, V);
    if (!(st.pv.z > NEAR_Z)) return;           /* also rejects NaN */

    float R[9];
    float3 s;
    sym3 S = cov3d_of(i, scales, quats, cov3d, mod, R, &s);
    cov2d_of(&st, &S, V, fx, fy, tanfovx, tanfovy);
    float det = st.a * st.c - st.b * st.b;
    if (det == 0.0f) return;
    float det_inv = 1.f / det;
    float3 con = (float3)(st.c * det_inv, -st.b * det_inv, st.a * det_inv);

    float4 ph = clip_point(p, P);
    float pw = 1.f / (ph.w + W_EPS);
    float2 pix = (float2)(ndc2pix(ph.x * pw, W), ndc2pix(ph.y * pw, H));

    float mid = 0.5f * (st.a + st.c);
    float disc = F_SQRT(fmax2(MIN_LAMBDA, mid * mid - det));
    float radius = F_CEIL(SIGMA_EXTENT * F_SQRT(fmax2(mid + disc, mid - disc)));
    if (!finite(radius) || !finite(pix.x) || !finite(pix.y) || !finite(con.x)
        || !finite(con.y) || !finite(con.z)) return;
    radius = fmin2(radius, RADIUS_MAX);          /* int range; the rect is clamped anyway */
    int2 rmin, rmax;
    tile_rect(pix, radius, grid_x, grid_y, &rmin, &rmax);
    int area = (rmax.x - rmin.x) * (rmax.y - rmin.y);
    if (area == 0) return;

#if SH_DEGREE >= 0
    int cm;
    ST3(sh_color(i, p, (float3)(camx, camy, camz), shs, &cm), i, rgb);
#endif
    ST2(pix, i, means2d);
    ST3(con, i, conics);
    depths[i] = st.pv.z;
    radii[i] = (int)radius;
    tiles[i] = area;
}
