"""Numerical stability under load: render and back-propagate large general scenes (OpenCL).

    python bench/stress.py               # Gaussians 10k..2M at 512, sizes 256..2048 at 200k
    python bench/stress.py --quick       # 10k and 50k Gaussians at 256 and 512 (< 1 min)
    python bench/stress.py --json out.json --budget 300

Scenes: bench/scenes.py general_scene (anisotropic, SH-3, random opacities filling the
view), rendered with gavatar_cl.rendering.rasterize_gaussians(backend="opencl") and
back-propagated from loss = sum(image^2) into every input (means3D, the screen-space
means2D, scales, rotations, opacities, SH). Each (N, size) runs in its own process, so
its peak memory (max RSS, resource.getrusage) is its own. Times are wall medians of
``--repeat`` runs after one warm-up forward+backward. Every run's image and every
gradient are checked for non-finite values: any makes the benchmark print a FAIL line
and exit 1.

Grid (default): an N sweep at 512x512 (10k, 50k, 200k, 1M, 2M) and a size sweep at 200k
(256, 512, 1024, 2048), then the 2M x 1024 and 2M x 2048 corners. A combination whose
predicted time (the largest smaller one's, scaled linearly in N x pixels) would pass the
``--budget``, or whose predicted intersections or memory would pass the renderer's limit
or the machine's available memory, is skipped and listed as such; a worker that dies
(e.g. the out-of-memory killer) is listed as an error and fails the run. Linearity: time
per Gaussian (N sweep) and per pixel (size sweep); the knee is the first size where that
grows by more than 1.5x over the previous.
"""

from __future__ import annotations

import os
import resource
import sys
import time
from pathlib import Path

import torch
from common import (
    BenchParser,
    WorkerError,
    command,
    environment,
    median,
    print_environment,
    serve,
    spawn,
    write_json,
)
from scenes import general_scene
from tables import STRESS

from gavatar_cl.rendering import rasterize_gaussians

KNEE = 1.5
MIB = 1 << 20
MEM_FRACTION = 0.6   # skip a combination predicted to need more of the available memory
MAX_ISECT = 1 << 27  # RasterSettings.max_intersections' default: the renderer refuses more
GRAD_INPUTS = ("means3D", "means2D", "scales", "rotations", "opacities", "shs")


def _inputs(scene: dict) -> dict:
    out = {k: (v.clone().requires_grad_() if isinstance(v, torch.Tensor) else v)
           for k, v in scene.items()}
    out["means2D"] = torch.zeros(scene["means3D"].shape[0], 3, requires_grad=True)
    return out


def _render(sc: dict, settings):
    img, _, extras = rasterize_gaussians(
        sc["means3D"], sc["means2D"], sc["opacities"], sc["shs"], sc["colors_precomp"],
        sc["scales"], sc["rotations"], sc["cov3D_precomp"], settings, backend="opencl")
    return img, extras["num_intersections"]


def _nonfinite(t: torch.Tensor | None) -> int:
    return 0 if t is None else int((~torch.isfinite(t)).sum())


def worker(n: int, size: int, repeat: int) -> dict:
    scene = general_scene(n=n, size=size)
    settings = scene.pop("settings")
    fwd, fwdbwd = [], []
    bad: dict[str, int] = {}
    m = 0
    for i in range(1 + 2 * repeat):  # run 0: warm-up forward+backward
        backward = i == 0 or i > repeat
        sc = _inputs(scene)
        t0 = time.perf_counter()
        img, m = _render(sc, settings)
        if backward:
            (img * img).sum().backward()
        t = time.perf_counter() - t0
        if i:
            (fwdbwd if backward else fwd).append(t)
        counts = {"image": _nonfinite(img.detach())}
        if backward:
            counts.update({k: _nonfinite(sc[k].grad) for k in GRAD_INPUTS if sc[k] is not None})
        for k, v in counts.items():
            bad[k] = max(bad.get(k, 0), v)
    ru = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return {"n": n, "size": size, "pixels": size * size, "runs": repeat,
            "forward_ms": 1e3 * median(fwd), "forward_backward_ms": 1e3 * median(fwdbwd),
            "num_intersections": int(m), "peak_rss_mb": ru / 1024,
            "nonfinite": bad, "nonfinite_total": sum(bad.values())}


def _spawn(n: int, size: int, repeat: int) -> dict:
    """The worker's result, or ``{"error": ...}`` if it failed (a negative return code is
    the signal that killed it: -9 is usually the kernel's out-of-memory killer)."""
    try:
        return spawn(__file__, f"n={n} size={size}", n=n, size=size, repeat=repeat)
    except WorkerError as exc:
        return {"n": n, "size": size, "returncode": exc.returncode, "error": exc.last_line}


def _available_mb() -> float:
    """MemAvailable of /proc/meminfo (Linux), else physical memory, in MiB."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / MIB


def _grid(quick: bool) -> list[tuple[str, int, int]]:
    """(sweep, n, size) in the order run; a point in two sweeps is run once."""
    if quick:
        return [("n@256", 10_000, 256), ("n@256", 50_000, 256),
                ("n@512", 10_000, 512), ("n@512", 50_000, 512),
                ("size@50k", 50_000, 256), ("size@50k", 50_000, 512)]
    g = [("n@512", n, 512) for n in (10_000, 50_000, 200_000, 1_000_000, 2_000_000)]
    g += [("size@200k", 200_000, s) for s in (256, 512, 1024, 2048)]
    g += [("corner", 2_000_000, 1024), ("corner", 2_000_000, 2048)]
    return g


def _predict(done: list[dict], n: int, size: int) -> dict | None:
    """Wall seconds, intersections and memory of a worker, from the largest measured point
    below it: time scaled linearly in N x pixels (its startup included; an upper bound
    while the cost grows sublinearly); intersections and the memory above the smallest
    run's scaled linearly in N and, in pixels, by the growth the size sweep measured
    between the same two sizes (else linearly)."""
    below = [r for r in done if r["n"] <= n and r["size"] <= size]
    if not below:
        return None
    r = max(below, key=lambda r: (r["n"] * r["size"] ** 2, r["n"]))
    px = (size / r["size"]) ** 2
    base = min(x["peak_rss_mb"] for x in done)
    g_isect = g_rss = px
    if size != r["size"]:
        by_n: dict[int, dict] = {}
        for x in done:
            by_n.setdefault(x["n"], {})[x["size"]] = x
        for sizes in by_n.values():
            if r["size"] in sizes and size in sizes:
                a, b = sizes[r["size"]], sizes[size]
                g_isect = b["num_intersections"] / a["num_intersections"]
                g_rss = max(1.0, (b["peak_rss_mb"] - base) / max(a["peak_rss_mb"] - base, 1))
                break
    fn = n / r["n"]
    return {"wall_s": r["wall_s"] * fn * px, "isects": r["num_intersections"] * fn * g_isect,
            "rss_mb": base + (r["peak_rss_mb"] - base) * fn * g_rss}


def _knees(results: list[dict], quick: bool) -> dict:
    """Per sweep: time per unit (Gaussian or pixel) of forward+backward, and the knee."""
    out = {}
    sweeps: dict[str, list[dict]] = {}
    for r in results:
        for s in r["sweeps"]:
            sweeps.setdefault(s, []).append(r)
    for s, rs in sweeps.items():
        if s == "corner" or len(rs) < 2:
            continue
        unit = "gaussian" if s.startswith("n@") else "pixel"
        key = "n" if unit == "gaussian" else "pixels"
        rs = sorted(rs, key=lambda r: r[key])
        per = [(r[key], r["forward_backward_ms"] / r[key], r["forward_ms"] / r[key]) for r in rs]
        knee = None
        for (_, a, _), (x, b, _) in zip(per, per[1:], strict=False):
            if b > KNEE * a:
                knee = x
                break
        steps = [f"{x}: {1e6 * t:.3g} ns" for x, t, _ in per]
        if knee is None:
            text = (f"{s}: no knee -- forward+backward time per {unit} never grows by more "
                    f"than {KNEE}x from one size to the next ({', '.join(steps)}); the cost "
                    "grows at most linearly over this range")
        else:
            text = (f"{s}: knee at {key}={knee} -- the first size where forward+backward time "
                    f"per {unit} grows by more than {KNEE}x over the previous "
                    f"({', '.join(steps)}); the cost stops growing linearly there")
        out[s] = {"unit": unit, "per_unit_ns": {str(x): 1e6 * t for x, t, _ in per},
                  "forward_per_unit_ns": {str(x): 1e6 * f for x, _, f in per},
                  "knee": knee, "statement": text}
    return out


def main(argv=None) -> int:
    p = BenchParser(__doc__, "stress", "10k/50k Gaussians at 256/512", workers=True)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--budget", type=float, default=None,
                   help="seconds for the whole grid; combinations predicted past it are skipped "
                        "(default 540, 50 with --quick)")
    args = p.parse_args(argv)
    if args.worker:
        return serve(args.worker, worker)
    if args.quick:
        args.repeat = 2
    if args.budget is None:
        args.budget = 50.0 if args.quick else 540.0
    env = environment()
    print_environment(env)
    print(f"general scene (SH-3, anisotropic), forward and forward+backward, median of "
          f"{args.repeat} after a warm-up; budget {args.budget:.0f} s")
    t_start = time.perf_counter()
    results: list[dict] = []
    skipped: list[dict] = []
    errors: list[dict] = []
    for sweep, n, size in _grid(args.quick):
        prev = next((r for r in results if r["n"] == n and r["size"] == size), None)
        if prev is not None:
            prev["sweeps"].append(sweep)
            continue
        left = args.budget - (time.perf_counter() - t_start)
        pred = _predict(results, n, size)
        reason = None
        if pred is not None:
            avail = _available_mb()
            if pred["wall_s"] > left:
                reason = f"predicted {pred['wall_s']:.0f} s > {left:.0f} s of budget left"
            elif pred["isects"] > MAX_ISECT:
                reason = (f"predicted {pred['isects']:.3g} intersections > the renderer's "
                          f"max_intersections {MAX_ISECT}")
            elif pred["rss_mb"] > MEM_FRACTION * avail:
                reason = (f"predicted {pred['rss_mb']:.0f} MB > {MEM_FRACTION:.0%} of the "
                          f"{avail:.0f} MB available")
        if reason:
            print(f"  skip n={n} size={size}: {reason}", flush=True)
            skipped.append({"n": n, "size": size, "sweep": sweep, "prediction": pred,
                            "reason": reason})
            continue
        print(f"  running n={n} size={size} ...", flush=True)
        t0 = time.perf_counter()
        r = _spawn(n, size, args.repeat)
        r["wall_s"] = time.perf_counter() - t0
        if "error" in r:
            print(f"  ERROR n={n} size={size}: worker exited {r['returncode']}: {r['error']}",
                  flush=True)
            errors.append(r)
            continue
        r["sweeps"] = [sweep]
        results.append(r)
    print(STRESS.text({"results": results, "skipped": skipped}))
    knees = _knees(results, args.quick)
    for k in knees.values():
        print(k["statement"])
    bad = [r for r in results if r["nonfinite_total"]]
    for r in bad:
        print(f"FAIL: n={r['n']} size={r['size']}: non-finite values {r['nonfinite']}")
    if not bad:
        print(f"non-finite values: 0 in every image and gradient of {len(results)} scenes")
    for r in errors:
        print(f"FAIL: n={r['n']} size={r['size']}: the worker failed (exit {r['returncode']})")
    out = write_json(args.json, {
        "benchmark": "stress", "command": command("stress.py", argv), "environment": env,
        "repeat": args.repeat, "budget_s": args.budget,
        "results": results, "skipped": skipped, "errors": errors, "linearity": knees,
        "knee_factor": KNEE, "nonfinite_total": sum(r["nonfinite_total"] for r in results),
        "passed": not bad and not errors, "wall_s": time.perf_counter() - t_start})
    print(f"wrote {out}")
    return 1 if bad or errors else 0


if __name__ == "__main__":
    sys.exit(main())
