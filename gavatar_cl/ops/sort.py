"""Stable radix sort of (key, value) pairs on OpenCL buffers (kernels/sort.cl,
kernels/sort_bucket.cl).

Tile binning sorts (tile << 32 | depth) keys with Gaussian ids as values; ``sort_pairs`` is
the buffer-level entry point it uses (no host sync). ``radix_sort`` wraps it for torch
tensors. Only the low ``key_bits`` bits are sorted. Two plans, both reduce-then-scan (no
forward-progress guarantee between work-groups is needed):

- LSD (GPUs; CPUs for one-digit keys, small sorts, or ``split=False``): each pass is a
  per-block digit histogram, an exclusive scan of the digit-major histogram matrix and a
  stable scatter; with few blocks (CPU devices) the scatter does the scan itself, so a pass
  is two launches. A 42-bit key costs 4 passes of 11 bits on a CPU, 6 of 8 on a GPU.
- split (CPUs): one such pass on the TOP digit groups the pairs into buckets, then every
  bucket is sorted by the low bits with LSD passes that run in cache (sort_bucket.cl):
  the whole-array scatter, whose every output line is a DRAM miss, is paid once.

``layout`` says which plan a sort takes and its shape (bench/sort.py prints it).
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import torch

from gavatar_cl.checks import check_sort_args
from gavatar_cl.cl.bridge import Transfer
from gavatar_cl.cl.device import Runtime, get_runtime
from gavatar_cl.cl.staging import staged
from gavatar_cl.ops.scan import exclusive_scan

STAGE = "sort"

# CPU: radix 2^11 (4 passes for 42 bits) beat 2^8 (6 passes) on PoCL here: the private
# counters (8 KiB) still sit in L1 and the scatter's 2048 write streams in L2. GPU: 2^8
# keeps the per-work-item counters small.
_MAX_RADIX_BITS_CPU = 11
_MAX_RADIX_BITS_GPU = 8
# Digit widths that get a program variant: a pass's width is rounded up to one of these, so
# a handful of builds serve every key_bits (narrower counters would buy nothing measurable).
_RADIX_WIDTHS = (4, 8, 11)
# CPU: blocks per compute unit, and the smallest block worth a work-item of its own.
_BLOCKS_PER_CU_CPU = 2
_MIN_BLOCK_CPU = 1 << 13
# Histograms up to this many entries are scanned by each scatter work-item itself (every
# block reads the whole matrix) instead of by a separate scan launch: on CPU (few blocks) it
# saves one ~20 us launch per pass; with the many blocks of a GPU it would be quadratic.
_SCAN_IN_SCATTER_MAX = 1 << 15
# GPU: many short blocks so every core has work; one work-item still walks each block.
_BLOCK_GPU = 256
_MAX_BLOCKS_PER_CU_GPU = 512


# Split plan (CPU): one pass on the top digit groups the pairs into 2^split_bits buckets,
# then kernels/sort_bucket.cl sorts each bucket by the low bits in cache, in passes of this
# width. On PoCL here the LSD scatter costs ~6-8 ns a pair per pass however its writes are
# grouped (8-bit digits or line-sized write-combining buffers did not help): each output
# line is a DRAM miss. The split plan pays that once instead of once per pass.
_SPLIT = True
_SPLIT_LOCAL_BITS = 8
# The split digit is the widest of _RADIX_WIDTHS (up to the plan's) leaving buckets of at
# least _MIN_BUCKET pairs on average: a bucket's passes also walk 2^_SPLIT_LOCAL_BITS
# counters each. Below _MIN_SPLIT_N pairs plain LSD is as quick (launches dominate).
_MIN_BUCKET = 256
_MIN_SPLIT_N = 1 << 15
_BUCKET_GROUP = 64  # work-items per group in the bucket sort (PoCL: one loop per group)


def _kernel(rt: Runtime, name: str, defines: dict, num_buffers: int, num_uints: int = 5,
            stage: str = STAGE) -> cl.Kernel:
    """``rt.kernel`` with its scalar argument types declared (all uint after the buffers).

    pyopencl then packs the scalars directly; without the declaration it inspects each one,
    which costs ~20 us per launch, as much as PoCL's own launch overhead.
    """
    k = rt.kernel(stage, name, defines)
    if not getattr(k, "_gavatar_typed", False):
        k.set_scalar_arg_dtypes([None] * num_buffers + [np.uint32] * num_uints)
        k._gavatar_typed = True
    return k


def _plan(rt: Runtime, n: int, key_bits: int) -> tuple[int, list[tuple[int, int]], int, int]:
    """(radix_bits, [(shift, mask) per pass], num_blocks, block_size) for one sort."""
    max_bits = _MAX_RADIX_BITS_CPU if rt.is_cpu else _MAX_RADIX_BITS_GPU
    passes = -(-key_bits // max_bits)
    need = -(-key_bits // passes)
    radix_bits = min(w for w in _RADIX_WIDTHS + (max_bits,) if need <= w <= max_bits)
    steps = []
    for p in range(passes):
        shift = p * radix_bits
        width = min(radix_bits, key_bits - shift)
        steps.append((shift, (1 << width) - 1))
    if rt.is_cpu:
        num_blocks = max(1, min(rt.compute_units * _BLOCKS_PER_CU_CPU, n // _MIN_BLOCK_CPU))
    else:
        num_blocks = max(1, min(rt.compute_units * _MAX_BLOCKS_PER_CU_GPU, -(-n // _BLOCK_GPU)))
    block_size = -(-n // num_blocks)
    num_blocks = -(-n // block_size)  # no empty block at the end
    return radix_bits, steps, num_blocks, block_size


def layout(n: int, key_bits: int, rt: Runtime | None = None,
           split: bool | None = None) -> dict:
    """How ``sort_pairs`` sorts ``n`` pairs of ``key_bits``-bit keys on ``rt``'s device
    (``split`` as given to it): the scheme, digit width, passes and blocks (what
    bench/sort.py reports as the layout that ran)."""
    rt = rt or get_runtime()
    radix_bits, steps, num_blocks, block_size = _plan(rt, max(int(n), 1), int(key_bits))
    kind = "CPU" if rt.is_cpu else "GPU"
    split_bits = _split_bits(rt, int(n), len(steps), radix_bits, split)
    if split_bits:
        low_bits = int(key_bits) - split_bits
        local_passes = -(-low_bits // _SPLIT_LOCAL_BITS)
        return {"scheme": "split: one reduce-then-scan radix pass on the top digit (per-block "
                          "digit histograms, an exclusive scan of the digit-major matrix, a "
                          "stable scatter per block) makes 2^radix_bits buckets, then one "
                          "work-item per bucket sorts it by the low bits with LSD passes in "
                          "cache; no forward-progress guarantee needed",
                "device_kind": kind, "radix_bits": split_bits, "passes": 1,
                "blocks": num_blocks, "block_size": block_size, "scan": "a separate scan launch",
                "buckets": 1 << split_bits, "bucket_passes": local_passes,
                "bucket_radix_bits": _SPLIT_LOCAL_BITS, "launches": 4}
    in_scatter = (1 << radix_bits) * num_blocks <= _SCAN_IN_SCATTER_MAX
    return {"scheme": "LSD radix, reduce-then-scan (per-block digit histograms, an exclusive "
                      "scan of the digit-major matrix, a stable scatter per block; no "
                      "forward-progress guarantee needed)",
            "device_kind": kind, "radix_bits": radix_bits,
            "passes": len(steps), "blocks": num_blocks, "block_size": block_size,
            "scan": "inside the scatter (each block scans the small matrix)" if in_scatter
            else "a separate scan launch",
            "launches": len(steps) * (2 if in_scatter else 3)}


def _split_bits(rt: Runtime, n: int, passes: int, radix_bits: int,
                split: bool | None = None) -> int:
    """The split plan's top-digit width, or 0 for plain LSD. Split only where LSD would take
    more than one pass and the buckets are big enough; ``split=None`` picks it on CPU
    devices only: kernels/sort_bucket.cl gives each bucket one work-item, which would leave
    a GPU's lanes idle (a GPU wants a work-group per bucket)."""
    if passes <= 1 or split is False:
        return 0
    if not split and not (_SPLIT and rt.is_cpu and n >= _MIN_SPLIT_N):
        return 0
    return max((w for w in _RADIX_WIDTHS if w <= radix_bits and n >> w >= _MIN_BUCKET),
               default=0)


def sort_pairs(
    tr: Transfer,
    keys_buf,
    vals_buf,
    n: int,
    key_bits: int,
    key64: bool,
    out_keys=None,
    out_vals=None,
    split: bool | None = None,
) -> tuple:
    """Enqueue a stable sort of ``n`` pairs by the low ``key_bits`` bits of the keys.

    ``keys_buf`` holds uint32 keys, or uint64 when ``key64``; ``vals_buf`` uint32 values.
    Bits of a key at or above ``key_bits`` are ignored for the order (they still travel with
    the key). Returns ``(keys, values)``: the buffers that hold the sorted pairs.

    Without ``out_keys``/``out_vals`` the input buffers are ping-pong space (their contents
    are lost) and the result is in them or in a scratch pair this call allocates. With both
    given, the inputs are left untouched and the result is always in the out buffers.
    ``split``: sort by the split plan (a radix pass on the top digit, then each bucket sorted
    in cache; see ``_SPLIT``) or by plain LSD passes; ``None`` lets the device decide (split
    on CPUs). Keys whose top digit takes few values (floats of a narrow range: their top
    bits are the exponent) make few big buckets, sorted each by one work-item: pass False.
    No host sync: everything is enqueued on ``tr``'s queue. (Scratch goes back to the pool
    when this returns, before the kernels ran: safe, as the queue is in order.)
    """
    n = int(n)
    key_bits = int(key_bits)
    width = 64 if key64 else 32
    if n < 0 or n > (1 << 32) - 1:
        raise ValueError(f"n must be in [0, 2**32), got {n}")
    if not 0 <= key_bits <= width:
        raise ValueError(f"key_bits must be in [0, {width}], got {key_bits}")
    if (out_keys is None) != (out_vals is None):
        raise ValueError("out_keys and out_vals must be given together")
    rt = tr.rt
    ksize = 8 if key64 else 4
    separate_out = out_keys is not None
    if n == 0 or key_bits == 0:
        if separate_out and n > 0:
            cl.enqueue_copy(rt.queue, out_keys, keys_buf, byte_count=n * ksize)
            cl.enqueue_copy(rt.queue, out_vals, vals_buf, byte_count=n * 4)
            return out_keys, out_vals
        return (out_keys, out_vals) if separate_out else (keys_buf, vals_buf)

    radix_bits, steps, num_blocks, block_size = _plan(rt, n, key_bits)
    split_bits = _split_bits(rt, n, len(steps), radix_bits, split)
    if split_bits:
        return _split_sort(tr, keys_buf, vals_buf, n, key_bits, key64, out_keys, out_vals,
                           split_bits, num_blocks, block_size)
    hist_len = (1 << radix_bits) * num_blocks
    scan_in_scatter = hist_len <= _SCAN_IN_SCATTER_MAX
    defines = {"KEY64": int(bool(key64)), "RADIX_BITS": radix_bits,
               "SCAN_IN_SCATTER": int(scan_in_scatter)}
    k_hist = _kernel(rt, "radix_hist", defines, 2)
    k_scatter = _kernel(rt, "radix_scatter", defines, 5)
    hist = rt.alloc(4 * hist_len)
    passes = len(steps)
    # One scratch pair for the whole sort (pool-backed, so repeated sorts reuse it); a
    # single pass into separate out buffers needs none.
    if separate_out and passes == 1:
        scratch = None
    else:
        scratch = (rt.alloc(n * ksize), rt.alloc(n * 4))

    # Destination of each pass: in place, alternate input -> scratch -> input ...; with an
    # out pair, alternate so that the last pass lands in it (the input is only ever read).
    if separate_out:
        out = (out_keys, out_vals)
        dsts = [out if (passes - 1 - p) % 2 == 0 else scratch for p in range(passes)]
    else:
        inp = (keys_buf, vals_buf)
        dsts = [scratch if p % 2 == 0 else inp for p in range(passes)]

    if rt.is_cpu:
        # A work-group is a loop on one thread: one block each, nothing to share.
        gsize, lsize = (num_blocks,), (1,)
    else:
        # Blocks are independent; groups of up to 64 keep a GPU's SIMD lanes occupied.
        wg = 64
        for k in (k_hist, k_scatter):
            wg = min(wg, k.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                               rt.device))
        gsize, lsize = (-(-num_blocks // wg) * wg,), (wg,)
    un, ubs, unb = np.uint32(n), np.uint32(block_size), np.uint32(num_blocks)
    src = (keys_buf, vals_buf)
    for (shift, mask), dst in zip(steps, dsts, strict=True):
        ush, umask = np.uint32(shift), np.uint32(mask)
        tr.launch(STAGE, k_hist, gsize, lsize, src[0], hist, un, ubs, unb, ush, umask)
        if not scan_in_scatter:
            exclusive_scan(tr, hist, hist, hist_len)
        tr.launch(STAGE, k_scatter, gsize, lsize, src[0], src[1], dst[0], dst[1], hist,
                  un, ubs, unb, ush, umask)
        src = dst
    return src


def _split_sort(tr: Transfer, keys_buf, vals_buf, n: int, key_bits: int, key64: bool,
                out_keys, out_vals, split_bits: int, num_blocks: int, block_size: int) -> tuple:
    """``sort_pairs`` by the split plan: a radix pass on the top ``split_bits`` bits of the
    key into buckets, then every bucket sorted by the low bits (kernels/sort_bucket.cl)."""
    radix_bits = split_bits
    rt = tr.rt
    ksize = 8 if key64 else 4
    low_bits = key_bits - radix_bits
    num_buckets = 1 << radix_bits
    hist_len = num_buckets * num_blocks
    defines = {"KEY64": int(bool(key64)), "RADIX_BITS": radix_bits, "SCAN_IN_SCATTER": 0}
    k_hist = _kernel(rt, "radix_hist", defines, 2)
    k_scatter = _kernel(rt, "radix_scatter", defines, 5)
    k_bucket = _kernel(rt, "radix_bucket_sort",
                       {"KEY64": int(bool(key64)), "LOCAL_BITS": _SPLIT_LOCAL_BITS,
                        "LOCAL_PASSES": -(-low_bits // _SPLIT_LOCAL_BITS)},
                       5, 4, stage="sort_bucket")
    hist = rt.alloc(4 * hist_len)
    scratch = (rt.alloc(n * ksize), rt.alloc(n * 4))
    # The split pass writes the buckets where the result is wanted; the bucket sort uses
    # the other pair (same indices) as ping-pong space and ends in the first.
    if out_keys is not None:
        data, tmp = (out_keys, out_vals), scratch
    else:
        data, tmp = scratch, (keys_buf, vals_buf)
    un, ubs, unb = np.uint32(n), np.uint32(block_size), np.uint32(num_blocks)
    ush, umask = np.uint32(low_bits), np.uint32(num_buckets - 1)
    tr.launch(STAGE, k_hist, (num_blocks,), (1,), keys_buf, hist, un, ubs, unb, ush, umask)
    exclusive_scan(tr, hist, hist, hist_len)
    tr.launch(STAGE, k_scatter, (num_blocks,), (1,), keys_buf, vals_buf, data[0], data[1],
              hist, un, ubs, unb, ush, umask)
    wg = min(_BUCKET_GROUP, k_bucket.get_work_group_info(
        cl.kernel_work_group_info.WORK_GROUP_SIZE, rt.device))
    tr.launch(STAGE, k_bucket, (-(-num_buckets // wg) * wg,), (wg,), data[0], data[1],
              tmp[0], tmp[1], hist, un, unb, np.uint32(num_buckets), np.uint32(low_bits))
    return data


@staged
def radix_sort(
    keys: torch.Tensor, values: torch.Tensor, key_bits: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stable sort of ``(keys, values)`` by key on the OpenCL device; returns new tensors.

    ``keys``: 1-D int32 or int64 tensor, read as unsigned bit patterns, so a negative key
    sorts as its two's-complement pattern (``-1`` after every non-negative key); on any
    torch device (the results go back to it).
    ``values``: int32 tensor of the same shape, carried along. Non-contiguous inputs are
    copied; the inputs are never modified. ``key_bits``: how many low bits to sort; ``None``
    uses the bits the largest (unsigned) key needs. An explicit ``key_bits`` too small for
    some key, a wrong dtype, device or shape raise ``ValueError`` naming the argument.
    Equal keys keep their input order, and the result is deterministic.
    """
    keys, values, key_bits = check_sort_args(keys, values, key_bits)
    n = keys.numel()
    out_k = torch.empty_like(keys)
    out_v = torch.empty_like(values)
    if n == 0:
        return out_k, out_v
    if key_bits == 0:
        out_k.copy_(keys)
        out_v.copy_(values)
        return out_k, out_v
    rt = get_runtime()
    with Transfer(rt) as tr:
        sort_pairs(tr, tr.input(keys), tr.input(values), n, key_bits,
                   key64=keys.dtype == torch.int64, out_keys=tr.output(out_k),
                   out_vals=tr.output(out_v))
    return out_k, out_v
