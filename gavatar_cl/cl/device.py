"""Device and context choice, one queue per context.

Convention of the ecosystem: ``PYOPENCL_CTX`` picks the device when it is set (as
``pyopencl.create_some_context`` reads it); otherwise the first GPU of any platform, else the
first CPU device (PoCL), else whatever device exists.
"""

from __future__ import annotations

import os
import threading

import numpy as np
import pyopencl as cl
import pyopencl.tools

from gavatar_cl.cl import program as _program

INSTALL_HINT = (
    "No OpenCL platform was found. Install PoCL, the portable CPU implementation, with "
    "`pip install pocl-binary-distribution` (no root needed; pyopencl finds it by itself) or "
    "`apt-get install pocl-opencl-icd`, or install your GPU vendor's OpenCL driver. "
    "Without OpenCL, use the pure-torch backend: gavatar_cl.set_backend('torch') or "
    "GAVATAR_BACKEND=torch."
)


def _pick_device() -> cl.Device:
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:  # PLATFORM_NOT_FOUND_KHR when no ICD is installed
        raise RuntimeError(INSTALL_HINT) from exc
    devices = [d for p in platforms for d in p.get_devices()]
    if not devices:
        raise RuntimeError(INSTALL_HINT)
    for kind in (cl.device_type.GPU, cl.device_type.CPU):
        for d in devices:
            if d.type & kind:
                return d
    return devices[0]


class Runtime:
    """One OpenCL context, its queue, a buffer pool and the program cache.

    ``zero_copy`` is true where the device shares host memory (CPU devices, integrated GPUs):
    torch CPU tensors are then wrapped as buffers without copying.
    """

    def __init__(self, context: cl.Context | None = None):
        if context is None:
            if os.environ.get("PYOPENCL_CTX"):
                context = cl.create_some_context(interactive=False)
            else:
                context = cl.Context([_pick_device()])
        self.context = context
        self.device: cl.Device = context.devices[0]
        self.queue = cl.CommandQueue(
            context, properties=cl.command_queue_properties.PROFILING_ENABLE
        )
        self.pool = cl.tools.MemoryPool(cl.tools.ImmediateAllocator(self.queue))
        self.zero_copy = bool(self.device.host_unified_memory)
        self.is_pocl = "Portable Computing Language" in self.device.platform.name
        # Host pointers wrapped in place: the device's base alignment (bits), as the spec
        # asks; PoCL uses any host pointer as it is (the tests check its results), and 64
        # bytes -- torch's own alignment -- keeps every tensor zero-copy there.
        self.host_align = 64 if self.is_pocl else max(
            64, int(self.device.mem_base_addr_align) // 8)
        self.is_cpu = bool(self.device.type & cl.device_type.CPU)
        self.max_work_group_size = int(self.device.max_work_group_size)
        self.local_mem_size = int(self.device.local_mem_size)
        self.compute_units = int(self.device.max_compute_units)
        # PoCL compiles with clang, which takes __builtin_sqrtf & co. (common.h)
        self.base_defines = {"CLANG_BUILTINS": int(self.is_pocl)}
        self._programs: dict = {}
        self._kernels: dict = {}
        self._lock = threading.Lock()
        self._dummy = cl.Buffer(context, cl.mem_flags.READ_WRITE, 64)

    # -- description -----------------------------------------------------------------
    @property
    def name(self) -> str:
        d = self.device
        return f"{d.name.strip()} ({d.platform.name.strip()}, {d.version.strip()})"

    def __repr__(self) -> str:
        return f"Runtime({self.name}, zero_copy={self.zero_copy})"

    # -- programs --------------------------------------------------------------------
    def kernel(self, stage: str, name: str, defines: dict | None = None) -> cl.Kernel:
        """The kernel ``name`` of ``kernels/<stage>.cl`` built with ``-D`` ``defines``."""
        defines = {**self.base_defines, **(defines or {})}
        key = (stage, name, tuple(sorted(defines.items())))
        k = self._kernels.get(key)
        if k is None:
            with self._lock:
                pkey = (stage, key[2])
                prog = self._programs.get(pkey)
                if prog is None:
                    prog = _program.build(self.context, stage, defines)
                    self._programs[pkey] = prog
                k = cl.Kernel(prog, name)
                self._kernels[key] = k
        return k

    # -- memory ----------------------------------------------------------------------
    def alloc(self, nbytes: int):
        """A scratch buffer from the pool (at least 64 bytes; OpenCL forbids size 0)."""
        return self.pool.allocate(max(int(nbytes), 64))

    def read_scalar(self, buf, offset_elems: int, dtype=np.int32):
        out = np.empty(1, dtype=dtype)
        cl.enqueue_copy(self.queue, out, buf, src_offset=int(offset_elems) * out.itemsize)
        return out[0]

    @property
    def dummy(self) -> cl.Buffer:
        """A tiny buffer for kernel arguments a variant does not read."""
        return self._dummy


_RUNTIME: Runtime | None = None
_RUNTIME_LOCK = threading.Lock()


def get_runtime() -> Runtime:
    """The process-wide runtime, created on first use."""
    global _RUNTIME
    if _RUNTIME is None:
        with _RUNTIME_LOCK:
            if _RUNTIME is None:
                _RUNTIME = Runtime()
    return _RUNTIME


def reset_runtime(context: cl.Context | None = None) -> Runtime | None:
    """Drop the current runtime (and its caches); with ``context``, use that one instead."""
    global _RUNTIME
    with _RUNTIME_LOCK:
        _RUNTIME = Runtime(context) if context is not None else None
    return _RUNTIME
