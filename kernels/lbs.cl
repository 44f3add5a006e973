/* lbs.cl -- linear blend skinning, forward and backward.
 *
 * Every point n is moved by the blend of its K joint transforms (sparse top-K weights):
 *     M_n = sum_k w[n,k] T[b, idx[n,k]]            (3x4, the top rows of a 4x4 transform)
 *     y[b,n] = M_n[:, :3] p_n + M_n[:, 3]
 * With ROT, per-point quaternions q_n (w, x, y, z) are carried by the blend of the joint
 * rotation quaternions Q[b,j] (computed from T on the host), each sign-aligned to the first
 * influence, as in the rotation part of dual-quaternion skinning:
 *     s_k = sign(<Q_k, Q_0>),  a = sum_k w_k s_k Q_k,  u = a / |a|,  r[b,n] = u (x) q_n
 * (Hamilton product). u is a unit quaternion, so r has the norm of q_n.
 *
 * Build options (-D): K (influences per point, 1..16), ROT (0/1), and for the backward
 * kernels NEED_DP, NEED_DW, NEED_DQ (gradients to points, weights, point quaternions),
 * NEED_DT (gradients to the joint transforms and joint quaternions), NC (components per
 * joint in the joint-gradient reduction: 12, or 16 with ROT) and ROWS (rows of a
 * lbs_backward_joints work-group).
 *
 * Layouts (all float32, contiguous): pts [N,3], idx int32 [N,K], w [N,K], T [B,J,12]
 * (row-major 3x4), rq [N,4], jq [B,J,4], out [B,N,3], rout [B,N,4].
 *
 * Kernels and launch shapes:
 *   lbs_forward          global (round_up(N, L), B), any local size L (from device limits).
 *   lbs_backward_points  global round_up(N, L), any L: per-point gradients (dp, dw, dq summed
 *                        over the batch inside the work-item, so no reduction is needed) and,
 *                        with ROT and NEED_DT, the gradient to each point's blended quaternion
 *                        dqb [B,N,4] for the joint reduction.
 *   lbs_backward_joints  global (S/ROWS * NC, ROWS * B), local (NC, ROWS): sub-chunk
 *                        s = group * ROWS + row covers points [s*chunk, (s+1)*chunk). The NC
 *                        work-items of a row each own one component of every joint's gradient
 *                        in local memory (acc[row][j][c]) and add the tile's contributions in a
 *                        fixed order: no atomics, no races, bitwise reproducible. Each row
 *                        writes its sums to partial [S, B, J, NC].
 *   lbs_reduce_joints    global B*J*NC: sums partial over S in index order and splits the
 *                        result into dT [B,J,12] and dJQ [B,J,4].
 */
#include "common.h"

#ifndef K
#error "K must be defined"
#endif
#ifndef ROT
#define ROT 0
#endif
#ifndef NEED_DP
#define NEED_DP 0
#endif
#ifndef NEED_DW
#define NEED_DW 0
#endif
#ifndef NEED_DQ
#define NEED_DQ 0
#endif
#ifndef NEED_DT
#define NEED_DT 0
#endif
#ifndef NC
#define NC 12
#endif
#ifndef ROWS
#define ROWS 1
#endif

/* Hamilton product a (x) b, quaternions stored (w, x, y, z) in float4 (.x = w). */
inline float4 qmul(float4 a, float4 b) {
    return (float4)(a.x * b.x - a.y * b.y - a.z * b.z - a.w * b.w,
                    a.x * b.y + a.y * b.x + a.z * b.w - a.w * b.z,
                    a.x * b.z - a.y * b.w + a.z * b.x + a.w * b.y,
                    a.x * b.w + a.y * b.z - a.z * b.y + a.w * b.x);
}

inline float4 qconj(float4 a) { return (float4)(a.x, -a.y, -a.z, -a.w); }

/* Sign of <Q_k, Q_0> with sign(0) = +1, so the blend never flips on a tie. */
inline float align_sign(float4 qk, float4 q0) { return dot(qk, q0) < 0.0f ? -1.0f : 1.0f; }

__kernel void lbs_forward(__global const float* restrict pts,
                          __global const int* restrict idx,
                          __global const float* restrict w,
                          __global const float* restrict T,
                          __global const float* restrict rq,
                          __global const float* restrict jq,
                          __global float* restrict out,
                          __global float* restrict rout,
                          const int N, const int J) {
    const int n = get_global_id(0);
    const int b = get_global_id(1);
    if (n >= N) return;
    const __global float* Tb = T + (size_t)b * J * 12;
    float4 r0 = (float4)(0.0f), r1 = (float4)(0.0f), r2 = (float4)(0.0f);
#if ROT
    const __global float* Qb = jq + (size_t)b * J * 4;
    float4 a = (float4)(0.0f), q0 = (float4)(0.0f);
#endif
    for (int k = 0; k < K; ++k) {
        const int j = idx[(size_t)n * K + k];
        const float wk = w[(size_t)n * K + k];
        const __global float* t = Tb + (size_t)j * 12;
        r0 += wk * vload4(0, t);
        r1 += wk * vload4(1, t);
        r2 += wk * vload4(2, t);
#if ROT
        const float4 qk = vload4(j, Qb);
        if (k == 0) q0 = qk;
        a += (wk * align_sign(qk, q0)) * qk;
#endif
    }
    const float4 p = (float4)(vload3(n, pts), 1.0f);
    vstore3((float3)(dot(r0, p), dot(r1, p), dot(r2, p)), (size_t)b * N + n, out);
#if ROT
    const float4 u = a * rsqrt(fmax(dot(a, a), 1e-30f));
    vstore4(qmul(u, vload4(n, rq)), (size_t)b * N + n, rout);
#endif
}

__kernel void lbs_backward_points(__global const float* restrict pts,
                                  __global const int* restrict idx,
                                  __global const float* restrict w,
                                  __global const float* restrict T,
                                  __global const float* restrict rq,
                                  __global const float* restrict jq,
                                  __global const float* restrict gout,
                                  __global const float* restrict grout,
                                  __global float* restrict dpts,
                                  __global float* restrict dw,
                                  __global float* restrict drq,
                                  __global float* restrict dqb,
                                  const int N, const int J, const int B) {
    const int n = get_global_id(0);
    if (n >= N) return;
    int jj[K];
    float ww[K];
    for (int k = 0; k < K; ++k) {
        jj[k] = idx[(size_t)n * K + k];
        ww[k] = w[(size_t)n * K + k];
    }
    const float4 p = (float4)(vload3(n, pts), 1.0f);
    float3 dp = (float3)(0.0f);
    float dwk[K];
    for (int k = 0; k < K; ++k) dwk[k] = 0.0f;
#if ROT
    const float4 qn = vload4(n, rq);
    float4 dq = (float4)(0.0f);
#endif
    for (int b = 0; b < B; ++b) {
        const float3 g = vload3((size_t)b * N + n, gout);
        const __global float* Tb = T + (size_t)b * J * 12;
        for (int k = 0; k < K; ++k) {
            const __global float* t = Tb + (size_t)jj[k] * 12;
            const float4 r0 = vload4(0, t), r1 = vload4(1, t), r2 = vload4(2, t);
#if NEED_DP
            /* d/dp of w_k (R_k p + t_k) . g = w_k R_k^T g */
            dp += ww[k] * (g.x * r0.xyz + g.y * r1.xyz + g.z * r2.xyz);
#endif
#if NEED_DW
            dwk[k] += g.x * dot(r0, p) + g.y * dot(r1, p) + g.z * dot(r2, p);
#endif
        }
#if ROT
        const __global float* Qb = jq + (size_t)b * J * 4;
        float4 a = (float4)(0.0f), q0 = (float4)(0.0f);
        float sk[K];
        for (int k = 0; k < K; ++k) {
            const float4 qk = vload4(jj[k], Qb);
            if (k == 0) q0 = qk;
            sk[k] = align_sign(qk, q0);
            a += (ww[k] * sk[k]) * qk;
        }
        const float inv = rsqrt(fmax(dot(a, a), 1e-30f));
        const float4 u = a * inv;
        const float4 go = vload4((size_t)b * N + n, grout);
#if NEED_DQ
        /* r = u (x) q: dL/dq = conj(u) (x) g */
        dq += qmul(qconj(u), go);
#endif
        /* dL/du = g (x) conj(q); through u = a/|a|: dL/da = (du - u <u, du>) / |a| */
        const float4 du = qmul(go, qconj(qn));
        const float4 da = (du - u * dot(u, du)) * inv;
#if NEED_DW
        for (int k = 0; k < K; ++k) dwk[k] += sk[k] * dot(vload4(jj[k], Qb), da);
#endif
#if NEED_DT
        vstore4(da, (size_t)b * N + n, dqb);
#endif
#endif
    }
#if NEED_DP
    vstore3(dp, n, dpts);
#endif
#if NEED_DW
    for (int k = 0; k < K; ++k) dw[(size_t)n * K + k] = dwk[k];
#endif
#if ROT && NEED_DQ
    vstore4(dq, n, drq);
#endif
}

/* Per staged point: the LS_* layout of gavatar_cl/constants.py (LBS_STAGED): g, p, dqb. */

__kernel __attribute__((reqd_work_group_size(NC, ROWS, 1)))
void lbs_backward_joints(__global const float* restrict pts,
                         __global const int* restrict idx,
                         __global const float* restrict w,
                         __global const float* restrict jq,
                         __global const float* restrict gout,
                         __global const float* restrict dqb,
                         __global float* restrict partial,
                         const int N, const int J, const int B, const int chunk,
                         __local float* acc) {
    __local float sf[ROWS][NC][LS_WIDTH];
    __local float sw[ROWS][NC][K];
#if ROT
    __local float ss[ROWS][NC][K];
#endif
    __local int sj[ROWS][NC][K];
    const int c = get_local_id(0);
    const int r = get_local_id(1);
    const int b = get_group_id(1);
    const int sub = get_group_id(0) * ROWS + r;
    __local float* my = acc + (size_t)r * J * NC;
    for (int j = 0; j < J; ++j) my[j * NC + c] = 0.0f;
    /* Component c of joint j's gradient: c < 12 is entry (c/4, c%4) of dL/dT_j, the sum of
     * w g_row p~_col (p~ = (p, 1)); c >= 12 is component c-12 of dL/dQ_j, the sum of
     * w s dqb. */
    const int row = c >> 2, col = c & 3;

    const int start = sub * chunk;
    /* Every row runs the same number of tiles (chunk is a multiple of NC), so every
     * work-item of the group reaches the same barriers. */
    for (int t0 = 0; t0 < chunk; t0 += NC) {
        const int n = start + t0 + c;
        barrier(CLK_LOCAL_MEM_FENCE);
        if (n < N) {
            const float3 g = vload3((size_t)b * N + n, gout);
            const float3 p = vload3(n, pts);
            sf[r][c][LS_G_X] = g.x; sf[r][c][LS_G_Y] = g.y; sf[r][c][LS_G_Z] = g.z;
            sf[r][c][LS_P_X] = p.x; sf[r][c][LS_P_Y] = p.y; sf[r][c][LS_P_Z] = p.z;
#if ROT
            const float4 da = vload4((size_t)b * N + n, dqb);
            sf[r][c][LS_DQB_W] = da.x; sf[r][c][LS_DQB_X] = da.y;
            sf[r][c][LS_DQB_Y] = da.z; sf[r][c][LS_DQB_Z] = da.w;
            const __global float* Qb = jq + (size_t)b * J * 4;
            float4 q0 = (float4)(0.0f);
#endif
            for (int k = 0; k < K; ++k) {
                const int j = idx[(size_t)n * K + k];
                sj[r][c][k] = j;
                sw[r][c][k] = w[(size_t)n * K + k];
#if ROT
                const float4 qk = vload4(j, Qb);
                if (k == 0) q0 = qk;
                ss[r][c][k] = align_sign(qk, q0);
#endif
            }
        } else {
            /* Past the end: zero weights on joint 0 add exact zeros. */
            for (int k = 0; k < K; ++k) {
                sj[r][c][k] = 0; sw[r][c][k] = 0.0f;
#if ROT
                ss[r][c][k] = 1.0f;
#endif
            }
            for (int i = 0; i < LS_WIDTH; ++i) sf[r][c][i] = 0.0f;
        }
        barrier(CLK_LOCAL_MEM_FENCE);
        for (int e = 0; e < NC; ++e) {
#if ROT
            if (c >= 12) {
                const float f = sf[r][e][LS_DQB + (c - 12)];
                for (int k = 0; k < K; ++k)
                    my[sj[r][e][k] * NC + c] += (sw[r][e][k] * ss[r][e][k]) * f;
                continue;
            }
#endif
            const float f = sf[r][e][LS_G + row] * (col == 3 ? 1.0f : sf[r][e][LS_P + col]);
            for (int k = 0; k < K; ++k) my[sj[r][e][k] * NC + c] += sw[r][e][k] * f;
        }
    }
    __global float* dst = partial + ((size_t)sub * B + b) * J * NC;
    for (int j = 0; j < J; ++j) dst[j * NC + c] = my[j * NC + c];
}

__kernel void lbs_reduce_joints(__global const float* restrict partial,
                                __global float* restrict dT,
                                __global float* restrict dJQ,
                                const int S, const int BJ) {
    const int i = get_global_id(0);
    if (i >= BJ * NC) return;
    float s = 0.0f;
    for (int q = 0; q < S; ++q) s += partial[(size_t)q * BJ * NC + i];
    const int bj = i / NC, c = i - bj * NC;
    if (c < 12) dT[(size_t)bj * 12 + c] = s;
    else dJQ[(size_t)bj * 4 + (c - 12)] = s;
}
