/* project_bwd.cl -- stage 1 backward: project.cl's forward recomputed and chained back, GLANES
 * Gaussians per work-item.
 *
 * project_bwd   global >= ceil(n / GLANES) (1D, any local size); work-item w takes Gaussians
 *   w * GLANES ... w * GLANES + GLANES - 1 as the lanes of one vector (GLANES 16 on a CPU device,
 *   1 -- plain floats -- elsewhere). A lane past n computes on a copy of Gaussian n - 1 and
 *   stores nothing.
 *   in : means[n,3], scales[n,3] (COV_MODE 0 and 3) or [n,1] (COV_MODE 1), quats[n,4]
 *        (w,x,y,z; COV_MODE 0), cov3d[n,6] (COV_MODE 2), shs[n,SH_STRIDE,3] (SH_DEGREE >= 0),
 *        viewm[16], projm[16], campos, the image and camera constants (as project_fwd),
 *        radii[n] (0 = culled), dL/dmeans2d[n,2], dL/dconics[n,3], dL/drgb[n,3] (SH only)
 *   out: dL/dmeans[n,3] (GRAD_MEANS), dL/dscales, dL/dquats or dL/dcov3d (GRAD_COV),
 *        dL/dshs[n,SH_STRIDE,3] (GRAD_SH; the first (SH_DEGREE + 1)^2 entries). Culled
 *        Gaussians get zeros. True partial derivatives throughout (the conic's b enters the
 *        exponent once, as -b dx dy).
 *
 * Variants (-D): project_math.h's (why lanes, and why every GLANES gives the same bits),
 * GRAD_MEANS, GRAD_COV, GRAD_SH.
 * What limits it: the 16-lane gathers of the AoS inputs (SH-3: 48 per Gaussian) and scatters
 * of the gradients, and the divisions; no branch is taken per Gaussian.
 */
#include "project_math.h"

__kernel void project_bwd(
    const int n, __global const float *means, __global const float *scales,
    __global const float *quats, __global const float *cov3d, __global const float *shs,
    __global const float *V, __global const float *P, const float camx, const float camy,
    const float camz, const int W, const int H, const float tanfovx, const float tanfovy,
    const float fx, const float fy, const float mod, __global const int *radii,
    __global const float *dmean2d, __global const float *dconic, __global const float *drgb,
    __global float *dmeans, __global float *dscales, __global float *dquats,
    __global float *dcov3d, __global float *dshs)
{
    const int i0 = get_global_id(0) * GLANES;
    if (i0 >= n) return;
    const vi live = gather_int(radii, i0, n) != 0;
    const vf zero = (vf)(0.f);

    proj_lanes st;
    project_lanes(&st, i0, n, means, scales, quats, cov3d, V, fx, fy, tanfovx, tanfovy, mod);
    vf px = st.px, py = st.py, pz = st.pz, tz = st.tz, tx = st.tx, ty = st.ty;
    vf ca = st.a, cb = st.b, cc = st.c;
    vi xin = st.xin, yin = st.yin;
    vf *S = st.S, *sv = st.sv, *T = st.T;
#if COV_MODE == 0
    vf *R = st.R;
    vf qr = st.q[0], qx = st.q[1], qy = st.q[2], qz = st.q[3];
#endif
    vf det = ca * cc - cb * cb;
    vf det_inv = 1.f / det;
    vf A = cc * det_inv, B = -cb * det_inv, C = ca * det_inv;

    /* -- the chain -- */
    /* conic = inverse(cov2d): dL/dcov = -inv G inv, G the symmetric gradient whose
     * off-diagonal entries carry half of dL/dB each (B sits at both places). */
    vf gA = gather(dconic, 3, 0, i0, n), gB = 0.5f * gather(dconic, 3, 1, i0, n),
       gC = gather(dconic, 3, 2, i0, n);
    vf m00 = A * gA + B * gB, m01 = A * gB + B * gC;
    vf m10 = B * gA + C * gB, m11 = B * gB + C * gC;
    vf ga = -(m00 * A + m01 * B);
    vf gb = -(m00 * B + m01 * C);                 /* half the true dL/db: per matrix entry */
    vf gc = -(m10 * B + m11 * C);

    /* cov2d = T Sigma T^T: dL/dSigma = T^T Gc T, dL/dT = 2 Gc T Sigma (Gc = [[ga gb][gb gc]]) */
    vf g0[3], g1[3];                              /* rows of Gc T */
    for (int c = 0; c < 3; ++c) {
        g0[c] = ga * T[c] + gb * T[3 + c];
        g1[c] = gb * T[c] + gc * T[3 + c];
    }
    vf dT[6];
    for (int c = 0; c < 3; ++c) {
        dT[c] = 2.f * (g0[0] * SYM(S, 0, c) + g0[1] * SYM(S, 1, c) + g0[2] * SYM(S, 2, c));
        dT[3 + c] = 2.f * (g1[0] * SYM(S, 0, c) + g1[1] * SYM(S, 1, c) + g1[2] * SYM(S, 2, c));
    }
    vf tz2 = 1.f / (tz * tz), tz3 = tz2 / tz;
    vf dj00 = zero, dj02 = zero, dj11 = zero, dj12 = zero;
    for (int c = 0; c < 3; ++c) {
        dj00 += dT[c] * V[4 * c + 0];
        dj02 += dT[c] * V[4 * c + 2];
        dj11 += dT[3 + c] * V[4 * c + 1];
        dj12 += dT[3 + c] * V[4 * c + 2];
    }
    /* The clamped coordinate passes no gradient (graphdeco's rule). */
    vf dtx = xin ? -fx * tz2 * dj02 : zero;
    vf dty = yin ? -fy * tz2 * dj12 : zero;
    vf dtz = -fx * tz2 * dj00 - fy * tz2 * dj11 + 2.f * fx * tx * tz3 * dj02
           + 2.f * fy * ty * tz3 * dj12;
    /* p_view = Rcam p + t, Rcam[r][k] = V[4k + r] */
    vf dpx = zero, dpy = zero, dpz = zero;
    dpx += V[0] * dtx + V[1] * dty + V[2] * dtz;
    dpy += V[4] * dtx + V[5] * dty + V[6] * dtz;
    dpz += V[8] * dtx + V[9] * dty + V[10] * dtz;

    /* means2d = ndc2pix(ph.xy / (ph.w + eps)) */
    vf hx = px * P[0] + py * P[4] + pz * P[8] + P[12];
    vf hy = px * P[1] + py * P[5] + pz * P[9] + P[13];
    vf hw = px * P[3] + py * P[7] + pz * P[11] + P[15];
    vf pw = 1.f / (hw + W_EPS);
    vf gx = gather(dmean2d, 2, 0, i0, n) * 0.5f * (float)W,
       gy = gather(dmean2d, 2, 1, i0, n) * 0.5f * (float)H;
    vf ghx = gx * pw, ghy = gy * pw;
    vf ghw = -(gx * hx + gy * hy) * pw * pw;
    dpx += P[0] * ghx + P[1] * ghy + P[3] * ghw;
    dpy += P[4] * ghx + P[5] * ghy + P[7] * ghw;
    dpz += P[8] * ghx + P[9] * ghy + P[11] * ghw;

#if SH_DEGREE >= 0
    {
        vf sh[SH_COEFFS][3], col[3], dir[3], len;
        vi clamped[3];
        load_sh(sh, shs, i0, n);
        sh_color_lanes(&st, sh, camx, camy, camz, col, clamped, dir, &len);
        vf g[3];
        for (int c = 0; c < 3; ++c) g[c] = clamped[c] ? zero : gather(drgb, 3, c, i0, n);
        vf x = dir[0], y = dir[1], z = dir[2];
        vf ddx[3], ddy[3], ddz[3];
        vf b[SH_COEFFS];
        b[0] = (vf)(SH_C0);
#if SH_DEGREE > 1
        vf xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
#endif
#if SH_DEGREE > 0
        b[1] = -SH_C1 * y; b[2] = SH_C1 * z; b[3] = -SH_C1 * x;
#endif
#if SH_DEGREE > 1
        b[4] = SH_C2_0 * xy; b[5] = SH_C2_1 * yz; b[6] = SH_C2_2 * (2.f * zz - xx - yy);
        b[7] = SH_C2_3 * xz; b[8] = SH_C2_4 * (xx - yy);
#endif
#if SH_DEGREE > 2
        b[9] = SH_C3_0 * y * (3.f * xx - yy); b[10] = SH_C3_1 * xy * z;
        b[11] = SH_C3_2 * y * (4.f * zz - xx - yy); b[12] = SH_C3_3 * z * (2.f * zz - 3.f * xx - 3.f * yy);
        b[13] = SH_C3_4 * x * (4.f * zz - xx - yy); b[14] = SH_C3_5 * z * (xx - yy);
        b[15] = SH_C3_6 * x * (xx - 3.f * yy);
#endif
        for (int c = 0; c < 3; ++c) {
            ddx[c] = zero; ddy[c] = zero; ddz[c] = zero;
#if SH_DEGREE > 0
            ddx[c] += -SH_C1 * sh[3][c];
            ddy[c] += -SH_C1 * sh[1][c];
            ddz[c] += SH_C1 * sh[2][c];
#endif
#if SH_DEGREE > 1
            vf s4 = sh[4][c], s5 = sh[5][c], s6 = sh[6][c], s7 = sh[7][c], s8 = sh[8][c];
            ddx[c] += SH_C2_0 * y * s4 - SH_C2_2 * 2.f * x * s6 + SH_C2_3 * z * s7 + SH_C2_4 * 2.f * x * s8;
            ddy[c] += SH_C2_0 * x * s4 + SH_C2_1 * z * s5 - SH_C2_2 * 2.f * y * s6 - SH_C2_4 * 2.f * y * s8;
            ddz[c] += SH_C2_1 * y * s5 + SH_C2_2 * 4.f * z * s6 + SH_C2_3 * x * s7;
#endif
#if SH_DEGREE > 2
            vf s9 = sh[9][c], s10 = sh[10][c], s11 = sh[11][c], s12 = sh[12][c],
               s13 = sh[13][c], s14 = sh[14][c], s15 = sh[15][c];
            ddx[c] += SH_C3_0 * 6.f * xy * s9 + SH_C3_1 * yz * s10 - SH_C3_2 * 2.f * xy * s11
                    - SH_C3_3 * 6.f * xz * s12 + SH_C3_4 * (4.f * zz - 3.f * xx - yy) * s13
                    + SH_C3_5 * 2.f * xz * s14 + SH_C3_6 * 3.f * (xx - yy) * s15;
            ddy[c] += SH_C3_0 * 3.f * (xx - yy) * s9 + SH_C3_1 * xz * s10
                    + SH_C3_2 * (4.f * zz - xx - 3.f * yy) * s11 - SH_C3_3 * 6.f * yz * s12
                    - SH_C3_4 * 2.f * xy * s13 - SH_C3_5 * 2.f * yz * s14 - SH_C3_6 * 6.f * xy * s15;
            ddz[c] += SH_C3_1 * xy * s10 + SH_C3_2 * 8.f * yz * s11
                    + SH_C3_3 * (6.f * zz - 3.f * xx - 3.f * yy) * s12 + SH_C3_4 * 8.f * xz * s13
                    + SH_C3_5 * (xx - yy) * s14;
#endif
        }
#if GRAD_SH
        for (int k = 0; k < SH_COEFFS; ++k)
            for (int c = 0; c < 3; ++c)
                scatter(live ? b[k] * g[c] : zero, dshs, SH_STRIDE * 3, 3 * k + c, i0, n);
#endif
        /* direction = normalize(p - cam): dL/dv = (dL/dd - d (d . dL/dd)) / |v| */
        vf gd0 = ddx[0] * g[0] + ddx[1] * g[1] + ddx[2] * g[2];
        vf gd1 = ddy[0] * g[0] + ddy[1] * g[1] + ddy[2] * g[2];
        vf gd2 = ddz[0] * g[0] + ddz[1] * g[1] + ddz[2] * g[2];
        vf dd = x * gd0 + y * gd1 + z * gd2;
        dpx += (gd0 - x * dd) / len;
        dpy += (gd1 - y * dd) / len;
        dpz += (gd2 - z * dd) / len;
    }
#endif
#if GRAD_MEANS
    scatter(live ? dpx : zero, dmeans, 3, 0, i0, n);
    scatter(live ? dpy : zero, dmeans, 3, 1, i0, n);
    scatter(live ? dpz : zero, dmeans, 3, 2, i0, n);
#endif

#if GRAD_COV
    vf dS[6];                    /* dL/dSigma entries per matrix element (symmetric) */
    {
        int k = 0;
        for (int a = 0; a < 3; ++a)
            for (int c = a; c < 3; ++c, ++k)
                dS[k] = ga * T[a] * T[c] + gb * (T[a] * T[3 + c] + T[3 + a] * T[c])
                      + gc * T[3 + a] * T[3 + c];
    }
#if COV_MODE == 2
    /* off-diagonal entries are stored once and used twice */
    for (int k = 0; k < 6; ++k)
        scatter(live ? ((k == 1 || k == 2 || k == 4) ? 2.f * dS[k] : dS[k]) : zero, dcov3d, 6,
                k, i0, n);
#elif COV_MODE == 1
    scatter(live ? 2.f * sv[0] * mod * (dS[0] + dS[3] + dS[5]) : zero, dscales, 1, 0, i0, n);
#elif COV_MODE == 3
    /* COV_MODE 0's arithmetic with R = I (its other terms are exact zeros) */
    scatter(live ? 2.f * (dS[0] * sv[0]) * mod : zero, dscales, 3, 0, i0, n);
    scatter(live ? 2.f * (dS[3] * sv[1]) * mod : zero, dscales, 3, 1, i0, n);
    scatter(live ? 2.f * (dS[5] * sv[2]) * mod : zero, dscales, 3, 2, i0, n);
#else
    {
        vf M[9], dM[9], dR[9];
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c) M[r * 3 + c] = R[r * 3 + c] * sv[c];
        /* Sigma = M M^T: dL/dM = 2 dL/dSigma M */
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c)
                dM[r * 3 + c] = 2.f * (SYM(dS, r, 0) * M[0 * 3 + c] + SYM(dS, r, 1) * M[1 * 3 + c]
                                     + SYM(dS, r, 2) * M[2 * 3 + c]);
        vf dsc[3] = {zero, zero, zero};
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c) dsc[c] += dM[r * 3 + c] * R[r * 3 + c];
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c) dR[r * 3 + c] = dM[r * 3 + c] * sv[c];
        for (int c = 0; c < 3; ++c) scatter(live ? dsc[c] * mod : zero, dscales, 3, c, i0, n);
        vf dq[4];
        dq[0] = 2.f * (-qz * dR[1] + qy * dR[2] + qz * dR[3] - qx * dR[5] - qy * dR[6] + qx * dR[7]);
        dq[1] = 2.f * (qy * dR[1] + qz * dR[2] + qy * dR[3] - 2.f * qx * dR[4] - qr * dR[5]
                       + qz * dR[6] + qr * dR[7] - 2.f * qx * dR[8]);
        dq[2] = 2.f * (-2.f * qy * dR[0] + qx * dR[1] + qr * dR[2] + qx * dR[3] + qz * dR[5]
                       - qr * dR[6] + qz * dR[7] - 2.f * qy * dR[8]);
        dq[3] = 2.f * (-2.f * qz * dR[0] - qr * dR[1] + qx * dR[2] + qr * dR[3] - 2.f * qz * dR[4]
                       + qy * dR[5] + qx * dR[6] + qy * dR[7]);
        for (int c = 0; c < 4; ++c) scatter(live ? dq[c] : zero, dquats, 4, c, i0, n);
    }
#endif
#endif
}
