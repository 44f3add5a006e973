"""Exclusive prefix sum of 32-bit integers on OpenCL buffers (kernels/scan.cl).

Used by tile binning (per-Gaussian tile counts -> write offsets) and by the radix sort
(digit histograms -> scatter offsets). ``exclusive_scan`` only enqueues; nothing here syncs
with the host except ``exclusive_scan_total``, which must read the total back.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import torch

from gavatar_cl.cl.bridge import Transfer
from gavatar_cl.cl.device import Runtime, get_runtime

STAGE = "scan"

# Below this many entries one work-group scans the whole array in one launch: on a CPU
# device that is one sequential pass (~1 ns per entry), cheaper than the two extra launches
# (~10 us each) and second read of the chunked path. Measured on PoCL, 2 cores.
_SMALL_N_CPU = 1 << 16
# Entries per chunk at least, so a chunk's loop is long compared with its launch cost.
_MIN_CHUNK_CPU = 1 << 14
_MIN_CHUNK_GPU = 256

_MAX_N = (1 << 32) - 1


class _Config:
    """Launch shape of the scan kernels on one runtime, chosen from the device's limits."""

    def __init__(self, rt: Runtime):
        if rt.is_cpu:
            # A work-group is one thread's loop on CPU devices: a single work-item scans
            # sequentially with no barriers, and parallelism comes from chunks instead.
            wg = 1
            self.small_n = _SMALL_N_CPU
            self.min_chunk = _MIN_CHUNK_CPU
            self.max_chunks = max(1, rt.compute_units * 4)
        else:
            wg = 1
            while wg * 2 <= min(256, rt.max_work_group_size):
                wg *= 2
            self.min_chunk = _MIN_CHUNK_GPU
            self.max_chunks = max(1, rt.compute_units * 256)
            self.small_n = wg * 32
        # The kernel may allow less than the device (registers, local memory): halve until
        # the built kernel accepts the work-group size.
        while True:
            k = rt.kernel(STAGE, "scan_block", {"WG": wg})
            limit = k.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE, rt.device)
            if wg <= limit or wg == 1:
                break
            wg //= 2
        self.wg = wg
        # Declared scalar types let pyopencl pack arguments without inspecting each one
        # (~20 us saved per launch, as much as PoCL's own launch cost).
        self.block = _typed(k, 3, 1)
        self.sums = _typed(rt.kernel(STAGE, "scan_chunk_sums", {"WG": wg}), 2, 3)
        self.apply = _typed(rt.kernel(STAGE, "scan_chunk_apply", {"WG": wg}), 3, 3)


def _typed(k: cl.Kernel, num_buffers: int, num_uints: int) -> cl.Kernel:
    k.set_scalar_arg_dtypes([None] * num_buffers + [np.uint32] * num_uints)
    return k


_CONFIGS: dict[int, tuple[Runtime, _Config]] = {}


def _config(rt: Runtime) -> _Config:
    hit = _CONFIGS.get(id(rt))
    if hit is None or hit[0] is not rt:
        hit = (rt, _Config(rt))
        _CONFIGS[id(rt)] = hit
    return hit[1]


def exclusive_scan(tr: Transfer, src_buf, dst_buf, n: int, total_buf=None) -> None:
    """Enqueue ``dst[i] = src[0] + ... + src[i-1]`` over ``n`` 32-bit integers.

    ``src_buf`` and ``dst_buf`` hold int32 or uint32 (sums wrap modulo 2**32); they may be
    the same buffer. When ``total_buf`` is given, ``total_buf[0]`` receives the sum of all
    ``n`` entries. Nothing is read back: the caller's queue order is the only sync.
    """
    n = int(n)
    if n < 0 or n > _MAX_N:
        raise ValueError(f"n must be in [0, 2**32), got {n}")
    rt = tr.rt
    cfg = _config(rt)
    un = np.uint32(n)
    if n <= cfg.small_n:
        if n == 0 and total_buf is None:
            return
        total = total_buf if total_buf is not None else rt.alloc(4)
        tr.launch(STAGE, cfg.block, (cfg.wg,), (cfg.wg,), src_buf, dst_buf, total, un)
        return
    num_chunks = min(cfg.max_chunks, -(-n // cfg.min_chunk))
    chunk = -(-n // num_chunks)
    num_chunks = -(-n // chunk)  # no empty chunk at the end
    sums = rt.alloc(4 * num_chunks)
    total = total_buf if total_buf is not None else rt.alloc(4)
    args = (np.uint32(chunk), np.uint32(num_chunks))
    tr.launch(STAGE, cfg.sums, (num_chunks,), None, src_buf, sums, un, *args)
    tr.launch(STAGE, cfg.block, (cfg.wg,), (cfg.wg,), sums, sums, total, np.uint32(num_chunks))
    tr.launch(STAGE, cfg.apply, (num_chunks,), None, src_buf, dst_buf, sums, un, *args)


def exclusive_scan_total(tr: Transfer, src_buf, dst_buf, n: int) -> int:
    """``exclusive_scan`` and return the total of the ``n`` entries as a Python int.

    Reading the total back is a host sync (it waits for everything queued before it);
    call it where the size of a later allocation depends on the total, not in a loop.
    The total is the uint32 sum (wrapped modulo 2**32).
    """
    total = tr.rt.alloc(4)
    exclusive_scan(tr, src_buf, dst_buf, n, total_buf=total)
    return int(tr.rt.read_scalar(total, 0, np.uint32))


def exclusive_scan_tensor(t: torch.Tensor) -> torch.Tensor:
    """Exclusive prefix sum of a 1-D int32 CPU tensor, as a new int32 tensor (for tests).

    Sums wrap modulo 2**32 like int32 arithmetic in C.
    """
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"t must be a torch.Tensor, got {type(t).__name__}")
    if t.device.type != "cpu":
        raise ValueError(f"t must be a CPU tensor, got one on {t.device}")
    if t.dtype != torch.int32:
        raise ValueError(f"t must be int32, got {t.dtype}")
    if t.dim() != 1:
        raise ValueError(f"t must be 1-D, got shape {tuple(t.shape)}")
    src = t.detach().contiguous()
    out = torch.empty_like(src)
    if src.numel() == 0:
        return out
    rt = get_runtime()
    with Transfer(rt) as tr:
        exclusive_scan(tr, tr.input(src), tr.output(out), src.numel())
    return out
