"""Skinning benchmark: OpenCL vs the pure-torch reference, forward and forward+backward.

    python bench/skin.py [--quick] [--json PATH] [--points N] [--k K] [--batch B]
                         [--joints J] [--rotations] [--repeats R]

Default problem: 200k points x 9 weights x batch 2 over 104 joints (Anny's rig), points and
joint transforms requiring grad (the avatar's case: Gaussian positions and pose
refinement). Prints the OpenCL device and torch version, median times after a warm-up,
points/s (points x batch per second) per backend, the speed-up and the max error of each
OpenCL result against a float64 reference; writes the same as JSON, atomically.
"""

from __future__ import annotations

import platform
import time

import torch
from common import (
    BenchParser,
    environment,
    median,
    print_environment,
    stages,
    time_calls,
    write_json,
)
from tables import SKIN


def make_problem(n: int, k: int, b: int, j: int, seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    points = torch.randn(n, 3, generator=g, dtype=torch.float64)
    # Distinct joints per point, dominant first (as dense_to_sparse gives them).
    idx = torch.rand(n, j, generator=g).argsort(1)[:, :k].contiguous()
    w = torch.rand(n, k, generator=g, dtype=torch.float64).sort(1, descending=True).values
    w = w / w.sum(1, keepdim=True)
    q = torch.randn(b * j, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    qw, qx, qy, qz = q.unbind(-1)
    r = torch.stack([
        1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy),
        2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx),
        2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy),
    ], -1).view(b, j, 3, 3)
    t = torch.eye(4, dtype=torch.float64).repeat(b, j, 1, 1)
    t[..., :3, :3] = r
    t[..., :3, 3] = torch.randn(b, j, 3, generator=g, dtype=torch.float64)
    rot = torch.randn(n, 4, generator=g, dtype=torch.float64)
    rot = rot / rot.norm(dim=-1, keepdim=True)
    return points.to(dtype), idx, w.to(dtype), t.to(dtype), rot.to(dtype)


def run_once(backend, problem, with_rot, grad_out, backward: bool):
    points, idx, w, t, rot = problem
    p = points.detach().requires_grad_(backward)
    tt = t.detach().requires_grad_(backward)
    r = rot.detach().requires_grad_(backward) if with_rot else None
    out = stages(backend).lbs(p, idx, w, tt, r)
    outs = out if isinstance(out, tuple) else (out,)
    if backward:
        loss = sum((o * g).sum() for o, g in zip(outs, grad_out, strict=True))
        loss.backward()
        grads = (p.grad, tt.grad) + ((r.grad,) if with_rot else ())
        return outs, grads
    return outs, ()


def max_err(a, b) -> float:
    return max(float((x.detach().double() - y.detach().double()).abs().max())
               for x, y in zip(a, b, strict=True))


def main(argv: list[str] | None = None) -> dict:
    ap = BenchParser(__doc__, "skin", "~10 s run: fewer repeats")
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--k", type=int, default=9)
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--joints", type=int, default=104)
    ap.add_argument("--rotations", action="store_true", help="also carry quaternions")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    repeats, warmup = (3, 1) if args.quick else (args.repeats, 2)

    env = environment()
    print_environment(env)
    n, k, b, j = args.points, args.k, args.batch, args.joints
    print(f"problem: {n} points x {k} weights x batch {b}, {j} joints, "
          f"rotations={'yes' if args.rotations else 'no'}")

    problem = make_problem(n, k, b, j)
    problem64 = tuple(x.double() if x.is_floating_point() else x for x in problem)
    g = torch.Generator().manual_seed(1)
    grad_out = (torch.randn(b, n, 3, generator=g),) + (
        (torch.randn(b, n, 4, generator=g),) if args.rotations else ())
    grad_out64 = tuple(x.double() for x in grad_out)

    # Accuracy: OpenCL (float32) and the float32 reference against a float64 reference.
    ref64 = run_once("torch", problem64, args.rotations, grad_out64, True)
    errors = {}
    for name in ("opencl", "torch"):
        outs, grads = run_once(name, problem, args.rotations, grad_out, True)
        errors[name] = {"forward": max_err(outs, ref64[0]), "backward": max_err(grads, ref64[1])}
    scale = {"forward": max(float(o.detach().abs().max()) for o in ref64[0]),
             "backward": max(float(x.abs().max()) for x in ref64[1])}

    results = {}
    for name in ("opencl", "torch"):
        fwd, both = (time_calls({name: lambda name=name, bw=bw: run_once(
            name, problem, args.rotations, grad_out, bw)}, repeats, warmup)[0][name]
            for bw in (False, True))
        f_med, fb_med = median(fwd), median(both)
        results[name] = {
            "forward_s": f_med, "forward_backward_s": fb_med,
            "forward_points_per_s": n * b / f_med,
            "forward_backward_points_per_s": n * b / fb_med,
            "forward_times_s": fwd, "forward_backward_times_s": both,
        }
    speed_f = results["torch"]["forward_s"] / results["opencl"]["forward_s"]
    speed_fb = results["torch"]["forward_backward_s"] / results["opencl"]["forward_backward_s"]

    data = {
        "benchmark": "skin",
        "device": env["opencl_device"],
        "torch": env["torch"],
        "torch_threads": env["torch_threads"],
        "python": env["python"],
        "machine": platform.machine(),
        "problem": {"points": n, "k": k, "batch": b, "joints": j,
                    "rotations": bool(args.rotations), "quick": bool(args.quick),
                    "repeats": repeats, "warmup": warmup},
        "results": results,
        "max_error_vs_float64": errors,
        "magnitude": scale,
        "speedup_forward": speed_f,
        "speedup_forward_backward": speed_fb,
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    print(SKIN.text(data))
    print(f"speed-up OpenCL / reference: forward {speed_f:.1f}x, forward+backward "
          f"{speed_fb:.1f}x (target >= 5x on forward+backward)")
    write_json(args.json, data)
    print(f"wrote {args.json}")
    return data


if __name__ == "__main__":
    main()
