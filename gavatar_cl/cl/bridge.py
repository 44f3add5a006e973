"""torch CPU tensors <-> OpenCL buffers.

Where the device shares host memory, a contiguous CPU tensor is wrapped in place
(``USE_HOST_PTR``: no copy). Elsewhere inputs are copied to the device and outputs copied
back when the ``Transfer`` closes. Either way, kernels see plain buffers. Tensors of other
torch devices reach the ops through ``staging.staged``; an input that still lies elsewhere
(a settings matrix on the caller's GPU) is staged to host memory here.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import torch

from gavatar_cl.cl import timing
from gavatar_cl.cl.device import Runtime
from gavatar_cl.cl.staging import is_host, to_host

#: Work-items per group of ``Transfer.launch_items``.
ITEM_GROUP = 256


class Transfer:
    """Scope of one op call: bridges tensors, launches kernels, syncs outputs on exit.

    >>> with Transfer(rt) as tr:
    ...     a = tr.input(x); out = tr.output(y)
    ...     tr.launch("blend", k, gsize, lsize, a, out)
    """

    def __init__(self, rt: Runtime):
        self.rt = rt
        self._outputs: list[tuple[torch.Tensor, cl.Buffer, torch.Tensor | None]] = []
        self._keep: list = []

    def __enter__(self) -> Transfer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        q = self.rt.queue
        if exc_type is None:
            for tensor, buf, staging in self._outputs:
                if staging is not None:
                    cl.enqueue_copy(q, staging.numpy(), buf, is_blocking=False)
                elif not self.rt.is_pocl:
                    # Mapping is the portable way to make device writes visible in host
                    # memory (integrated GPUs, other CPU runtimes); PoCL writes the host
                    # pages directly.
                    arr, _ = cl.enqueue_map_buffer(
                        q, buf, cl.map_flags.READ, 0, (max(tensor.numel(), 1),),
                        _np_dtype(tensor), is_blocking=False,
                    )
                    self._keep.append(arr)
        q.finish()
        if exc_type is None:
            for tensor, _, staging in self._outputs:
                if staging is not None:
                    tensor.copy_(staging)
        self._outputs.clear()
        self._keep.clear()

    def _wrap(self, t: torch.Tensor, write: bool) -> cl.Buffer:
        if not is_host(t):
            if write:
                raise ValueError(f"internal: OpenCL outputs are host tensors, got {t.device}")
            t = to_host(t)
        if not t.is_contiguous():
            raise ValueError("internal: tensor must be contiguous before bridging")
        if t.numel() == 0:
            return self.rt.dummy
        mf = cl.mem_flags
        host = t.detach()
        if self.rt.zero_copy and host.data_ptr() % self.rt.host_align == 0:
            flags = (mf.READ_WRITE if write else mf.READ_ONLY) | mf.USE_HOST_PTR
            buf = cl.Buffer(self.rt.context, flags, hostbuf=host.numpy())
            self._keep.append(host)
            if write:
                self._outputs.append((t, buf, None))
            return buf
        if write:
            # initialised from t: kernels may write only part of an output (tile ranges)
            buf = cl.Buffer(self.rt.context, mf.READ_WRITE | mf.COPY_HOST_PTR,
                            hostbuf=host.numpy())
            self._outputs.append((t, buf, torch.empty_like(host)))
            return buf
        return cl.Buffer(self.rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                         hostbuf=host.contiguous().numpy())

    def input(self, t: torch.Tensor) -> cl.Buffer:
        """A read-only buffer holding ``t``."""
        return self._wrap(t, write=False)

    def output(self, t: torch.Tensor) -> cl.Buffer:
        """A buffer whose contents end up in ``t`` when the transfer closes."""
        return self._wrap(t, write=True)

    def launch(self, stage: str, kernel: cl.Kernel, gsize, lsize, *args) -> cl.Event:
        """Enqueue ``kernel``; the event is noted for ``timing.record`` under ``stage``.

        On first use the scalar argument types are declared from the numpy scalars given:
        pyopencl then packs them directly instead of inspecting each (~20 us a launch).
        """
        if not getattr(kernel, "_gavatar_typed", False):
            if not any(isinstance(a, int | float) for a in args):
                kernel.set_scalar_arg_dtypes(
                    [a.dtype if isinstance(a, np.generic) else None for a in args])
            kernel._gavatar_typed = True
        ev = kernel(self.rt.queue, tuple(int(g) for g in gsize),
                    None if lsize is None else tuple(int(v) for v in lsize), *args)
        timing.note(stage, ev)
        return ev

    def launch_items(self, stage: str, kernel: cl.Kernel, count: int, *args) -> cl.Event:
        """``launch`` over ``count`` work-items (1D) in groups of ITEM_GROUP (within the
        kernel's limit on the device), the global size rounded up: the kernel returns for
        ids >= count.

        The size is fixed because a runtime left to choose takes a local size that divides
        the global one, and PoCL compiles a work-group function for each local size it
        meets: with sizes that change every frame (visible Gaussians, intersections) that
        was a compile of 40-80 ms inside a frame, and groups of one item for a prime count.
        """
        ls = getattr(kernel, "_gavatar_item_group", None)
        if ls is None:  # the kernel's own limit may sit below the device's (registers)
            limit = kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                               self.rt.device)
            ls = kernel._gavatar_item_group = max(1, min(ITEM_GROUP, int(limit)))
        return self.launch(stage, kernel, (round_up(count, ls),), (ls,), *args)


def _np_dtype(t: torch.Tensor):
    return torch.empty(0, dtype=t.dtype).numpy().dtype


def round_up(n: int, m: int) -> int:
    return ((int(n) + m - 1) // m) * m


def i32(x) -> np.int32:
    return np.int32(x)


def f32(x) -> np.float32:
    return np.float32(x)


def host_zeros(*shape, dtype=torch.float32) -> torch.Tensor:
    """A zero CPU tensor filled by numpy: torch.zeros fills with its thread pool, which
    stalls when the cores are oversubscribed (see checks.py)."""
    if len(shape) == 1 and not isinstance(shape[0], int):
        shape = tuple(shape[0])
    t = torch.empty(shape, dtype=dtype)  # torch's allocations are 64-byte aligned
    t.numpy().fill(0)
    return t


def lanes_launch(rt, n: int) -> tuple[int, tuple[int], tuple[int] | None]:
    """(GLANES, global size, local size) of a per-Gaussian kernel written over kernels/
    lanes.h's vectors (project_fwd, project_bwd, pack_splats), for n Gaussians.

    A CPU device takes 16 Gaussians per work-item on its SIMD lanes, in groups of 16: PoCL
    keeps each item's private arrays (project's SH-3: ~5 KB) for the whole group on its
    thread's stack. A GPU takes one per work-item."""
    if rt.is_cpu:
        return 16, (round_up(-(-n // 16), 16),), (16,)
    return 1, (n,), None
