"""Where on the hard subject the novel-pose error lies, and what stage 2 changes there.

    python bench/stage2_regions.py --run /tmp/st2/tp/demo [--run ...] --json out.json

For each run, stage 1 and stage 2 render the novel-pose split exactly as ``gavatar eval``
does (true poses, the truth composited with the true masks onto the run's background), and
the squared error is split by region: the skirt, the rest of the subject (body and hair),
and the background. The regions come from the subject's own meshes (the synthetic
generator's skirt, body and ponytail, ray-cast with flat colours at the eval size, so they
occlude each other as in the images). Per region: its share of the frame's squared error
and its PSNR (over its pixels), per stage, and per frame the skirt's PSNR gain.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch
from common import BenchParser, command, environment, print_environment, write_json

from gavatar_cl.body import load_anny
from gavatar_cl.data import io
from gavatar_cl.data.dataset import load_true_poses, true_mask_paths
from gavatar_cl.data.garments import Dresser
from gavatar_cl.data.raycast import render_meshes
from gavatar_cl.data.synth import subject_parts
from gavatar_cl.runs import load_run, render_background, training_images

FLAT = {"body": (255, 0, 0), "skirt": (0, 255, 0), "hair": (0, 0, 255)}


def region_maps(subject_root: Path, split: str, K: np.ndarray, E: np.ndarray, size: int,
                phenotype: dict | None) -> np.ndarray:
    """[N, H, W] int8 region of each pixel of the split: -1 background, 0 body, 1 skirt,
    2 hair (the part covering most of the pixel, where the subject covers half of it)."""
    body = load_anny(phenotype or None, shape_space=False)
    dresser = Dresser(body)
    true = load_true_poses(subject_root, split)
    n = len(true["trans"])
    pose = torch.as_tensor(true["body_pose"], dtype=torch.float32).reshape(n, -1, 3)
    trans = np.asarray(true["trans"], np.float64)
    posed = body.pose(pose, backend="torch")
    T = posed.transforms.double().numpy()
    V = posed.vertices.double().numpy() + trans[:, None]
    tex = {k: np.full((4, 4, 3), c, np.uint8) for k, c in FLAT.items()}
    out = np.full((n, size, size), -1, np.int8)
    for i in range(n):
        parts = subject_parts(dresser, body, pose[i].double().numpy(), V[i], T[i], trans[i],
                              tex)
        Ei = E[i] if E.ndim == 3 else E
        r = render_meshes(parts, K, Ei, size, size, supersample=2, lighting=None,
                          background=(0, 0, 0))
        cov = r.mask >= 128
        out[i][cov] = r.image.argmax(-1)[cov]
    return out


@torch.no_grad()
def renders(run: Path, stage: int, split: str):
    """(renders [N,3,H,W], truth, K, extrinsics, cfg) of the split as gavatar eval makes
    them."""
    model, cfg, subject = load_run(run, stage=stage)
    sp = subject[split]
    tm = true_mask_paths(sp)
    truth_sp = sp if tm is None else dataclasses.replace(sp, mask_paths=tm)
    size = cfg["image_size"]
    images, K, ext, _, _ = training_images(truth_sp, cfg, size, model.body.num_joints)
    bg = render_background(cfg, subject)
    true = load_true_poses(subject.root, split)
    pose = torch.as_tensor(true["body_pose"], dtype=torch.float32).reshape(len(sp), -1, 3)
    trans = torch.as_tensor(true["trans"], dtype=torch.float32)
    out, alpha = [], []
    for i in range(len(sp)):
        e = ext[i] if ext.ndim == 3 else ext
        a, b = (model.render(None, K, e, size, size, pose=pose[i:i + 1],
                             trans=trans[i:i + 1], backend=cfg["backend"], bg=c)
                .images[0] for c in (bg, (0.0, 0.0, 0.0)))
        out.append(a.clamp(0, 1))
        # the avatar's coverage: what the background shows through, over the background
        alpha.append(1 - ((a - b) / torch.tensor(bg).clamp(min=1e-3)[:, None, None])
                     .mean(0))
    return torch.stack(out), torch.stack(alpha), images, K, ext, cfg, subject


def _psnr(se_sum: float, count: int) -> float:
    return float(-10 * np.log10(max(se_sum / max(count, 1), 1e-12)))


def analyse(run: Path, split: str, regions_cache: dict, png: Path | None = None) -> dict:
    res = {}
    se, imgs, cover = {}, {}, {}
    for stage in (1, 2):
        ren, alpha, gt, K, ext, cfg, subject = renders(run, stage, split)
        imgs[stage] = ren
        cover[stage] = (alpha >= 0.5).numpy()
        se[stage] = ((ren - gt) ** 2).mean(1).numpy()  # [N, H, W]
    key = (str(subject.root), split)
    if key not in regions_cache:
        regions_cache[key] = region_maps(subject.root, split, K.double().numpy(),
                                         ext.double().numpy(), cfg["image_size"],
                                         subject.metadata.get("true_phenotype"))
    reg = regions_cache[key]
    names = {"background": reg == -1, "body": reg == 0, "skirt": reg == 1, "hair": reg == 2}
    for stage, e in se.items():
        tot = float(e.sum())
        r = {"frame_psnr_of_mean_mse": _psnr(tot, e.size)}
        for nm, m in names.items():
            s = float(e[m].sum())
            r[nm] = {"pixels_share": float(m.mean()), "error_share": s / tot,
                     "psnr": _psnr(s, int(m.sum()))}
        # where the avatar's silhouette is wrong: the subject's pixels it leaves
        # uncovered (the skirt's, the rest's) and the background it covers
        c = cover[stage]
        sub = {"skirt_uncovered": names["skirt"] & ~c, "body_uncovered": names["body"] & ~c,
               "background_covered": names["background"] & c}
        for nm, m in sub.items():
            r[nm] = {"pixels_share": float(m.mean()), "error_share": float(e[m].sum()) / tot}
        res[f"stage{stage}"] = r
    sk = names["skirt"]
    per = []
    for i in range(len(reg)):
        m = sk[i]
        if m.sum() < 50:
            per.append(None)
            continue
        per.append(round(_psnr(float(se[2][i][m].sum()), int(m.sum())) -
                         _psnr(float(se[1][i][m].sum()), int(m.sum())), 3))
    res["skirt_gain_per_frame_db"] = per
    res["gain_db"] = {nm: res["stage2"][nm]["psnr"] - res["stage1"][nm]["psnr"]
                      for nm in names}
    if png is not None:
        write_error_png(png, gt, imgs, se, reg)
    return res


def write_error_png(path: Path, gt, imgs: dict, se: dict, reg: np.ndarray,
                    frames: int = 6) -> None:
    """Rows of frames spread over the split: truth, stage 1,
    stage 2, stage-1 and stage-2 absolute error (x4), the regions (skirt green)."""
    n = len(reg)
    pick = np.linspace(0, n - 1, frames).round().astype(int)
    rows = []
    for i in pick:
        def rgb(t):
            return (t.permute(1, 2, 0).numpy() * 255).clip(0, 255).astype(np.uint8)

        def err(e):
            g = (np.sqrt(e) * 4 * 255).clip(0, 255).astype(np.uint8)
            return np.repeat(g[..., None], 3, -1)
        r = np.zeros((*reg[i].shape, 3), np.uint8)
        for k, c in enumerate(FLAT.values()):
            r[reg[i] == k] = c
        rows.append(np.concatenate([rgb(gt[i]), rgb(imgs[1][i]), rgb(imgs[2][i]),
                                    err(se[1][i]), err(se[2][i]), r], 1))
    io.write_png(path, np.concatenate(rows, 0))


def main(argv: list[str] | None = None) -> int:
    p = BenchParser(__doc__, "stage2_regions", "(none)")
    p.add_argument("--run", type=Path, action="append", required=True)
    p.add_argument("--split", default="novel_pose", help="a split with true poses (train: "
                   "meaningful only for runs trained on the true poses)")
    p.add_argument("--png", type=Path, default=None, help="error images of the first run")
    args = p.parse_args(argv)
    env = environment()
    print_environment(env)
    cache: dict = {}
    d = {"command": command("stage2_regions.py", argv), "environment": env, "split": args.split,
         "runs": {}}
    for run in args.run:
        d["runs"][str(run)] = r = analyse(run, args.split, cache,
                                          args.png if run == args.run[0] else None)
        write_json(args.json, d)
        for st in ("stage1", "stage2"):
            print(f"{run} {st}: " + "; ".join(
                f"{nm} {r[st][nm]['pixels_share']:.3f} px, {r[st][nm]['error_share']:.3f} "
                f"err, {r[st][nm]['psnr']:.2f} dB" for nm in ("background", "body", "skirt",
                                                              "hair")) + "; silhouette: " +
                  ", ".join(f"{nm} {r[st][nm]['pixels_share']:.3f} px, "
                            f"{r[st][nm]['error_share']:.3f} err" for nm in
                            ("skirt_uncovered", "body_uncovered", "background_covered")),
                  flush=True)
        print(f"{run} gain: " + ", ".join(f"{k} {v:+.2f}" for k, v in r["gain_db"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
