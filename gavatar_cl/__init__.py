"""gavatar_cl: GaussianAvatar on a portable OpenCL differentiable Gaussian rasterizer.

The rasterizer (``rasterization``, ``rasterize_gaussians``, the drop-in
``gavatar_cl.compat.diff_gaussian_rasterization``) and the sort (``radix_sort``) run on the
OpenCL device (``PYOPENCL_CTX``; PoCL on CPUs) or on the pure-torch reference backend:
``set_backend("opencl" | "torch")``, ``GAVATAR_BACKEND``, or ``backend=`` per call.
"""

from __future__ import annotations

from gavatar_cl.backend import get_backend, set_backend
from gavatar_cl.rendering import rasterization, rasterize_gaussians
from gavatar_cl.settings import RasterSettings

__version__ = "0.1.0"


def radix_sort(keys, values, key_bits: int | None = None, backend: str | None = None):
    """Stable sort of (keys, values) by the low ``key_bits`` bits of the keys.

    keys int64 or int32, values int32, 1D CPU tensors; returns new (keys, values).
    """
    from gavatar_cl.backend import resolve

    if resolve(backend) == "opencl":
        from gavatar_cl.ops.sort import radix_sort as impl
    else:
        from gavatar_cl.reference.sort import radix_sort as impl
    return impl(keys, values, key_bits)


__all__ = ["RasterSettings", "get_backend", "radix_sort", "rasterization",
           "rasterize_gaussians", "set_backend"]
