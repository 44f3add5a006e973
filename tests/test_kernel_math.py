"""The blend's inline vector exp (common.h: exp16) against float64 exp."""

from __future__ import annotations

import numpy as np
import pyopencl as cl

from gavatar_cl.cl import get_runtime, kernels_dir

SRC = """
#include "common.h"
__kernel void run(__global const float *x, __global float *y)
{
    int i = get_global_id(0);
    float16 v = vload16(i, x);
    vstore16(exp16(v), i, y);
}
"""


def test_exp16_accuracy():
    rt = get_runtime()
    prog = cl.Program(rt.context, SRC).build(options=[f"-I{kernels_dir()}", "-cl-std=CL1.2"])
    # the blend's range: power in [-ln 255 - margin, 0], then the rest down to the clamp
    x = np.concatenate([np.linspace(-6.0, 0.0, 1 << 16), np.linspace(-87.0, -6.0, 1 << 14),
                        np.array([0.0, -0.5, -1e-8, -5.541263545158426] * 4)]).astype(np.float32)
    x = x[: len(x) // 16 * 16]
    y = np.empty_like(x)
    mf = cl.mem_flags
    bx = cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
    by = cl.Buffer(rt.context, mf.WRITE_ONLY, y.nbytes)
    prog.run(rt.queue, (len(x) // 16,), None, bx, by)
    cl.enqueue_copy(rt.queue, y, by)
    ref = np.exp(x.astype(np.float64))
    rel = np.abs(y - ref) / ref
    # Cephes' expf is ~1 ulp; with contraction off (common.h) each of its ~16 operations
    # rounds on its own, which the reduction by ln 2 keeps to a couple of u (measured: 1.35u
    # over [-87, 0]); 4u is the bound the blend's error analysis assumes for alpha's exp
    assert rel.max() < 4 * 2.0 ** -24, rel.max()
    assert np.all(y[x == 0.0] == 1.0)
