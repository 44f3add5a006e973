/* peak.cl -- the device's own peak, for bench/peak.py's roofline: FMA throughput and memory
 * bandwidth. Not part of the rasterizer.
 *
 * fma_peak      1D, global (G,), local (L,) with L from the device's limits (bench/peak.py).
 *   in : iters, s (a multiplier just below 1, so every chain converges and stays finite)
 *   out: out[G], one float per work-item (its chains summed: keeps the work alive)
 *   Each work-item runs CHAINS independent chains a = mad(a, b, c) of type VTYPE (float,
 *   float4, float8 or float16; -DVEC=1/4/8/16) for `iters` iterations: 2 * VEC * CHAINS *
 *   iters flops per work-item. Independent chains hide the FMA latency; the vector types
 *   give runtimes that do not vectorise across work-items the SIMD width explicitly.
 * copy_f4       1D, global (G,), any local size: dst[i] = src[i] over n4 float4s, each
 *   work-item strides by G (neighbouring items touch neighbouring float4s). 32 bytes moved
 *   per float4 (16 read, 16 written).
 * read_sum_f4   1D, global (G,), any local size: out[gid] = sum of src[i] (all four lanes)
 *   over i = gid, gid + G, ... < n4: 16 bytes read per float4, one float written per item.
 *
 * Defines: VEC (vector width of fma_peak, default 4), CHAINS (independent chains, default 8).
 * OpenCL C 1.2, no extensions. a * b + c with FP_CONTRACT ON (below) compiles to one FMA
 * where the device has one; mad() is avoided since some CPU runtimes call it out of line.
 */
#pragma OPENCL FP_CONTRACT ON

#ifndef VEC
#define VEC 4
#endif
#ifndef CHAINS
#define CHAINS 8
#endif

#if VEC == 1
#define VTYPE float
#define VSUM(v) (v)
#elif VEC == 4
#define VTYPE float4
#define VSUM(v) ((v).s0 + (v).s1 + (v).s2 + (v).s3)
#elif VEC == 8
#define VTYPE float8
#define VSUM(v) ((v).s0 + (v).s1 + (v).s2 + (v).s3 + (v).s4 + (v).s5 + (v).s6 + (v).s7)
#elif VEC == 16
#define VTYPE float16
#define VSUM(v) ((v).s0 + (v).s1 + (v).s2 + (v).s3 + (v).s4 + (v).s5 + (v).s6 + (v).s7 + \
                 (v).s8 + (v).s9 + (v).sa + (v).sb + (v).sc + (v).sd + (v).se + (v).sf)
#else
#error "VEC must be 1, 4, 8 or 16"
#endif

__kernel void fma_peak(const int iters, const float s, __global float *out)
{
    const int gid = get_global_id(0);
    const VTYPE b = (VTYPE)(s);
    const VTYPE c = (VTYPE)(1.0f - s);
    VTYPE a[CHAINS];
    for (int k = 0; k < CHAINS; ++k)
        a[k] = (VTYPE)((float)(gid & 1023) * 1e-3f + (float)k * 1e-2f);
    for (int i = 0; i < iters; ++i) {
#pragma unroll
        for (int k = 0; k < CHAINS; ++k)
            a[k] = a[k] * b + c;
    }
    float acc = 0.0f;
    for (int k = 0; k < CHAINS; ++k)
        acc += VSUM(a[k]);
    out[gid] = acc;
}

__kernel void copy_f4(const uint n4, __global const float4 *src, __global float4 *dst)
{
    const uint g = get_global_size(0);
    for (uint i = get_global_id(0); i < n4; i += g)
        dst[i] = src[i];
}

/* As copy_f4 and read_sum_f4, but each work-item walks one contiguous chunk of
 * ceil(n4 / G) float4s (the order a CPU thread streams fastest). */
__kernel void copy_chunk_f4(const uint n4, __global const float4 *src, __global float4 *dst)
{
    const uint chunk = (n4 + get_global_size(0) - 1) / get_global_size(0);
    const uint begin = get_global_id(0) * chunk;
    const uint end = min(begin + chunk, n4);
    for (uint i = begin; i < end; ++i)
        dst[i] = src[i];
}

__kernel void read_sum_chunk_f4(const uint n4, __global const float4 *src, __global float *out)
{
    const uint chunk = (n4 + get_global_size(0) - 1) / get_global_size(0);
    const uint begin = get_global_id(0) * chunk;
    const uint end = min(begin + chunk, n4);
    float4 acc0 = (float4)(0.0f), acc1 = (float4)(0.0f);
    uint i = begin;
    for (; i + 1 < end; i += 2) {
        acc0 += src[i];
        acc1 += src[i + 1];
    }
    if (i < end) acc0 += src[i];
    acc0 += acc1;
    out[get_global_id(0)] = acc0.s0 + acc0.s1 + acc0.s2 + acc0.s3;
}

__kernel void read_sum_f4(const uint n4, __global const float4 *src, __global float *out)
{
    const uint g = get_global_size(0);
    float4 acc = (float4)(0.0f);
    for (uint i = get_global_id(0); i < n4; i += g)
        acc += src[i];
    out[get_global_id(0)] = acc.s0 + acc.s1 + acc.s2 + acc.s3;
}
