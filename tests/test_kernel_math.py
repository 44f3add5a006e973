"""The kernels' shared math and constants: the blend's inline vector exp (common.h: exp16)
against float64 exp; the constants every build receives against gavatar_cl/constants.py."""

from __future__ import annotations

import numpy as np
import pyopencl as cl

from gavatar_cl import constants
from gavatar_cl.cl import get_runtime
from gavatar_cl.cl.program import build_source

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
    prog = build_source(rt.context, SRC)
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


def test_kernel_constants_match_python():
    """Every constant and layout slot, as a kernel built like the stages sees it, equals
    constants.py's value: floats bit for bit as numpy.float32 of the Python value, ints
    exactly. (The kernels read only these defines: common.h refuses a build without them.)"""
    values = constants.kernel_constants()
    floats = [k for k, v in values.items() if isinstance(v, float)]
    ints = [k for k, v in values.items() if not isinstance(v, float)]
    src = ('#include "common.h"\n__kernel void run(__global float *f, __global int *i)\n{\n'
           + "".join(f"    f[{j}] = {k};\n" for j, k in enumerate(floats))
           + "".join(f"    i[{j}] = {k};\n" for j, k in enumerate(ints)) + "}\n")
    rt = get_runtime()
    prog = build_source(rt.context, src)
    f = np.empty(len(floats), np.float32)
    i = np.empty(len(ints), np.int32)
    mf = cl.mem_flags
    bf = cl.Buffer(rt.context, mf.WRITE_ONLY, f.nbytes)
    bi = cl.Buffer(rt.context, mf.WRITE_ONLY, i.nbytes)
    prog.run(rt.queue, (1,), None, bf, bi)
    cl.enqueue_copy(rt.queue, f, bf)
    cl.enqueue_copy(rt.queue, i, bi)
    want_f = np.array([values[k] for k in floats], np.float32)
    bad = [k for k, got, want in zip(floats, f.view(np.int32), want_f.view(np.int32), strict=True)
           if got != want]
    assert not bad, bad
    assert i.tolist() == [values[k] for k in ints]
    # the layouts tile their records: every slot named once, none left over
    for layout in constants.LAYOUTS:
        slots = sorted(s for name, _ in layout.fields
                       for s in range(layout.slice(name).start, layout.slice(name).stop))
        assert slots == list(range(layout.width)), layout.prefix
    assert constants.SPLAT_RECORD.width == 16  # one 64-byte cache line (pack_splats: float16)
