"""Radix sort and exclusive scan on the OpenCL device (PoCL here) against numpy and torch."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest
import torch

from gavatar_cl.cl.bridge import Transfer
from gavatar_cl.cl.device import get_runtime
from gavatar_cl.ops import scan as scan_mod
from gavatar_cl.ops import sort as sort_mod
from gavatar_cl.ops.scan import exclusive_scan, exclusive_scan_tensor, exclusive_scan_total
from gavatar_cl.ops.sort import radix_sort, sort_pairs
from gavatar_cl.reference.sort import radix_sort as radix_sort_ref

GEN = torch.Generator().manual_seed(1234)


def _keys(n: int, bits: int, dtype=torch.int64) -> torch.Tensor:
    """Random keys whose unsigned patterns use exactly the low ``bits`` bits (top bit set)."""
    width = 64 if dtype == torch.int64 else 32
    np_dtype = np.uint64 if width == 64 else np.uint32
    rng = np.random.default_rng(bits * 1000 + n)
    raw = rng.integers(0, 1 << 63, size=n, dtype=np.uint64) * 2 + rng.integers(
        0, 2, size=n, dtype=np.uint64)
    if bits < 64:
        raw &= np.uint64((1 << bits) - 1)
    if n and bits:
        raw[rng.integers(0, n)] |= np.uint64(1 << (bits - 1))
    signed = np.int64 if width == 64 else np.int32
    return torch.from_numpy(raw.astype(np_dtype).view(signed).copy())


def _unsigned(keys: torch.Tensor) -> np.ndarray:
    a = keys.numpy()
    return a.view(np.uint64) if a.dtype == np.int64 else a.view(np.uint32)


def _check(keys: torch.Tensor, values: torch.Tensor, key_bits=None) -> None:
    k0, v0 = keys.clone(), values.clone()
    sk, sv = radix_sort(keys, values, key_bits)
    assert torch.equal(keys, k0) and torch.equal(values, v0), "inputs were modified"
    assert sk.dtype == keys.dtype and sv.dtype == torch.int32
    order = np.argsort(_unsigned(keys.contiguous()), kind="stable")
    np.testing.assert_array_equal(sv.numpy(), values.contiguous().numpy()[order])
    np.testing.assert_array_equal(sk.numpy(), keys.contiguous().numpy()[order])


def _positions(n: int) -> torch.Tensor:
    return torch.arange(n, dtype=torch.int32)


# -- correctness against numpy's stable argsort ------------------------------------------

@pytest.mark.parametrize("n", [0, 1, 2, 1001, 65537, 1 << 20])
def test_sizes_42_bit(n):
    _check(_keys(n, 42), _positions(n))


@pytest.mark.parametrize("dtype,bits", [(torch.int64, 64), (torch.int64, 42),
                                        (torch.int64, 32), (torch.int32, 32),
                                        (torch.int32, 17), (torch.int64, 5),
                                        (torch.int32, 3), (torch.int64, 23)])
def test_bit_widths(dtype, bits):
    # 64/32 bits: the sign bit is set, so negative keys sort as unsigned patterns.
    n = 50_001
    keys = _keys(n, bits, dtype)
    values = torch.randint(-(1 << 31), 1 << 31, (n,), dtype=torch.int32, generator=GEN)
    _check(keys, values)
    _check(keys, values, key_bits=64 if dtype == torch.int64 else 32)


def test_negative_keys_sort_as_unsigned():
    keys = torch.tensor([-1, 0, 5, -(1 << 63), 3, -1], dtype=torch.int64)
    sk, sv = radix_sort(keys, _positions(6))
    assert sk.tolist() == [0, 3, 5, -(1 << 63), -1, -1]
    assert sv.tolist() == [1, 4, 2, 3, 0, 5]
    k32 = torch.tensor([-1, 0, 5, -(1 << 31), 3, -2], dtype=torch.int32)
    sk32, sv32 = radix_sort(k32, _positions(6))
    assert sk32.tolist() == [0, 3, 5, -(1 << 31), -2, -1]
    assert sv32.tolist() == [1, 4, 2, 3, 5, 0]


def test_all_equal_and_stability():
    n = 200_003
    for keys in (torch.full((n,), 7, dtype=torch.int64),
                 torch.randint(0, 16, (n,), generator=GEN),
                 torch.randint(0, 3, (n,), generator=GEN).to(torch.int32)):
        sk, sv = radix_sort(keys, _positions(n))
        assert torch.all(sk[1:] >= sk[:-1])
        same = sk[1:] == sk[:-1]
        assert torch.all(sv[1:][same] > sv[:-1][same]), "equal keys lost their input order"
        _check(keys, _positions(n))


def test_non_contiguous_inputs_are_copied():
    keys = _keys(20_000, 40)[::2]
    values = torch.arange(20_000, dtype=torch.int32)[1::2]
    assert not keys.is_contiguous()
    _check(keys, values)


def test_deterministic_and_matches_reference():
    n = 300_007
    keys = _keys(n, 42)
    keys[::5] = keys[7]  # many duplicates
    values = torch.randint(0, 1 << 31, (n,), dtype=torch.int32, generator=GEN)
    a = radix_sort(keys, values)
    b = radix_sort(keys, values)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    r = radix_sort_ref(keys, values)
    assert torch.equal(a[0], r[0]) and torch.equal(a[1], r[1])
    for dtype, bits in ((torch.int64, 64), (torch.int32, 32), (torch.int32, 9)):
        k = _keys(10_001, bits, dtype)
        ours, ref = radix_sort(k, values[:10_001], bits), radix_sort_ref(k, values[:10_001], bits)
        assert torch.equal(ours[0], ref[0]) and torch.equal(ours[1], ref[1])
    assert radix_sort_ref(keys[:0], values[:0])[0].numel() == 0


def test_zero_keys_and_zero_bits():
    keys = torch.zeros(1000, dtype=torch.int64)
    sk, sv = radix_sort(keys, _positions(1000))
    assert torch.equal(sv, _positions(1000))
    sk, sv = radix_sort(keys, _positions(1000), key_bits=0)
    assert torch.equal(sv, _positions(1000))


# -- buffer level -----------------------------------------------------------------------

@pytest.mark.parametrize("key_bits", [11, 22, 33])
def test_sort_pairs_in_place_and_masking(key_bits):
    """In-place mode returns whichever pair holds the result; bits above key_bits are
    ignored for the order but carried along."""
    rt = get_runtime()
    n = 70_001
    keys = _keys(n, 60)
    vals = _positions(n)
    kc, vc = keys.clone(), vals.clone()
    out_k = np.empty(n, np.int64)
    out_v = np.empty(n, np.int32)
    with Transfer(rt) as tr:
        rk, rv = sort_pairs(tr, tr.output(kc), tr.output(vc), n, key_bits, key64=True)
        cl.enqueue_copy(rt.queue, out_k, rk)
        cl.enqueue_copy(rt.queue, out_v, rv)
    order = np.argsort(_unsigned(keys) & np.uint64((1 << key_bits) - 1), kind="stable")
    np.testing.assert_array_equal(out_v, order.astype(np.int32))
    np.testing.assert_array_equal(out_k, keys.numpy()[order])


def test_gpu_shaped_launches_on_this_device(monkeypatch):
    """The launch shapes chosen for non-CPU devices (radix 2^8, many blocks, scan
    work-groups of 256 with barriers) give the same results on this device."""
    rt = get_runtime()
    monkeypatch.setattr(rt, "is_cpu", False)
    monkeypatch.setattr(scan_mod, "_CONFIGS", {})
    n = 100_003
    keys = _keys(n, 42)
    _check(keys, _positions(n))
    _check(_keys(5000, 32, torch.int32), _positions(5000))
    for m in (0, 1, 5000, 300_001):
        t = torch.randint(-100, 100, (m,), dtype=torch.int32, generator=GEN)
        assert torch.equal(exclusive_scan_tensor(t), _cumsum_excl(t))


def test_cpu_shape_with_separate_scan(monkeypatch):
    """Many compute units give more blocks than the scatter scans by itself: the separate
    scan launch must give the same result."""
    monkeypatch.setattr(sort_mod, "_SCAN_IN_SCATTER_MAX", 0)
    _check(_keys(100_003, 42), _positions(100_003))
    _check(_keys(3, 20, torch.int32), _positions(3))


# -- the CPU plans: split (top digit, then buckets) and plain LSD ------------------------

def test_cpu_plan_is_split_and_layout_says_so():
    rt = get_runtime()
    lay = sort_mod.layout(1 << 20, 42, rt)
    assert lay["scheme"].startswith("split")
    assert (lay["radix_bits"], lay["buckets"], lay["bucket_passes"]) == (11, 2048, 4)
    mid = sort_mod.layout(100_000, 42, rt)  # buckets of >= 256 pairs: an 8-bit split
    assert (mid["radix_bits"], mid["bucket_passes"]) == (8, 5)
    for n, bits in ((1 << 20, 9), (1000, 42)):  # one digit, or too few pairs: plain LSD
        assert sort_mod.layout(n, bits, rt)["scheme"].startswith("LSD")
    assert sort_mod.layout(1 << 20, 42, rt, split=False)["scheme"].startswith("LSD")


@pytest.mark.parametrize("split", [True, False])
@pytest.mark.parametrize("n,bits,dtype", [(1, 42, torch.int64), (2047, 42, torch.int64),
                                          (262_147, 42, torch.int64), (99_991, 12, torch.int64),
                                          (30_001, 64, torch.int64), (30_001, 19, torch.int32),
                                          (30_001, 32, torch.int32)])
def test_split_and_lsd_plans(monkeypatch, split, n, bits, dtype):
    """Both CPU plans, odd sizes, keys using exactly ``bits`` bits (12: one bucket pass of
    1 bit; 64: seven of 8 bits; 42: four, an even count; 19 on 32-bit keys: one)."""
    monkeypatch.setattr(sort_mod, "_SPLIT", split)
    monkeypatch.setattr(sort_mod, "_MIN_SPLIT_N", 2)  # small sizes by the split plan too
    monkeypatch.setattr(sort_mod, "_MIN_BUCKET", 1)
    values = torch.randint(-(1 << 31), 1 << 31, (n,), dtype=torch.int32, generator=GEN)
    _check(_keys(n, bits, dtype), values)
    _check(_keys(n, bits, dtype), values, key_bits=64 if dtype == torch.int64 else 32)


@pytest.mark.parametrize("split", [True, False])
def test_skewed_and_constant_fields(monkeypatch, split):
    """Buckets of every size: one holding most pairs (top digit constant), buckets whose low
    bits are constant (every bucket pass skipped), all-equal keys, a few distinct keys, and
    keys whose only varying bits are the top digit's (bucket passes all trivial)."""
    monkeypatch.setattr(sort_mod, "_SPLIT", split)
    n = 120_007
    rng = np.random.default_rng(5)
    low = rng.integers(0, 1 << 31, size=n, dtype=np.int64)
    top = np.where(rng.random(n) < 0.9, 5, rng.integers(0, 1 << 11, size=n)).astype(np.int64)
    cases = [torch.from_numpy(top << 31 | low),           # one bucket with 90 % of the pairs
             torch.from_numpy(top << 31 | 12345),          # low bits constant
             torch.from_numpy(rng.integers(0, 2048, size=n, dtype=np.int64) << 31),
             torch.full((n,), (1 << 41) + 7, dtype=torch.int64),
             torch.from_numpy(rng.integers(0, 3, size=n, dtype=np.int64) * (1 << 40) + 9)]
    for keys in cases:
        _check(keys, _positions(n))
        _check(keys, _positions(n), key_bits=42)


def test_split_in_place_mode():
    """sort_pairs without out buffers by the split plan: the result is in the scratch pair it
    returns, the inputs are ping-pong space."""
    rt = get_runtime()
    n = 50_003
    keys = _keys(n, 42)
    kc, vc = keys.clone(), _positions(n)
    out_k = np.empty(n, np.int64)
    out_v = np.empty(n, np.int32)
    with Transfer(rt) as tr:
        rk, rv = sort_pairs(tr, tr.output(kc), tr.output(vc), n, 42, key64=True)
        cl.enqueue_copy(rt.queue, out_k, rk)
        cl.enqueue_copy(rt.queue, out_v, rv)
    order = np.argsort(_unsigned(keys), kind="stable")
    np.testing.assert_array_equal(out_v, order.astype(np.int32))
    np.testing.assert_array_equal(out_k, keys.numpy()[order])


# -- scan ------------------------------------------------------------------------------

def _cumsum_excl(t: torch.Tensor) -> torch.Tensor:
    c = torch.cumsum(t.to(torch.int64), 0) - t.to(torch.int64)
    return ((c + (1 << 31)) % (1 << 32) - (1 << 31)).to(torch.int32)  # int32 wrap-around


@pytest.mark.parametrize("n", [0, 1, 2, 1001, 65536, 65537, 2_000_003])
def test_scan_matches_cumsum(n):
    t = torch.randint(-1000, 1000, (n,), dtype=torch.int32, generator=GEN)
    assert torch.equal(exclusive_scan_tensor(t), _cumsum_excl(t))


def test_scan_wraps_and_total_in_place():
    rt = get_runtime()
    n = 500_001
    t = torch.randint(0, 1 << 30, (n,), dtype=torch.int32, generator=GEN)
    assert torch.equal(exclusive_scan_tensor(t), _cumsum_excl(t))  # wraps past 2**31
    small = torch.randint(0, 100, (n,), dtype=torch.int32, generator=GEN)
    buf = small.clone()
    with Transfer(rt) as tr:
        b = tr.output(buf)
        total = exclusive_scan_total(tr, b, b, n)  # in place
        exclusive_scan(tr, b, b, 0)  # n == 0 enqueues nothing
    assert total == int(small.sum())
    assert torch.equal(buf, _cumsum_excl(small))


# -- bad input ---------------------------------------------------------------------------

K = torch.arange(10, dtype=torch.int64)
V = torch.arange(10, dtype=torch.int32)


@pytest.mark.parametrize("fn", [radix_sort, radix_sort_ref])
@pytest.mark.parametrize("args,match", [
    (([1, 2], V), "keys must be a torch.Tensor"),
    ((K, [1, 2]), "values must be a torch.Tensor"),
    ((K.float(), V), "keys must be int32 or int64"),
    ((K.to(torch.int16), V), "keys must be int32 or int64"),
    ((K, V.long()), "values must be int32"),
    ((torch.empty(10, dtype=torch.int64, device="meta"), V), "keys is a meta tensor"),
    ((K, torch.empty(10, dtype=torch.int32, device="meta")), "values is a meta tensor"),
    ((K.view(2, 5), V.view(2, 5)), "keys must be 1-D"),
    ((K, V[:9]), "values must have the shape of keys"),
    ((K, V, -1), "key_bits must be in"),
    ((K, V, 65), "key_bits must be in"),
    ((K.int(), V, 33), "key_bits must be in"),
    ((K, V, 2.0), "key_bits must be an int"),
    ((K, V, True), "key_bits must be an int"),
    ((K, V, 3), "key_bits=3 is too small"),
    ((K - 20, V, 63), "key_bits=63 is too small"),
])
def test_bad_input(fn, args, match):
    with pytest.raises(ValueError, match=match):
        fn(*args)


@pytest.mark.parametrize("arg,match", [
    ([1, 2], "t must be a torch.Tensor"),
    (torch.zeros(3, dtype=torch.int64), "t must be int32"),
    (torch.zeros(3, dtype=torch.int32, device="meta"), "t must be a CPU tensor"),
    (torch.zeros(2, 2, dtype=torch.int32), "t must be 1-D"),
])
def test_scan_bad_input(arg, match):
    with pytest.raises(ValueError, match=match):
        exclusive_scan_tensor(arg)


def test_buffer_level_bad_input():
    rt = get_runtime()
    with Transfer(rt) as tr:
        with pytest.raises(ValueError, match="key_bits"):
            sort_pairs(tr, rt.dummy, rt.dummy, 1, 33, key64=False)
        with pytest.raises(ValueError, match="out_keys and out_vals"):
            sort_pairs(tr, rt.dummy, rt.dummy, 1, 8, key64=False, out_keys=rt.dummy)
        with pytest.raises(ValueError, match="n must be"):
            exclusive_scan(tr, rt.dummy, rt.dummy, -1)
