"""Device peak (FMA GFLOP/s, memory GB/s) and each rasterizer kernel's share of it (roofline).

    python bench/peak.py                 # peak + avatar scene, 100k Gaussians, 512x512
    python bench/peak.py --quick         # smaller buffers, 20k Gaussians, few repeats
    python bench/peak.py --json out.json --n 200000 --repeat 21

Peak: kernels/peak.cl. FMA throughput is the best over vector widths (float, float4, float8,
float16) and work-group sizes (from the device's limits) of independent a * b + c chains,
2 flops per FMA. Bandwidth is the best of a copy (bytes read + written) and a read-reduce
(bytes read) over a buffer well beyond the device's reported cache (at least 256 MB, at
most the device's max allocation), in a strided and a per-work-item-chunk layout. Each
figure is the median of ``--repeat`` launches (profiling events) after a warm-up launch.

Kernels: the avatar scene of bench/scenes.py is rendered and back-propagated with the
OpenCL backend; kernel times come from profiling events (gavatar_cl.cl.record, grouped
by the StageTimer's stage names, with the "blend" and "backward" stages split by kernel
name into blend fwd / project bwd / blend bwd). Each group's flops and bytes are
*estimates* from the problem sizes (see MODELS: the formula of each is printed in the
JSON as ``model``); from them: achieved GFLOP/s and GB/s, arithmetic intensity against
the ridge point (peak GFLOP/s / peak GB/s), hence the bound (compute or memory), and the
fraction of the bound's peak achieved. Integer work (binning, scans, sorts) is counted as
operations in the flop column; against a float FMA peak that is a rough yardstick only.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pyopencl as cl
import torch
from common import (
    BenchParser,
    append,
    command,
    environment,
    median,
    medians_ms,
    print_environment,
    stages,
    time_calls,
    write_json,
)
from scenes import avatar_scene
from tables import PEAK

from gavatar_cl.cl import bridge, get_runtime, record
from gavatar_cl.constants import SPLAT_RECORD
from gavatar_cl.ops.sort import _plan

MB = 1 << 20


# -- device peak ---------------------------------------------------------------------------

def _ev_s(ev) -> float:
    ev.wait()
    return (ev.profile.end - ev.profile.start) * 1e-9


def _timed(launch, repeat: int) -> float:
    """Median kernel seconds (profiling events) of ``repeat`` launches after a warm-up one."""
    return median(time_calls({"k": launch}, repeat, seconds=_ev_s)[0]["k"])


def _local_sizes(rt, kernel, wanted=(16, 64, 256)) -> list[int]:
    lim = min(rt.max_work_group_size, kernel.get_work_group_info(
        cl.kernel_work_group_info.WORK_GROUP_SIZE, rt.device))
    sizes = [w for w in wanted if w <= lim]
    return sizes or [int(lim)]


def fma_peak(rt, repeat: int, target_s: float, quick: bool) -> dict:
    """Best FMA throughput over vector widths and local sizes; 2 flops per a * b + c."""
    out = cl.Buffer(rt.context, cl.mem_flags.READ_WRITE, 4 * (1 << 22))
    s = np.float32(0.999)
    variants = []
    for vec, chains in ((1, 16), (4, 8), (8, 8), (16, 8), (16, 16)):
        if quick and (vec in (1, 8) or chains == 16 and vec > 1):
            continue
        k = rt.kernel("peak", "fma_peak", {"VEC": vec, "CHAINS": chains})
        for ls in _local_sizes(rt, k, (16, 64) if quick else (16, 64, 256)):
            # enough groups for every compute unit several times over (GPUs: thousands)
            gs = ls * max(16 * rt.compute_units, 1 if rt.is_cpu else 4096 // ls)
            gs = min(gs, 1 << 22)
            # calibrate iterations so one launch takes about target_s
            iters = 256
            t = _ev_s(k(rt.queue, (gs,), (ls,), np.int32(iters), s, out))
            iters = int(np.clip(iters * target_s / max(t, 1e-6), 256, 1 << 22))
            t = _timed(lambda k=k, gs=gs, ls=ls, iters=iters: k(
                rt.queue, (gs,), (ls,), np.int32(iters), s, out), repeat)
            flops = 2.0 * vec * chains * iters * gs
            variants.append({"vec": vec, "chains": chains, "local": ls, "global": gs,
                             "iters": iters, "ms": 1e3 * t, "gflops": flops / t / 1e9})
    best = max(variants, key=lambda v: v["gflops"])
    return {"gflops": best["gflops"], "best": best, "variants": variants}


def bandwidth_peak(rt, repeat: int, buffer_mb: int | None) -> dict:
    """Best of copy (read + write bytes) and read-reduce (read bytes), two layouts."""
    dev = rt.device
    if buffer_mb is None:
        want = max(256 * MB, 2 * int(dev.global_mem_cache_size))
    else:
        want = buffer_mb * MB
    cap = min(int(dev.max_mem_alloc_size), int(dev.global_mem_size) // 8)
    nbytes = (min(want, cap) // 64) * 64
    n4 = np.uint32(nbytes // 16)
    mf = cl.mem_flags
    a = cl.Buffer(rt.context, mf.READ_WRITE, nbytes)
    b = cl.Buffer(rt.context, mf.READ_WRITE, nbytes)
    out = cl.Buffer(rt.context, mf.READ_WRITE, 4 * (1 << 22))
    for buf in (a, b):  # touch every page before timing
        cl.enqueue_fill_buffer(rt.queue, buf, np.float32(1.0), 0, nbytes)
    rt.queue.finish()
    variants = []
    for layout, kcopy, kread in (("strided", "copy_f4", "read_sum_f4"),
                                 ("chunk", "copy_chunk_f4", "read_sum_chunk_f4")):
        kc, kr = rt.kernel("peak", kcopy), rt.kernel("peak", kread)
        for ls in _local_sizes(rt, kc, (16, 256)):
            if layout == "strided":  # neighbouring items, neighbouring float4s: many items
                gs = ls * max(64 * rt.compute_units, (1 << 20) // ls)
            else:  # one contiguous chunk per item: a few items per compute unit
                gs = ls * 4 * rt.compute_units if rt.is_cpu else ls * 64 * rt.compute_units
            gs = int(min(gs, 1 << 22, max(ls, (int(n4) // ls) * ls)))
            tc = _timed(lambda kc=kc, gs=gs, ls=ls: kc(rt.queue, (gs,), (ls,), n4, a, b),
                        repeat)
            tr = _timed(lambda kr=kr, gs=gs, ls=ls: kr(rt.queue, (gs,), (ls,), n4, a, out),
                        repeat)
            variants.append({"layout": layout, "local": ls, "global": gs,
                             "copy_gbs": 2 * nbytes / tc / 1e9, "read_gbs": nbytes / tr / 1e9,
                             "copy_ms": 1e3 * tc, "read_ms": 1e3 * tr})
    copy = max(v["copy_gbs"] for v in variants)
    read = max(v["read_gbs"] for v in variants)
    return {"gbs": max(copy, read), "copy_gbs": copy, "read_gbs": read,
            "buffer_mb": nbytes / MB, "device_cache_mb": int(dev.global_mem_cache_size) / MB,
            "variants": variants}


# -- the rasterizer's kernels -----------------------------------------------------------------

# Estimated float operations per Gaussian / per pixel-splat pair (counted from the kernels'
# arithmetic, rounded; exp() as ~10 ops, sqrt/div as 1).
F_PROJECT = 160       # view transform, perspective, EWA J W S W^T J^T, conic, eigen radius, rect
F_PROJECT_ANISO = 60  # quaternion -> R, R S S^T R^T
F_PROJECT_SH3 = 140   # direction, 16 basis functions, 48 coefficient FMAs, clamp
F_PAIR_FWD = 30       # d, power (conic quadratic), exp, alpha, T * alpha, 3 colour FMAs, T
F_PAIR_BWD = 55       # the forward's pair recomputed (19), 1 / (1 - alpha) and T (3), dL/dcolour
#                       (7), the colour behind as one dot product (8), dL/dalpha (4), the six
#                       moments of G dL/dalpha (12); 70 before blend_bwd.cl's moments (issue 13)
REC_B = 4 * SPLAT_RECORD.width  # bytes of a packed splat record (64: one cache line)

MODELS = {
    "project": ("project_fwd", "flops = N * (160 [+60 anisotropic] [+140 SH-3]); bytes = "
                "N * (input bytes per Gaussian + 32 out: means2d 8, conic 12, depth 4, radii 4, "
                "tiles 4 [+12 SH rgb])"),
    "bin": ("mark_visible, compact_depth, gather_counts, emit_tiles, tile_ranges (depth-first)",
            "ops = 2 N + 4 V + 10 M; bytes = 16 N + 48 V + 28 M + 8 T"),
    "scan": ("scan_chunk_sums, scan_block, scan_chunk_apply",
             "ops = 2 (N + V); bytes = 12 (N + V) (sums read n, apply reads + writes n)"),
    "sort": ("radix_hist, radix_scatter",
             "ops = 6 n passes; bytes = 20 n passes (hist reads 4n, scatter reads 8n writes "
             "8n) summed over the depth sort (n = V, 31 bits) and the tile sort (n = M, "
             "tile_bits bits); passes from ops/sort._plan"),
    "blend fwd": ("pack_splats, blend_fwd",
                  "flops = 30 Q + 20 N; bytes = N (inputs 36 [+4 opacity] + 64 record) + "
                  "M (4 gid + 64 record read through it) + 20 P + 8 T"),
    "project bwd": ("project_bwd", "flops = 2.5 x the forward's per Gaussian; bytes = N * "
                    "(2 x input bytes + 4 radii + 20 dL/d(means2d, conic) [+12 dL/drgb])"),
    "blend bwd": ("blend_bwd, reduce_slots",
                  "flops = 55 Q + 9 M; bytes = M (4 gid + 64 record + 4 slot + 36 slot grads) + "
                  "24 P + 8 T + reduce: 36 M + 8 N + 36 N"),
}
SIZES_DOC = ("N Gaussians, V visible (tiles > 0), M tile intersections, P pixels, T tiles, "
             "Q pixel-splat pairs = sum of n_contrib (each pixel's walk up to its last "
             "contributor: an upper bound on the pairs the reach-culled blend evaluates)")


def _group(stage: str, kname: str) -> str:
    if stage == "blend":
        return "blend fwd"
    if stage == "backward":
        return "project bwd" if kname.startswith("project") else "blend bwd"
    return stage


class _KernelNames:
    """Records (stage, kernel name, event) of every launch while active: the StageTimer
    keeps stages only; this splits the blend and backward stages by kernel."""

    def __init__(self):
        self.events: list = []
        self._orig = bridge.Transfer.launch
        names = self

        def launch(tr, stage, kernel, gsize, lsize, *args):
            ev = names._orig(tr, stage, kernel, gsize, lsize, *args)
            names.events.append((stage, kernel.function_name, ev))
            return ev

        bridge.Transfer.launch = launch

    def close(self):
        bridge.Transfer.launch = self._orig

    def take(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for stage, kname, ev in self.events:
            g = _group(stage, kname)
            out[g] = out.get(g, 0.0) + _ev_s(ev)
        self.events = []
        return out


def _render(scene, settings):
    st = stages("opencl")
    sc = {k: (v.clone().requires_grad_() if isinstance(v, torch.Tensor) else v)
          for k, v in scene.items()}
    m2d, con, depth, radii, tiles, rgb = st.project(
        sc["means3D"], sc["scales"], sc["rotations"], sc["cov3D_precomp"], sc["shs"], settings)
    binning = st.bin_gaussians(m2d.detach(), radii, depth, tiles, settings)
    colors = rgb if sc["shs"] is not None else sc["colors_precomp"]
    op = sc["opacities"].reshape(-1) if sc["opacities"] is not None else None
    img, _, n_contrib = st.blend(m2d, con, op, colors, settings.bg.to(torch.float32), binning,
                              settings)
    (img * img).sum().backward()
    return tiles, binning, n_contrib


def kernel_roofline(n: int, size: int, repeat: int, peak: dict) -> dict:
    rt = get_runtime()
    scene = avatar_scene(n=n, size=size)
    settings = scene.pop("settings")
    names = _KernelNames()
    times: dict[str, list] = {}
    stage_s: dict[str, list] = {}
    try:
        for i in range(repeat + 1):  # the first run builds kernels and warms the pool
            with record() as rec:
                tiles, binning, n_contrib = _render(scene, settings)
            per = names.take()
            if i:
                append(times, per)
                append(stage_s, rec.totals())
    finally:
        names.close()
    N = n
    V = int(np.count_nonzero(tiles.numpy()))
    M = int(binning.num_intersections)
    P = size * size
    T = settings.num_tiles
    Q = int(n_contrib.to(torch.int64).sum())
    aniso = scene["rotations"] is not None
    sh = scene["shs"] is not None
    in_b = sum(v.numel() * v.element_size() for k, v in scene.items()
               if isinstance(v, torch.Tensor) and k != "opacities")
    in_b = in_b / N
    opac_b = 4 if scene["opacities"] is not None else 0
    f_proj = F_PROJECT + (F_PROJECT_ANISO if aniso else 0) + (F_PROJECT_SH3 if sh else 0)

    def sort_cost(cnt, bits):
        passes = len(_plan(rt, cnt, bits)[1]) if cnt and bits else 0
        return passes, 6.0 * cnt * passes, 20.0 * cnt * passes

    pd, od, bd = sort_cost(V, 31)
    pt, ot, bt = sort_cost(M, settings.tile_bits)
    est = {
        "project": (f_proj * N, N * (in_b + 32 + (12 if sh else 0))),
        "bin": (2 * N + 4 * V + 10 * M, 16 * N + 48 * V + 28 * M + 8 * T),
        "scan": (2 * (N + V), 12 * (N + V)),
        "sort": (od + ot, bd + bt),
        "blend fwd": (F_PAIR_FWD * Q + 20 * N,
                      N * (36 + opac_b + REC_B) + M * (4 + REC_B) + 20 * P + 8 * T),
        "project bwd": (2.5 * f_proj * N, N * (2 * in_b + 4 + 20 + (12 if sh else 0))),
        "blend bwd": (F_PAIR_BWD * Q + 9 * M,
                      M * (4 + REC_B + 4 + 36) + 24 * P + 8 * T + 36 * M + 44 * N),
    }
    gflops_peak, gbs_peak = peak["fma"]["gflops"], peak["bandwidth"]["gbs"]
    ridge = gflops_peak / gbs_peak
    cache_b = int(rt.device.global_mem_cache_size)
    rows = {}
    for name, (flops, nbytes) in est.items():
        if name not in times:
            continue
        t = median(times[name])
        ai = flops / nbytes
        bound = "compute" if ai >= ridge else "memory"
        gf, gb = flops / t / 1e9, nbytes / t / 1e9
        roof = min(gflops_peak, ai * gbs_peak)
        rows[name] = {
            "kernels": MODELS[name][0], "model": MODELS[name][1], "ms": 1e3 * t,
            "flops": flops, "bytes": nbytes, "gflops": gf, "gbs": gb,
            "arithmetic_intensity": ai, "bound": bound,
            "fraction_of_peak_flops": gf / gflops_peak, "fraction_of_peak_bw": gb / gbs_peak,
            "fraction_of_bound": (gf if bound == "compute" else gb)
            / (gflops_peak if bound == "compute" else gbs_peak),
            "fraction_of_roofline": gf / roof,
            # a working set the device's cache holds can beat the DRAM figure (> 100%)
            "fits_in_cache": nbytes < cache_b}
    return {"scene": "avatar", "n": N, "size": size, "repeat": repeat,
            "sizes": {"N": N, "V": V, "M": M, "P": P, "T": T, "Q": Q,
                      "input_bytes_per_gaussian": in_b,
                      "sort_passes": {"depth": pd, "tile": pt},
                      "tile_bits": settings.tile_bits},
            "sizes_doc": SIZES_DOC, "ridge_flops_per_byte": ridge,
            "stage_ms": medians_ms(stage_s),
            "kernels": rows}


def _table(peak: dict, kr: dict) -> str:
    f, b = peak["fma"], peak["bandwidth"]
    fb = f["best"]
    lines = [f"peak FMA: {f['gflops']:.1f} GFLOP/s (float{fb['vec'] if fb['vec'] > 1 else ''}"
             f", {fb['chains']} chains, local {fb['local']})",
             f"peak bandwidth: {b['gbs']:.1f} GB/s (copy {b['copy_gbs']:.1f}, read "
             f"{b['read_gbs']:.1f}; {b['buffer_mb']:.0f} MB buffer)",
             f"ridge point: {kr['ridge_flops_per_byte']:.1f} flop/byte",
             "", f"avatar scene, {kr['n']} Gaussians, {kr['size']}x{kr['size']}: "
             + ", ".join(f"{k}={v}" for k, v in kr["sizes"].items()
                         if k in ("N", "V", "M", "P", "T", "Q"))]
    return "\n".join(lines) + "\n" + PEAK.text(kr)


def main(argv=None) -> int:
    p = BenchParser(__doc__, "peak", "small buffer and scene, few repeats")
    p.add_argument("--n", type=int, default=100_000)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--repeat", type=int, default=11)
    p.add_argument("--buffer-mb", type=int, default=None,
                   help="bandwidth buffer size (default: max(256, 2 x device cache) MB)")
    args = p.parse_args(argv)
    target_s = 0.05
    if args.quick:
        args.n, args.repeat, target_s = 20_000, 3, 0.02
        args.buffer_mb = args.buffer_mb or 256
    env = environment()
    print_environment(env)
    rt = get_runtime()
    t0 = time.perf_counter()
    peak = {"fma": fma_peak(rt, args.repeat, target_s, args.quick),
            "bandwidth": bandwidth_peak(rt, min(args.repeat, 5), args.buffer_mb)}
    kr = kernel_roofline(args.n, args.size, args.repeat, peak)
    print(_table(peak, kr))
    out = write_json(args.json, {
        "benchmark": "peak", "command": command("peak.py", argv), "environment": env,
        "peak": peak, "roofline": kr, "wall_s": time.perf_counter() - t0})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
