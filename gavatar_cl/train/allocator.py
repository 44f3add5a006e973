"""The C allocator's policy while training: keep freed blocks for the next iteration.

glibc's malloc serves a block above its mmap threshold (128 KiB at first, raised as blocks
are freed, to at most 32 MiB) with fresh pages from the kernel and returns them when it is
freed, and gives back the free memory at the top of its heap past the trim threshold. A
training iteration allocates and frees the same ~100 MB of activations and gradients (the
decoder's [10253, 128] layers are 5 MB each), so each iteration faulted them in again and
the kernel zeroed every page: 906k minor page faults in a ``bench/train_time.py`` run
against 167k with both thresholds fixed high (``MALLOC_MMAP_THRESHOLD_`` and
``MALLOC_TRIM_THRESHOLD_``, the same settings as :func:`keep_freed_memory`). Fixing them
also stops glibc's own adjustment. The cost: the process keeps its peak of freed memory
(the maximum resident size 799 -> 890 MB there) until it exits.
"""

from __future__ import annotations

import ctypes

_M_TRIM_THRESHOLD = -1  # glibc's mallopt parameters (malloc.h)
_M_MMAP_THRESHOLD = -3
#: blocks below this come from the heap (and are reused), above it from their own mapping
MMAP_THRESHOLD = 256 << 20
#: free memory at the heap's top kept up to this
TRIM_THRESHOLD = 1 << 30

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Fix glibc's mmap and trim thresholds high for this process (once; later calls return
    the first's result). False where the C library is not glibc or refuses (nothing
    changes): other allocators keep their own policy."""
    global _applied
    if _applied is None:
        try:
            libc = ctypes.CDLL(None)
            ok = hasattr(libc, "gnu_get_libc_version") and hasattr(libc, "mallopt")
            _applied = bool(ok and libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
                            and libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1)
        except OSError:
            _applied = False
    return _applied
