"""Pure-torch twin of ``gavatar_cl.ops.sort.radix_sort`` (and the argument checks both use).

Keys are unsigned bit patterns: an int64 key ``-1`` is ``2**64 - 1`` and sorts last, as
the OpenCL radix sort orders it. Only the low ``key_bits`` bits decide the order.
"""

from __future__ import annotations

import torch

_KEY_DTYPES = {torch.int32: 32, torch.int64: 64}
# Values are positions or ids of 32 bits; pairs are limited to what uint32 indexes.
MAX_N = (1 << 31) - 1


def check_sort_args(
    keys: torch.Tensor, values: torch.Tensor, key_bits: int | None
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Validate ``radix_sort``'s arguments; return contiguous keys, values and the key bits.

    ``key_bits=None`` becomes the bits the keys actually use (0 when every key is 0, the
    dtype's width when any key is negative, i.e. has its top bit set). An explicit
    ``key_bits`` must cover every key: a key with a set bit at or above ``key_bits`` raises
    ``ValueError`` rather than being sorted by its truncated value.
    """
    if not isinstance(keys, torch.Tensor):
        raise ValueError(f"keys must be a torch.Tensor, got {type(keys).__name__}")
    if not isinstance(values, torch.Tensor):
        raise ValueError(f"values must be a torch.Tensor, got {type(values).__name__}")
    if keys.dtype not in _KEY_DTYPES:
        raise ValueError(f"keys must be int32 or int64, got {keys.dtype}")
    if values.dtype != torch.int32:
        raise ValueError(f"values must be int32, got {values.dtype}")
    if keys.device.type != "cpu":
        raise ValueError(f"keys must be a CPU tensor, got one on {keys.device}")
    if values.device.type != "cpu":
        raise ValueError(f"values must be a CPU tensor, got one on {values.device}")
    if keys.dim() != 1:
        raise ValueError(f"keys must be 1-D, got shape {tuple(keys.shape)}")
    if values.shape != keys.shape:
        raise ValueError(
            f"values must have the shape of keys {tuple(keys.shape)}, got {tuple(values.shape)}"
        )
    if keys.numel() > MAX_N:
        raise ValueError(f"keys has {keys.numel()} entries; at most {MAX_N} are supported")
    width = _KEY_DTYPES[keys.dtype]
    if key_bits is not None:
        if isinstance(key_bits, bool) or not isinstance(key_bits, int):
            raise ValueError(f"key_bits must be an int or None, got {type(key_bits).__name__}")
        if not 0 <= key_bits <= width:
            raise ValueError(f"key_bits must be in [0, {width}] for {keys.dtype} keys, "
                             f"got {key_bits}")
    keys = keys.detach().contiguous()
    values = values.detach().contiguous()
    if keys.numel() == 0:
        return keys, values, 0 if key_bits is None else key_bits
    lo, hi = torch.aminmax(keys)
    needed = width if int(lo) < 0 else int(hi).bit_length()
    if key_bits is None:
        return keys, values, needed
    if key_bits < needed:
        raise ValueError(
            f"key_bits={key_bits} is too small: the keys use {needed} bits "
            f"(largest unsigned key needs bit {needed - 1})"
        )
    return keys, values, key_bits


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
