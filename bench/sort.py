"""Benchmark: our OpenCL radix sort vs torch.sort + gather vs pyopencl's RadixSort.

    python bench/sort.py                 # 1M and 4M pairs, 42-bit keys
    python bench/sort.py --quick         # tiny run (smoke test)
    python bench/sort.py --n 2000000 --bits 48 --repeat 21 --json /tmp/sort.json

All sort the same random (int64 key, int32 value) pairs; each is warmed up (which also
builds its kernels), then timed in ``--repeat`` interleaved rounds and the median reported
(and the best run), size by size. Ours and torch are timed end to end from CPU tensors to
sorted CPU tensors, both into fresh tensors (radix_sort; torch.sort + values[indices]) and
both into reused ones (sort_pairs with out buffers; torch.sort(out=) + index_select(out=)):
on this VM first-touch page faults are a large part of a sort, so each ratio compares like
with like (``vs``). Our sort is also timed by its plain LSD plan (what the split plan gains)
and sorting all 64 key bits (what sorting only the used bits saves); pyopencl's RadixSort
(first size only) on arrays already on the device (its upload is not counted, which
favours it). Each result is checked against torch's stable sort. The layout that ran
(``ops.sort.layout``) is printed and stored per size.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import torch
from common import BenchParser, environment, median, print_environment, time_calls, write_json
from tables import SORT, sort_layout_text

from gavatar_cl.cl.bridge import Transfer
from gavatar_cl.cl.device import get_runtime
from gavatar_cl.ops.sort import layout, radix_sort, sort_pairs


def make_pairs(n: int, bits: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` random keys below ``2**bits`` (as int64 bit patterns) and random int32 values."""
    rng = np.random.default_rng(seed)
    raw = rng.integers(0, 1 << 63, size=n, dtype=np.uint64) * np.uint64(2)
    raw += rng.integers(0, 2, size=n, dtype=np.uint64)
    if bits < 64:
        raw &= np.uint64((1 << bits) - 1)
    # torch's own allocations (64-byte aligned, as a torch user's tensors are): numpy's are
    # 16-byte aligned, which cl/bridge.py copies instead of wrapping in place.
    keys = torch.empty(n, dtype=torch.int64)
    keys.numpy()[:] = raw.view(np.int64)
    values = torch.empty(n, dtype=torch.int32)
    values.numpy()[:] = rng.integers(-(1 << 31), 1 << 31, size=n, dtype=np.int32)
    return keys, values


def torch_sort(keys: torch.Tensor, values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The baseline: torch's stable sort of int64 keys, then gather the values."""
    if int(keys.min()) < 0:  # keys with bit 63 set: compare as unsigned
        order = torch.sort(keys ^ torch.iinfo(torch.int64).min, stable=True).indices
        return keys[order], values[order]
    sk, order = torch.sort(keys, stable=True)
    return sk, values[order]


def sort_into(rt, keys: torch.Tensor, values: torch.Tensor, bits: int,
              out: tuple[torch.Tensor, torch.Tensor] | None,
              split: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Our buffer-level sort writing into ``out`` (no allocation), or into fresh tensors as
    radix_sort does when ``out`` is None; ``split`` as for sort_pairs."""
    if out is None:
        out = (torch.empty_like(keys), torch.empty_like(values))
    with Transfer(rt) as tr:
        sort_pairs(tr, tr.input(keys), tr.input(values), keys.numel(), bits, key64=True,
                   out_keys=tr.output(out[0]), out_vals=tr.output(out[1]), split=split)
    return out


def pyopencl_sorter(rt, bits: int):
    """A callable running pyopencl.algorithm.RadixSort on device-resident copies, or the
    reason it cannot run."""
    try:
        import pyopencl.array as cl_array
        from pyopencl.algorithm import RadixSort
    except ImportError as exc:  # pyopencl's scan needs Mako
        return None, f"pyopencl.algorithm unavailable: {exc}"
    sorter = RadixSort(rt.context, "ulong *keys, uint *vals", key_expr="keys[i]",
                       sort_arg_names=["keys", "vals"], key_dtype=np.uint64)

    def prepare(keys: torch.Tensor, values: torch.Tensor):
        dk = cl_array.to_device(rt.queue, keys.numpy().view(np.uint64))
        dv = cl_array.to_device(rt.queue, values.numpy().view(np.uint32))

        def run():
            (sk, sv), _ = sorter(dk, dv, key_bits=bits, queue=rt.queue)
            rt.queue.finish()
            return sk, sv

        return run

    return prepare, f"RadixSort(bits_at_a_time={sorter.bits})"


def torch_sort_into(keys: torch.Tensor, values: torch.Tensor, out: tuple) -> tuple:
    """The baseline with ``out=``: sorted keys, indices and gathered values into reused
    tensors (what our reused-output row does), so neither side faults in fresh pages."""
    sk, idx, sv, flipped = out
    if int(keys.min()) < 0:
        torch.bitwise_xor(keys, torch.iinfo(torch.int64).min, out=flipped)
        torch.sort(flipped, stable=True, out=(sk, idx))
        torch.index_select(keys, 0, idx, out=sk)
    else:
        torch.sort(keys, stable=True, out=(sk, idx))
    torch.index_select(values, 0, idx, out=sv)
    return sk, sv


def size_label(n: int) -> str:
    return f"{n >> 20}M" if n >= 1 << 20 and n % (1 << 20) == 0 else str(n)


def bench_size(rt, n: int, bits: int, repeat: int, with_pyopencl: bool) -> tuple[dict, dict]:
    """Results rows (named with the size) and the layout that ran, for ``n`` pairs."""
    keys, values = make_pairs(n, bits)
    reused = (torch.empty_like(keys), torch.empty_like(values))
    reused_torch = (torch.empty_like(keys), torch.empty_like(keys), torch.empty_like(values),
                    torch.empty_like(keys))
    lay = layout(n, bits, rt)
    lsd = layout(n, bits, rt, split=False)
    print(f"n={n}, key bits={bits}, median of {repeat}")
    print(f"our layout: {sort_layout_text(lay)}")
    tag = size_label(n)
    t_fresh, t_out = f"{tag} torch.sort+gather", f"{tag} torch.sort+gather (out=)"
    fns = {
        t_fresh: lambda: torch_sort(keys, values),
        t_out: lambda: torch_sort_into(keys, values, reused_torch),
        f"{tag} ours ({bits} bits)": lambda: radix_sort(keys, values, key_bits=bits),
        f"{tag} ours ({bits} bits, reused out)": lambda: sort_into(rt, keys, values, bits,
                                                                   reused),
        f"{tag} ours ({bits} bits, LSD plan)": lambda: sort_into(rt, keys, values, bits, None,
                                                                 split=False),
        f"{tag} ours (64 bits)": lambda: radix_sort(keys, values, key_bits=64),
    }
    baseline = {name: t_out if "reused" in name or name == t_out else t_fresh for name in fns}
    notes = {
        t_fresh: "torch.sort(int64, stable=True), then values[indices]: fresh outputs",
        t_out: "the same with out= into reused tensors",
        f"{tag} ours ({bits} bits, reused out)": "sort_pairs into the same output tensors "
        "every time, as the rasterizer's pooled buffers are: no fresh pages to fault in; "
        "ratio vs torch with out=",
        f"{tag} ours ({bits} bits, LSD plan)": f"the plain LSD plan forced (split=False, fresh "
        f"outputs): {sort_layout_text(lsd)}",
    }
    times, outs = time_calls(fns, repeat, warmup=2)
    if with_pyopencl:
        prepare, note = pyopencl_sorter(rt, bits)
        name = f"{tag} pyopencl RadixSort"
        if prepare is not None:
            # Its default 2 bits per pass makes it ~20x slower: fewer rounds keep it short.
            t, o = time_calls({name: prepare(keys, values)}, max(1, min(repeat, 5)), 1)
            times.update(t)
            sk, sv = o[name]
            outs[name] = (sk.get().view(np.int64), sv.get().view(np.int32))
            notes[name] = note + ", input already on the device"
            baseline[name] = t_fresh

    ref_k, ref_v = outs[t_fresh]
    results: dict[str, dict] = {}
    for name, ts in times.items():
        sk = torch.as_tensor(np.asarray(outs[name][0])).view(torch.int64)
        sv = torch.as_tensor(np.asarray(outs[name][1])).view(torch.int32)
        med = median(ts)
        results[name] = {
            "n": n,
            "median_s": med,
            "min_s": min(ts),
            "runs": len(ts),
            "mkeys_per_s": n / med / 1e6,
            "best_mkeys_per_s": n / min(ts) / 1e6,
            "vs": baseline[name],
            "ratio_vs_torch": median(times[baseline[name]]) / med,
            "correct": bool(torch.equal(sk, ref_k) and torch.equal(sv, ref_v)),
        }
        if name in notes:
            results[name]["note"] = notes[name]
    if with_pyopencl and prepare is None:
        results[f"{tag} pyopencl RadixSort"] = {"skipped": note}
    return results, lay


def bench(sizes: list[int], bits: int, repeat: int) -> dict:
    rt = get_runtime()
    env = environment()
    print_environment(env)
    results: dict[str, dict] = {}
    layouts: dict[str, dict] = {}
    for i, n in enumerate(sizes):
        res, lay = bench_size(rt, n, bits, repeat, with_pyopencl=i == 0)
        results.update(res)
        layouts[str(n)] = lay
    data = {
        "device": env["opencl_device"],
        "torch": env["torch"],
        "torch_threads": env["torch_threads"],
        "load_average": list(os.getloadavg()),
        "n": sizes[0],
        "sizes": sizes,
        "bits": bits,
        "repeat": repeat,
        "layout": layouts[str(sizes[0])],
        "layouts": layouts,
        "results": results,
    }
    print(SORT.text(data))
    print(f"load average {' '.join(f'{x:.2f}' for x in data['load_average'])}")
    return data


def main(argv: list[str] | None = None) -> int:
    p = BenchParser(__doc__, "sort", "tiny run (n=10000, 3 repeats)")
    p.add_argument("--n", type=int, nargs="+", default=[1 << 20, 1 << 22],
                   help="pairs to sort, one or more sizes (default 2**20 and 2**22)")
    p.add_argument("--bits", type=int, default=42, help="bits used by the keys (1..64)")
    p.add_argument("--repeat", type=int, default=11, help="timed runs, median reported")
    args = p.parse_args(argv)
    if args.quick:
        args.n, args.repeat = [10_000, 3001], 3
    if not 1 <= args.bits <= 64:
        p.error("--bits must be in 1..64")
    if min(args.n) < 1 or args.repeat < 1:
        p.error("--n and --repeat must be at least 1")
    data = bench(args.n, args.bits, args.repeat)
    write_json(args.json, data)
    print(f"wrote {args.json}")
    ok = all(r.get("correct", True) for r in data["results"].values())
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
