/* project_math.h -- stage 1's per-Gaussian arithmetic, shared by project_fwd (project.cl) and
 * project_bwd (project_bwd.cl), on GLANES Gaussians at once.
 *
 * A work-item takes Gaussians i0 ... i0 + GLANES - 1 as the lanes of one vector (lanes.h: 16
 * on a CPU device, 1 -- plain floats -- elsewhere; every GLANES gives the same bits).
 *
 * Variants (-D): COV_MODE (0 anisotropic, 1 isotropic, 2 precomputed, 3 axis-aligned: three
 * scales and no rotation -- COV_MODE 0 with identity quaternions, bit for bit, forward and
 * dL/dscales), SH_DEGREE (-1 RGB, 0..3), SH_STRIDE, GLANES (1 or 16).
 */
#ifndef PROJECT_MATH_H
#define PROJECT_MATH_H

#include "lanes.h"

#ifndef COV_MODE
#define COV_MODE 0
#endif
#ifndef SH_DEGREE
#define SH_DEGREE -1
#endif
#ifndef SH_STRIDE
#define SH_STRIDE 1
#endif
#define SH_COEFFS ((SH_DEGREE + 1) * (SH_DEGREE + 1))

/* entry (i, j) of the packed symmetric xx xy xz yy yz zz layout */
#define SYM(S, i, j) (S)[(i) <= (j) ? (i) * (5 - (i)) / 2 + (j) : (j) * (5 - (j)) / 2 + (i)]

/* What the forward computes for a vector of Gaussians, kept for the backward's chain rule. */
typedef struct {
    vf px, py, pz;      /* mean */
    vf vx, vy, tz;      /* view-space mean */
    vf S[6];            /* 3D covariance (packed) */
    vf sv[3];           /* scales * mod (COV_MODE 0, 1, 3) */
    vf q[4];            /* quaternion w x y z (COV_MODE 0, not normalised) */
    vf R[9];            /* its rotation, row-major (COV_MODE 0) */
    vi xin, yin;        /* set where x/z, y/z were inside the clamp */
    vf tx, ty;          /* clamped view x, y for the Jacobian */
    vf T[6];            /* T = J Rcam, 2x3 row-major */
    vf a, b, c;         /* 2D covariance with the low-pass */
} proj_lanes;

/* The view-space mean, the 3D covariance (Sigma = R diag(s^2) R^T) and the EWA 2D
 * covariance T Sigma T^T + lowpass of Gaussians i0 ... (row-vector matrices: p' = [p,1] @ M;
 * Rcam[r][c] = V[4c + r]). */
INLINE void project_lanes(proj_lanes *st, int i0, int n, __global const float *means,
                          __global const float *scales, __global const float *quats,
                          __global const float *cov3d, __global const float *V, float fx,
                          float fy, float tanfovx, float tanfovy, float mod)
{
    const vf zero = (vf)(0.f);
    vf px = gather(means, 3, 0, i0, n), py = gather(means, 3, 1, i0, n),
       pz = gather(means, 3, 2, i0, n);
    st->px = px; st->py = py; st->pz = pz;
    st->vx = px * V[0] + py * V[4] + pz * V[8] + V[12];
    st->vy = px * V[1] + py * V[5] + pz * V[9] + V[13];
    st->tz = px * V[2] + py * V[6] + pz * V[10] + V[14];

    vf *S = st->S, *sv = st->sv;
#if COV_MODE == 2
    for (int k = 0; k < 6; ++k) S[k] = gather(cov3d, 6, k, i0, n);
#elif COV_MODE == 1
    sv[0] = gather(scales, 1, 0, i0, n) * mod;
    sv[1] = sv[0];
    sv[2] = sv[0];
    {
        vf v = sv[0] * sv[0];
        S[0] = v; S[1] = zero; S[2] = zero; S[3] = v; S[4] = zero; S[5] = v;
    }
#elif COV_MODE == 3
    for (int c = 0; c < 3; ++c) sv[c] = gather(scales, 3, c, i0, n) * mod;
    S[0] = sv[0] * sv[0]; S[1] = zero; S[2] = zero;
    S[3] = sv[1] * sv[1]; S[4] = zero; S[5] = sv[2] * sv[2];
#else
    for (int c = 0; c < 3; ++c) sv[c] = gather(scales, 3, c, i0, n) * mod;
    for (int c = 0; c < 4; ++c) st->q[c] = gather(quats, 4, c, i0, n);
    {
        /* the standard rotation of an unnormalised quaternion (w, x, y, z) */
        vf *R = st->R;
        vf qr = st->q[0], qx = st->q[1], qy = st->q[2], qz = st->q[3];
        R[0] = 1.f - 2.f * (qy * qy + qz * qz); R[1] = 2.f * (qx * qy - qr * qz);
        R[2] = 2.f * (qx * qz + qr * qy); R[3] = 2.f * (qx * qy + qr * qz);
        R[4] = 1.f - 2.f * (qx * qx + qz * qz); R[5] = 2.f * (qy * qz - qr * qx);
        R[6] = 2.f * (qx * qz - qr * qy); R[7] = 2.f * (qy * qz + qr * qx);
        R[8] = 1.f - 2.f * (qx * qx + qy * qy);
        vf M[9];
        for (int r = 0; r < 3; ++r) {
            M[r * 3 + 0] = R[r * 3 + 0] * sv[0];
            M[r * 3 + 1] = R[r * 3 + 1] * sv[1];
            M[r * 3 + 2] = R[r * 3 + 2] * sv[2];
        }
        int k = 0;
        for (int a = 0; a < 3; ++a)
            for (int b = a; b < 3; ++b, ++k)
                S[k] = M[a * 3 + 0] * M[b * 3 + 0] + M[a * 3 + 1] * M[b * 3 + 1] + M[a * 3 + 2] * M[b * 3 + 2];
    }
#endif

    vf tz = st->tz;
    float limx = FRUSTUM_CLAMP * tanfovx, limy = FRUSTUM_CLAMP * tanfovy;
    vf txtz = st->vx / tz, tytz = st->vy / tz;
    st->xin = txtz >= -limx && txtz <= limx;
    st->yin = tytz >= -limy && tytz <= limy;
    st->tx = vmin2((vf)(limx), vmax2((vf)(-limx), txtz)) * tz;
    st->ty = vmin2((vf)(limy), vmax2((vf)(-limy), tytz)) * tz;
    vf j00 = fx / tz, j02 = -(fx * st->tx) / (tz * tz);
    vf j11 = fy / tz, j12 = -(fy * st->ty) / (tz * tz);
    vf *T = st->T;
    for (int c = 0; c < 3; ++c) {
        T[c] = j00 * V[4 * c + 0] + j02 * V[4 * c + 2];
        T[3 + c] = j11 * V[4 * c + 1] + j12 * V[4 * c + 2];
    }
    vf u[3], w[3];
    for (int r = 0; r < 3; ++r) {
        u[r] = SYM(S, r, 0) * T[0] + SYM(S, r, 1) * T[1] + SYM(S, r, 2) * T[2];
        w[r] = SYM(S, r, 0) * T[3] + SYM(S, r, 1) * T[4] + SYM(S, r, 2) * T[5];
    }
    st->a = T[0] * u[0] + T[1] * u[1] + T[2] * u[2] + LOWPASS;
    st->b = T[0] * w[0] + T[1] * w[1] + T[2] * w[2];
    st->c = T[3] * w[0] + T[4] * w[1] + T[5] * w[2] + LOWPASS;
}

#if SH_DEGREE >= 0
/* sh[k][c]: SH coefficient k, channel c of Gaussians i0 ... */
INLINE void load_sh(vf sh[SH_COEFFS][3], __global const float *shs, int i0, int n)
{
    for (int k = 0; k < SH_COEFFS; ++k)
        for (int c = 0; c < 3; ++c) sh[k][c] = gather(shs, SH_STRIDE * 3, 3 * k + c, i0, n);
}

/* Colour from SH on the viewing direction dir = (p - cam) / |p - cam|, clamped at 0;
 * clamped[c] set where channel c was < 0; dir and *dist = |p - cam| for the backward. */
INLINE void sh_color_lanes(const proj_lanes *st, vf sh[SH_COEFFS][3], float camx, float camy,
                           float camz, vf rgb[3], vi clamped[3], vf dir[3], vf *dist)
{
    vf dx = st->px - camx, dy = st->py - camy, dz = st->pz - camz;
    vf nrm = VSQRT(dx * dx + dy * dy + dz * dz);
    vf x = dx / nrm, y = dy / nrm, z = dz / nrm;
    dir[0] = x; dir[1] = y; dir[2] = z;
    *dist = nrm;
#if SH_DEGREE > 1
    vf xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
#endif
    for (int c = 0; c < 3; ++c) {
        vf res = SH_C0 * sh[0][c];
#if SH_DEGREE > 0
        res += -SH_C1 * y * sh[1][c] + SH_C1 * z * sh[2][c] - SH_C1 * x * sh[3][c];
#endif
#if SH_DEGREE > 1
        res += SH_C2_0 * xy * sh[4][c] + SH_C2_1 * yz * sh[5][c]
             + SH_C2_2 * (2.f * zz - xx - yy) * sh[6][c] + SH_C2_3 * xz * sh[7][c]
             + SH_C2_4 * (xx - yy) * sh[8][c];
#endif
#if SH_DEGREE > 2
        res += SH_C3_0 * y * (3.f * xx - yy) * sh[9][c] + SH_C3_1 * xy * z * sh[10][c]
             + SH_C3_2 * y * (4.f * zz - xx - yy) * sh[11][c]
             + SH_C3_3 * z * (2.f * zz - 3.f * xx - 3.f * yy) * sh[12][c]
             + SH_C3_4 * x * (4.f * zz - xx - yy) * sh[13][c] + SH_C3_5 * z * (xx - yy) * sh[14][c]
             + SH_C3_6 * x * (xx - 3.f * yy) * sh[15][c];
#endif
        res += 0.5f;
        clamped[c] = res < 0.f;
        rgb[c] = vmax2(res, (vf)(0.0f));
    }
}
#endif

#endif
