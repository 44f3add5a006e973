/* project.cl -- stage 1: per-Gaussian projection (EWA splatting), forward. The backward is
 * kernels/project_bwd.cl; both compute the forward with project_math.h, GLANES Gaussians per
 * work-item.
 *
 * project_fwd   global >= ceil(n / GLANES) (1D, any local size); work-item w takes Gaussians
 *   w * GLANES ... w * GLANES + GLANES - 1 (project_math.h: 16 on a CPU device, else 1).
 *   in : means[n,3], scales[n,3] (COV_MODE 0 and 3) or [n,1] (COV_MODE 1), quats[n,4]
 *        (w,x,y,z; COV_MODE 0, not normalised here), cov3d[n,6] (COV_MODE 2: xx xy xz yy yz
 *        zz),
 *        shs[n,SH_STRIDE,3] (SH_DEGREE >= 0) or rgb[n,3] (SH_DEGREE < 0, copied through by
 *        the host), viewm[16], projm[16] (row-vector matrices: p' = [p,1] @ M), campos[3].
 *   out: means2d[n,2] (pixels), conics[n,3] (a,b,c of the inverse 2D covariance), depths[n],
 *        radii[n] (0 = culled), tiles[n] (tiles touched, 0 = culled), rgb[n,3] (SH only).
 *
 * Variants (-D): project_math.h's. Culled Gaussians (behind the near plane, a singular or
 * non-finite 2D covariance, a non-finite position, no tile) get zeros everywhere.
 * What limits it: the 16-lane gathers of the AoS inputs and scatters of the outputs, and the
 * divisions and square roots; no branch is taken per Gaussian.
 */
#include "project_math.h"

__kernel void project_fwd(
    const int n, __global const float *means, __global const float *scales,
    __global const float *quats, __global const float *cov3d, __global const float *shs,
    __global const float *V, __global const float *P, const float camx, const float camy,
    const float camz, const int W, const int H, const float tanfovx, const float tanfovy,
    const float fx, const float fy, const float mod, const int grid_x, const int grid_y,
    __global float *means2d, __global float *conics, __global float *depths,
    __global int *radii, __global int *tiles, __global float *rgb)
{
    const int i0 = get_global_id(0) * GLANES;
    if (i0 >= n) return;
    const vf zero = (vf)(0.f);
    proj_lanes st;
    project_lanes(&st, i0, n, means, scales, quats, cov3d, V, fx, fy, tanfovx, tanfovy, mod);
    vi ok = st.tz > NEAR_Z;                      /* also rejects NaN */
    vf det = st.a * st.c - st.b * st.b;
    ok = ok && det != 0.0f;
    vf det_inv = 1.f / det;
    vf cx = st.c * det_inv, cy = -st.b * det_inv, cz = st.a * det_inv;

    vf hx = st.px * P[0] + st.py * P[4] + st.pz * P[8] + P[12];
    vf hy = st.px * P[1] + st.py * P[5] + st.pz * P[9] + P[13];
    vf hw = st.px * P[3] + st.py * P[7] + st.pz * P[11] + P[15];
    vf pw = 1.f / (hw + W_EPS);
    vf pixx = NDC2PIX(hx * pw, W), pixy = NDC2PIX(hy * pw, H);

    vf mid = 0.5f * (st.a + st.c);
    vf disc = VSQRT(vmax2((vf)(MIN_LAMBDA), mid * mid - det));
    vf radius = VCEIL(SIGMA_EXTENT * VSQRT(vmax2(mid + disc, mid - disc)));
    ok = ok && vfinite(radius) && vfinite(pixx) && vfinite(pixy) && vfinite(cx)
         && vfinite(cy) && vfinite(cz);
    /* culled lanes take a harmless point into the integer conversions below */
    pixx = ok ? pixx : zero;
    pixy = ok ? pixy : zero;
    radius = ok ? vmin2(radius, (vf)(RADIUS_MAX)) : zero;  /* int range; the rect is clamped */
    /* common.h's tile_rect */
    float gx = (float)grid_x, gy = (float)grid_y;
    vi rminx = VTOINT(TILE_MIN(pixx, radius, gx, vclamp));
    vi rminy = VTOINT(TILE_MIN(pixy, radius, gy, vclamp));
    vi rmaxx = VTOINT(TILE_MAX(pixx, radius, gx, vclamp));
    vi rmaxy = VTOINT(TILE_MAX(pixy, radius, gy, vclamp));
    vi area = (rmaxx - rminx) * (rmaxy - rminy);
    ok = ok && area != 0;

#if SH_DEGREE >= 0
    {
        vf sh[SH_COEFFS][3], col[3], dir[3], dist;
        vi clamped[3];
        load_sh(sh, shs, i0, n);
        sh_color_lanes(&st, sh, camx, camy, camz, col, clamped, dir, &dist);
        for (int c = 0; c < 3; ++c) scatter(ok ? col[c] : zero, rgb, 3, c, i0, n);
    }
#endif
    scatter(ok ? pixx : zero, means2d, 2, 0, i0, n);
    scatter(ok ? pixy : zero, means2d, 2, 1, i0, n);
    scatter(ok ? cx : zero, conics, 3, 0, i0, n);
    scatter(ok ? cy : zero, conics, 3, 1, i0, n);
    scatter(ok ? cz : zero, conics, 3, 2, i0, n);
    scatter(ok ? st.tz : zero, depths, 1, 0, i0, n);
    scatter_int(ok ? VTOINT(radius) : (vi)(0), radii, i0, n);
    scatter_int(ok ? area : (vi)(0), tiles, i0, n);
}
