"""Rasterizer FPS: OpenCL against the pure-torch reference, side by side, with error.

    python bench/fps.py                  # both scenes at 512x512, 100k Gaussians
    python bench/fps.py --quick          # small scenes, a few seconds (run by the tests)
    python bench/fps.py --json out.json --scenes avatar --repeat 21

Scenes: (a) "avatar" -- 100k isotropic, opacity-1, RGB Gaussians on a 1.7 m body surface
(the GaussianAvatar setting: fixed opacity, isotropic scale, precomputed colour), and (b)
"general" -- 100k anisotropic, SH-3, random-opacity Gaussians (a 3DGS scene). Each backend
renders in float32: forward, and forward + backward of a fixed loss. Stage times are wall
times of each stage call (they synchronise), medians over ``--repeat`` runs after warm-up;
for OpenCL the kernel times from profiling events are listed too. Error is against the
reference backend in float64. Each (scene, backend) runs in its own process, so its peak
memory (max RSS) is its own. The paper's 35 FPS (RTX 3090, animation) is the reference
line.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, ensure_importable, environment, median, print_environment, write_json  # noqa: E402,I001

ensure_importable()

import torch  # noqa: E402
from scenes import avatar_scene, general_scene  # noqa: E402

PAPER_FPS = 35.0
SCENES = {"avatar": avatar_scene, "general": general_scene}
BACKENDS = ("opencl", "torch")


def _stages(backend):
    from gavatar_cl.rendering import _stages as stages
    return stages(backend)


def _inputs(scene, dtype, requires_grad):
    out = {}
    for k, v in scene.items():
        if isinstance(v, torch.Tensor):
            v = v.to(dtype).clone()
            if requires_grad:
                v.requires_grad_()
        out[k] = v
    return out


def _run_once(backend, scene, settings, backward, times):
    project, bin_gaussians, blend = _stages(backend)
    t0 = time.perf_counter()
    m2d, con, depth, radii, tiles, rgb = project(
        scene["means3D"], scene["scales"], scene["rotations"], scene["cov3D_precomp"],
        scene["shs"], settings)
    t1 = time.perf_counter()
    binning = bin_gaussians(m2d.detach(), radii, depth, tiles, settings)
    t2 = time.perf_counter()
    colors = rgb if scene["shs"] is not None else scene["colors_precomp"]
    op = scene["opacities"].reshape(-1) if scene["opacities"] is not None else None
    img, T, _ = blend(m2d, con, op, colors, settings.bg.to(img_dtype(scene)), binning, settings)
    t3 = time.perf_counter()
    times["project"].append(t1 - t0)
    times["bin+sort"].append(t2 - t1)
    times["blend"].append(t3 - t2)
    if backward:
        loss = (img * img).sum()
        loss.backward()
        times["backward"].append(time.perf_counter() - t3)
    times["total"].append(time.perf_counter() - t0)
    return img.detach(), binning.num_intersections


def img_dtype(scene):
    return scene["means3D"].dtype


def worker(scene_name: str, backend: str, size: int, n: int, repeat: int) -> dict:
    """One (scene, backend) measurement; runs in its own process."""
    from gavatar_cl.cl import record

    scene = SCENES[scene_name](n=n, size=size)
    settings = scene.pop("settings")
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    res = {"scene": scene_name, "backend": backend, "size": size, "n": n}
    for mode, backward in (("forward", False), ("forward_backward", True)):
        reps = repeat if backend == "opencl" else max(1, repeat // 5)
        times = {k: [] for k in ("project", "bin+sort", "blend", "backward", "total")}
        kernel = {}
        for i in range(reps + 1):  # the first run builds kernels / warms caches
            sc = _inputs(scene, torch.float32, backward)
            t = times if i else {k: [] for k in times}
            with record() as rec:
                img, m = _run_once(backend, sc, settings, backward, t)
            if i:
                for k, v in rec.totals().items():
                    kernel.setdefault(k, []).append(v)
        res[mode] = {
            "fps": 1.0 / median(times["total"]),
            "ms": {k: 1e3 * median(v) for k, v in times.items() if v},
            "kernel_ms": {k: 1e3 * median(v) for k, v in kernel.items()},
            "runs": reps,
        }
    res["num_intersections"] = m
    if backend == "opencl":
        res["binning_ms_by_sort_mode"] = _binning_modes(scene, settings, repeat)
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    res["rss_growth_mb"] = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss) / 1024
    ref = _reference_image(scene, settings)
    err = (img.double() - ref).abs()
    mse = float((err ** 2).mean())
    res["error_vs_float64_reference"] = {
        "max_abs": float(err.max()),
        "psnr_db": float("inf") if mse == 0 else 10 * math.log10(1.0 / mse)}
    return res


def _binning_modes(scene, settings, repeat) -> dict:
    """bin+sort wall time with Brush-style depth-first 32-bit keys against graphdeco's 64-bit
    tile|depth keys, interleaved so the machine's noise hits both alike."""
    import dataclasses

    from gavatar_cl.ops.bin import bin_gaussians
    from gavatar_cl.ops.project import project

    sc = _inputs(scene, torch.float32, False)
    m2d, _, depth, radii, tiles, _ = project(sc["means3D"], sc["scales"], sc["rotations"],
                                             sc["cov3D_precomp"], sc["shs"], settings)
    modes = {mode: dataclasses.replace(settings, sort_mode=mode)
             for mode in ("depth_first", "key64")}
    times = {mode: [] for mode in modes}
    for i in range(repeat + 1):
        for mode, s in modes.items():
            t0 = time.perf_counter()
            bin_gaussians(m2d, radii, depth, tiles, s)
            if i:
                times[mode].append(time.perf_counter() - t0)
    return {mode: 1e3 * median(v) for mode, v in times.items()}


def _reference_image(scene, settings):
    sc = _inputs(scene, torch.float64, False)
    with torch.no_grad():
        img, _ = _run_once("torch", sc, settings, False,
                           {k: [] for k in ("project", "bin+sort", "blend", "total")})
    return img


def _spawn(scene, backend, args) -> dict:
    cmd = [sys.executable, __file__, "--worker", scene, backend, "--size", str(args.size),
           "--n", str(args.n), "--repeat", str(args.repeat)]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"worker {scene}/{backend} failed:\n{out.stderr[-4000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _table(results: list[dict]) -> str:
    rows = [f"{'scene':8} {'backend':7} {'fwd FPS':>8} {'f+b FPS':>8} {'project':>8} "
            f"{'bin+sort':>8} {'(sort)':>7} {'blend':>8} {'backward':>9} {'peak MB':>8} "
            f"{'PSNR dB':>8} {'max abs':>9}"]
    for r in results:
        f, fb = r["forward"], r["forward_backward"]
        e = r["error_vs_float64_reference"]
        rows.append(
            f"{r['scene']:8} {r['backend']:7} {f['fps']:8.2f} {fb['fps']:8.2f} "
            f"{f['ms']['project']:8.1f} {f['ms']['bin+sort']:8.1f} {sort_ms(r):>7} "
            f"{f['ms']['blend']:8.1f} {fb['ms']['backward']:9.1f} {r['peak_rss_mb']:8.0f} "
            f"{e['psnr_db']:8.1f} {e['max_abs']:9.2e}")
    return "\n".join(rows) + "\n(ms, wall time per stage; (sort): the sort kernels' share of " \
        "bin+sort, from OpenCL profiling events)"


def sort_ms(r: dict) -> str:
    """The sort kernels' time inside bin+sort (OpenCL only: profiling events)."""
    k = r["forward"].get("kernel_ms", {})
    return f"{k['sort']:.1f}" if "sort" in k else "-"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    p.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--n", type=int, default=100_000)
    p.add_argument("--repeat", type=int, default=11)
    p.add_argument("--quick", action="store_true", help="small scenes, few repeats")
    p.add_argument("--json", default=str(RESULTS / "fps.json"))
    p.add_argument("--worker", nargs=2, metavar=("SCENE", "BACKEND"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.size, args.n, args.repeat = 128, 5000, 3
        if args.json == str(RESULTS / "fps.json"):
            args.json = str(RESULTS / "fps_quick.json")
    if args.worker:
        print(json.dumps(worker(args.worker[0], args.worker[1], args.size, args.n,
                                args.repeat)))
        return 0
    env = environment()
    print_environment(env)
    print(f"{args.n} Gaussians, {args.size}x{args.size}, median of {args.repeat} runs "
          "(torch reference: of a fifth as many)")
    results = []
    for scene in args.scenes:
        for backend in args.backends:
            print(f"  running {scene} / {backend} ...", flush=True)
            results.append(_spawn(scene, backend, args))
    print(_table(results))
    summary = {}
    for scene in args.scenes:
        by = {r["backend"]: r for r in results if r["scene"] == scene}
        if "opencl" in by and "torch" in by:
            summary[scene] = {
                "fwd_speedup_opencl_vs_torch": by["opencl"]["forward"]["fps"]
                / by["torch"]["forward"]["fps"],
                "fwd_bwd_speedup_opencl_vs_torch": by["opencl"]["forward_backward"]["fps"]
                / by["torch"]["forward_backward"]["fps"]}
            s = summary[scene]
            print(f"{scene}: OpenCL is {s['fwd_speedup_opencl_vs_torch']:.1f}x the reference "
                  f"forward, {s['fwd_bwd_speedup_opencl_vs_torch']:.1f}x forward+backward")
        if "opencl" in by:
            fps = by["opencl"]["forward"]["fps"]
            print(f"{scene}: OpenCL forward {fps:.1f} FPS vs the paper's {PAPER_FPS:.0f} FPS "
                  f"(RTX 3090, animation): {fps / PAPER_FPS:.2f}x")
            b = by["opencl"]["binning_ms_by_sort_mode"]
            print(f"{scene}: bin+sort {b['depth_first']:.1f} ms with depth-first 32-bit keys, "
                  f"{b['key64']:.1f} ms with 64-bit tile|depth keys")
    out = write_json(args.json, {"benchmark": "fps", "command": " ".join(
        ["python", "bench/fps.py"] + (argv if argv is not None else sys.argv[1:])),
        "environment": env, "paper_fps": PAPER_FPS, "results": results, "summary": summary})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
