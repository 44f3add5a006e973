"""PSNR, SSIM, evaluation of a trained run on a split, and a truth | render | error grid."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gavatar_cl.data import io


def psnr(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """PSNR in dB of images in [0, 1] ([..., 3, H, W]), one value per leading index."""
    mse = ((a - b) ** 2).flatten(-3).mean(-1)
    return -10 * torch.log10(mse.clamp_min(1e-12))


def _gauss(size: int = 11, sigma: float = 1.5, dtype=torch.float32) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-x * x / (2 * sigma * sigma))
    return g / g.sum()


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 11) -> torch.Tensor:
    """Mean SSIM (Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K = 0.01, 0.03) of
    images in [0, 1], [B, C, H, W] -> [B]. Differentiable; 'same' zero padding as the
    3DGS code uses."""
    c = a.shape[1]
    g = _gauss(window, dtype=a.dtype)
    k = (g[:, None] * g[None, :]).expand(c, 1, window, window).contiguous()

    def filt(x):
        return F.conv2d(x, k, padding=window // 2, groups=c)

    mu_a, mu_b = filt(a), filt(b)
    s_aa = filt(a * a) - mu_a * mu_a
    s_bb = filt(b * b) - mu_b * mu_b
    s_ab = filt(a * b) - mu_a * mu_b
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    m = ((2 * mu_a * mu_b + c1) * (2 * s_ab + c2)) / (
        (mu_a * mu_a + mu_b * mu_b + c1) * (s_aa + s_bb + c2))
    return m.flatten(1).mean(1)


def write_grid(path: str | os.PathLike, truth: torch.Tensor, render: torch.Tensor,
               max_rows: int = 4) -> None:
    """PNG grid, one row per frame: truth | render | error (|truth - render| x 4, clipped),
    written atomically. ``truth``/``render`` [B, 3, H, W] in [0, 1]."""
    rows = []
    for t, r in list(zip(truth, render, strict=True))[:max_rows]:
        err = ((t - r).abs().mean(0, keepdim=True) * 4).clamp(0, 1).expand(3, -1, -1)
        rows.append(torch.cat([t, r.clamp(0, 1), err], -1))
    img = torch.cat(rows, -2).permute(1, 2, 0).detach().numpy()
    io.write_png(path, (img * 255 + 0.5).astype(np.uint8))


@torch.no_grad()
def evaluate_run(run: str | os.PathLike, split: str = "test", *, backend: str | None = None,
                 data: str | os.PathLike | None = None, grid: bool = True,
                 max_frames: int | None = None, stage: int | None = None,
                 lpips_weights: str | None = None, loaded: tuple | None = None) -> dict:
    """Render a trained run's avatar for every frame of ``split`` (test / novel_pose /
    novel_view / train) with the split's poses and cameras, and compare with the images.

    The train split uses the refined per-frame poses; other splits use the data's poses.
    ``stage`` 1 or 2 (None: the latest trained); stage 2 feeds each frame's own pose to the
    pose encoder. ``lpips_weights``: a local LPIPS file adds LPIPS (inputs normalised to
    [-1, 1] as LPIPS expects). Returns {"split", "stage", "frames", "psnr", "ssim",
    ["lpips",] "psnr_per_frame"}; writes ``RUN/eval/stage{N}/{split}.json`` and
    ``{split}_grid.png``. ``loaded``: the ``(model, cfg, subject)`` of
    :func:`gavatar_cl.train.load_run` for this run and stage, to evaluate several splits
    with one load.
    """
    from gavatar_cl.train.runs import load_run, split_tensors

    run = Path(run)
    model, cfg, subject = loaded or load_run(run, data=data, stage=stage)
    stage = cfg["stage"]
    size = cfg["image_size"]
    if split not in subject.splits:
        raise ValueError(f"split {split!r}: the subject has {sorted(subject.splits)}")
    sp = subject[split]
    images, K, ext, pose, trans = split_tensors(sp, size, model.body.num_joints)
    if split == "train":
        pose, trans = model.frame_pose(torch.arange(len(sp)))
    n = len(sp) if max_frames is None else min(len(sp), max_frames)
    be = backend or cfg["backend"]
    renders = []
    for i in range(n):
        e = ext[i] if ext.ndim == 3 else ext
        out = model.render(None, K, e, size, size, pose=pose[i:i + 1], trans=trans[i:i + 1],
                           backend=be)
        renders.append(out.images[0].clamp(0, 1))
    ren = torch.stack(renders)
    gt = images[:n]
    p, s = psnr(ren, gt), ssim(ren, gt)
    res = {"split": split, "stage": stage, "frames": n, "psnr": float(p.mean()),
           "ssim": float(s.mean()), "psnr_per_frame": [round(float(x), 3) for x in p]}
    if lpips_weights:
        from gavatar_cl.eval.lpips import LPIPS

        net = LPIPS.from_file(lpips_weights).eval()
        res["lpips"] = float(torch.cat([net(ren[i:i + 8], gt[i:i + 8])
                                        for i in range(0, n, 8)]).mean())
    folder = run / "eval" / f"stage{stage}"
    io.write_json(folder / f"{split}.json", res)
    if grid:
        idx = torch.linspace(0, n - 1, min(4, n)).round().long()
        write_grid(folder / f"{split}_grid.png", gt[idx], ren[idx])
    return res


def main_eval(run: str, splits: list[str] | None = None, backend: str | None = None,
              stage: int | None = None, lpips_weights: str | None = None,
              quiet: bool = False) -> dict:
    """Evaluate ``run`` on each split (default: every split of the subject but train);
    print and return {split: metrics}; writes ``RUN/eval/stage{N}/metrics.json``."""
    from gavatar_cl.train.runs import load_run

    loaded = load_run(run, stage=stage)
    stage = loaded[1]["stage"]
    if splits is None:
        splits = [s for s in loaded[2].splits if s != "train"]
    out = {}
    for s in splits:
        r = evaluate_run(run, s, backend=backend, stage=stage, lpips_weights=lpips_weights,
                         loaded=loaded)
        out[s] = r
        if not quiet:
            extra = f", LPIPS {r['lpips']:.4f}" if "lpips" in r else ""
            print(f"stage {stage} {s}: PSNR {r['psnr']:.2f} dB, SSIM {r['ssim']:.4f}{extra} "
                  f"({r['frames']} frames)")
    io.write_json(Path(run) / "eval" / f"stage{stage}" / "metrics.json",
                  {k: {m: v[m] for m in ("psnr", "ssim", "lpips", "frames") if m in v}
                   for k, v in out.items()})
    return json.loads(json.dumps(out))
