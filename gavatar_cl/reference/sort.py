"""Pure-torch twin of ``gavatar_cl.ops.sort.radix_sort`` (both check their arguments with
:func:`gavatar_cl.checks.check_sort_args`).

Keys are unsigned bit patterns: an int64 key ``-1`` is ``2**64 - 1`` and sorts last, as
the OpenCL radix sort orders it. Only the low ``key_bits`` bits decide the order.
"""

from __future__ import annotations

import torch

from gavatar_cl.checks import check_sort_args


def _unsigned_order_key(keys: torch.Tensor, key_bits: int) -> torch.Tensor:
    """int64 whose signed order is the unsigned order of the low ``key_bits`` bits."""
    k = keys.to(torch.int64)
    if keys.dtype == torch.int32:
        k = k & 0xFFFFFFFF  # the uint32 pattern, always non-negative in int64
    if key_bits >= 64:
        # Flipping the sign bit maps unsigned 64-bit order onto signed order.
        return k ^ torch.iinfo(torch.int64).min
    return k & ((1 << key_bits) - 1)


def radix_sort(
    keys: torch.Tensor, values: torch.Tensor, key_bits: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stable sort of ``(keys, values)`` by the unsigned low ``key_bits`` bits of the keys.

    Same contract as ``gavatar_cl.ops.sort.radix_sort``: 1-D CPU int32/int64 keys, int32
    values of the same length; returns new ``(sorted_keys, values_in_that_order)``.
    """
    keys, values, key_bits = check_sort_args(keys, values, key_bits)
    if keys.numel() == 0 or key_bits == 0:
        return keys.clone(), values.clone()
    order = torch.sort(_unsigned_order_key(keys, key_bits), stable=True).indices
    return keys[order], values[order]
