"""Benchmark: the loss phase's D-SSIM term, the fused OpenCL kernel against the torch SSIM.

    python bench/ssim.py                 # batch 1, 3 x 256 x 256 (the demo's training size)
    python bench/ssim.py --quick         # tiny run (smoke test)
    python bench/ssim.py --size 512 --batch 2 --repeat 41 --json /tmp/ssim.json

Both compute ``1 - ssim(pred, gt).mean()`` and its gradient to ``pred`` on the same
images, interleaved over ``--repeat`` rounds after a warm-up (which also builds the
kernels); medians. Forward alone and forward + backward. The "photometric" rows time what
training's loss phase does with the images: the backend's photometric stage (OpenCL: one
pass for the SSIM, the L1 sum and the squared error; torch: its twin), the loss
``0.8 L1 + 0.2 D-SSIM`` and the PSNR read, and with "_forward_backward" the loss's gradient.
The OpenCL results are checked against the torch ones (value, gradient).
"""

from __future__ import annotations

import sys

import torch
from common import (
    BenchParser,
    command,
    environment,
    medians_ms,
    print_environment,
    time_calls,
    write_json,
)
from tables import SSIM

from gavatar_cl.backend import stages
from gavatar_cl.eval.metrics import psnr_from_mse

BACKENDS = ("opencl", "torch")


def _images(batch: int, size: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(batch, 3, size, size, generator=g)
    pred = (gt + 0.05 * torch.randn(batch, 3, size, size, generator=g)).clamp(0, 1)
    return pred, gt


def _call(backend: str, pred, gt, backward: bool):
    x = pred.clone().requires_grad_(backward)
    loss = 1 - stages(backend).ssim(x, gt).mean()
    if backward:
        loss.backward()
    return loss.detach(), x.grad


def _photometric(backend: str, pred, gt, backward: bool):
    """Training's loss phase on the images (train/losses.py, train/loop.py's PSNR)."""
    x = pred.clone().requires_grad_(backward)
    s, l1, se = stages(backend).photometric(x, gt)
    loss = 0.8 * (l1.sum() / x.numel()) + 0.2 * (1 - s.mean())
    float(psnr_from_mse(se / x[0].numel()).mean())
    float(loss.detach())
    if backward:
        loss.backward()
    return loss.detach(), x.grad


def main(argv=None) -> int:
    p = BenchParser(__doc__, "ssim", "tiny images, few repeats")
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--repeat", type=int, default=21)
    args = p.parse_args(argv)
    if args.quick:
        args.size, args.repeat = 64, 3
    env = environment()
    print_environment(env)
    pred, gt = _images(args.batch, args.size)
    results = {}
    for mode, backward, fn in (("forward", False, _call), ("forward_backward", True, _call),
                               ("photometric", False, _photometric),
                               ("photometric_forward_backward", True, _photometric)):
        fns = {be: (lambda be=be, b=backward, f=fn: f(be, pred, gt, b)) for be in BACKENDS}
        times, out = time_calls(fns, args.repeat)
        ms = medians_ms(times)
        results[mode] = {be: {"ms": ms[be]} for be in BACKENDS}
        results[mode]["torch_over_opencl"] = ms["torch"] / ms["opencl"]
        (lo, go), (lt, gt_) = out["opencl"], out["torch"]
        results[mode]["max_abs_diff_loss"] = float((lo - lt).abs())
        if backward:
            results[mode]["max_abs_diff_grad_rel"] = float(
                (go - gt_).abs().max() / gt_.abs().max())
    print(SSIM.text({"results": results}))
    fb = results["forward_backward"]
    print(f"D-SSIM forward+backward at batch {args.batch}, 3x{args.size}x{args.size}: OpenCL "
          f"{fb['opencl']['ms']:.2f} ms, torch {fb['torch']['ms']:.2f} ms: OpenCL takes "
          f"{1 / fb['torch_over_opencl']:.2f}x torch's time")
    ph = results["photometric_forward_backward"]
    print(f"training's photometric loss (L1 + D-SSIM + PSNR) forward+backward: OpenCL "
          f"{ph['opencl']['ms']:.2f} ms, torch {ph['torch']['ms']:.2f} ms")
    ok = (max(r["max_abs_diff_loss"] for r in results.values()) <= 1e-5
          and fb["max_abs_diff_grad_rel"] <= 1e-5 and ph["max_abs_diff_grad_rel"] <= 1e-5)
    data = {"benchmark": "ssim", "command": command("ssim.py", argv), "environment": env,
            "batch": args.batch, "size": args.size, "repeat": args.repeat,
            "results": results, "matches_torch": ok}
    print(f"wrote {write_json(args.json, data)}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
