"""``gavatar eval``'s job: render a trained run for every frame of its splits and compare
with the images (PSNR, SSIM, LPIPS with local weights; over the whole frame and over the
subject's bounding box), optionally refining estimated test poses first, writing
``RUN/eval/stage{N}/``."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import torch

from gavatar_cl.data import io
from gavatar_cl.data.dataset import TRUE_POSE_FILE, load_true_poses, true_mask_paths
from gavatar_cl.eval.lpips import LPIPS
from gavatar_cl.eval.metrics import box_metrics, mask_box, psnr, ssim, write_grid
from gavatar_cl.runs import load_run, render_background, training_images
from gavatar_cl.train.motion import refine_poses
from gavatar_cl.train.stage1 import TrainConfig

#: Splits of poses the user asks for (not estimated from the video): rendered with the
#: true poses when the subject's stored ones are estimates.
NOVEL_SPLITS = ("novel_pose", "novel_view")


def _split_poses(run_cfg: dict, subject, split: str, sp) -> tuple[np.ndarray, np.ndarray, str]:
    """(body_pose, trans, which) a split is rendered with: the true poses of a subject with
    estimated ones for the novel splits (and for every split of a run trained on the true
    poses), else the split's stored poses ("estimated" or "data")."""
    trained_true = run_cfg.get("train", {}).get("pose_file") == TRUE_POSE_FILE
    if split != "train" and (split in NOVEL_SPLITS or trained_true) and \
            (subject.root / split / TRUE_POSE_FILE).is_file():
        true = load_true_poses(subject.root, split)
        return true["body_pose"], true["trans"], "true"
    estimated = subject.metadata.get("poses") == "estimated"
    return sp.body_pose, sp.trans, "estimated" if estimated else "data"


def evaluate_run(run: str | os.PathLike, split: str = "test", *, backend: str | None = None,
                 data: str | os.PathLike | None = None, grid: bool = True,
                 max_frames: int | None = None, stage: int | None = None,
                 lpips_weights: str | None = None, loaded: tuple | None = None,
                 smpl: str | os.PathLike | None = None,
                 uv: str | os.PathLike | None = None,
                 refine_test_poses: int | None = None,
                 score_size: int | None = None) -> dict:
    """Render a trained run's avatar for every frame of ``split`` (test / novel_pose /
    novel_view / train) with the split's poses and cameras, and compare with the images.

    Poses: the train split uses the refined per-frame poses of stage 1. On a subject with
    estimated poses (``metadata.json`` "poses": "estimated", true ones in
    ``SPLIT/body_parms_true.npz``) the novel splits render with the true poses (a novel pose
    is a pose the user asks for, not an estimate), and so does every split of a run trained
    on the true poses; the test split uses its estimated poses, refined first with the
    avatar frozen when ``refine_test_poses`` gives the iterations per frame
    (:func:`gavatar_cl.train.motion.refine_poses`; off by default). ``stage`` 1 or 2
    (None: the latest trained); stage 2 feeds each frame's own pose to the pose encoder.
    ``lpips_weights``: a local LPIPS file adds LPIPS (inputs normalised to [-1, 1] as LPIPS
    expects). The truth is composited onto the run's background with its masks as in
    training (with the true masks, ``SPLIT/masks_true/``, when the subject has them), and
    the render uses that background. ``score_size``: compare at this size instead of the
    run's render size (e.g. the subject's own, so runs of different render sizes compare
    fairly): the truth is resized to it, the renders enlarged (or shrunk) to it
    bilinearly. Metrics over the whole frame and over the subject's
    bounding box in each frame (from the true mask where there is one): the whole frame is
    mostly background, which flatters every number.

    Returns {"split", "stage", "frames", "psnr", "ssim", ["lpips",] "box": {"psnr",
    "ssim"[, "lpips"]}, "psnr_per_frame", "poses", "pose_refinement", "mask",
    "background"}; writes ``RUN/eval/stage{N}/{split}.json`` and ``{split}_grid.png``.
    ``loaded``: the ``(model, cfg, subject)`` of :func:`gavatar_cl.runs.load_run` for this
    run and stage, to evaluate several splits with one load.
    """
    run = Path(run)
    model, cfg, subject = loaded or load_run(run, data=data, stage=stage, smpl=smpl, uv=uv)
    stage = cfg["stage"]
    size = cfg["image_size"]
    if split not in subject.splits:
        raise ValueError(f"split {split!r}: the subject has {sorted(subject.splits)}")
    if refine_test_poses is not None and refine_test_poses < 1:
        raise ValueError(f"refine_test_poses: iterations per frame must be >= 1, got "
                         f"{refine_test_poses}")
    sp = subject[split]
    true_masks = true_mask_paths(sp)
    truth_sp = sp if true_masks is None else dataclasses.replace(sp, mask_paths=true_masks)
    images, K, ext, _, _ = training_images(truth_sp, cfg, size, model.body.num_joints)
    bg = render_background(cfg, subject)
    expr = None if sp.expression is None else torch.as_tensor(sp.expression)
    n = len(sp) if max_frames is None else min(len(sp), max_frames)
    if split == "train":
        with torch.no_grad():
            pose, trans = model.frame_pose(torch.arange(len(sp)))
            expr = model.frame_expression(torch.arange(len(sp)))
        which = "refined in training"
    else:
        p, t, which = _split_poses(cfg, subject, split, sp)
        pose = torch.as_tensor(p, dtype=torch.float32).reshape(len(sp), -1, 3)
        trans = torch.as_tensor(t, dtype=torch.float32)
    pose, trans = pose[:n], trans[:n]
    ext_n = ext if ext.ndim == 2 else ext[:n]
    be = backend or cfg["backend"]
    refinement: dict = {"ran": False}
    if refine_test_poses is not None:
        if split != "test":
            refinement["why_not"] = "only the test split's poses are refined"
        elif which == "true":
            refinement["why_not"] = "the test split is rendered with the true poses"
        else:
            r = refine_poses(model, images[:n], K, ext_n, pose, trans,
                             iterations=refine_test_poses, loss_cfg=TrainConfig(**cfg["train"]),
                             backend=be, bg=bg, expression=None if expr is None else expr[:n])
            pose, trans = r.pose, r.trans
            refinement = r.summary()
            which = f"{which}, refined"
    renders = []
    with torch.no_grad():
        for i in range(n):
            e = ext_n[i] if ext_n.ndim == 3 else ext_n
            out = model.render(None, K, e, size, size, pose=pose[i:i + 1],
                               trans=trans[i:i + 1], backend=be, bg=bg,
                               expression=None if expr is None else expr[i:i + 1])
            renders.append(out.images[0].clamp(0, 1))
    ren = torch.stack(renders)
    gt = images[:n]
    if score_size is not None and score_size != size:
        if score_size < 1:
            raise ValueError(f"score_size: must be >= 1 pixel, got {score_size}")
        gt = training_images(truth_sp, cfg, score_size, model.body.num_joints)[0][:n]
        ren = torch.nn.functional.interpolate(ren, size=(score_size, score_size),
                                              mode="bilinear", align_corners=False,
                                              antialias=score_size < size).clamp(0, 1)
        size = score_size
    p, s = psnr(ren, gt), ssim(ren, gt)
    boxes = [mask_box(truth_sp.mask(i), size) for i in range(n)]
    bp, bs = box_metrics(ren, gt, boxes)
    res = {"split": split, "stage": stage, "frames": n, "size": size,
           "psnr": float(p.mean()),
           "ssim": float(s.mean()),
           "box": {"psnr": float(bp.mean()), "ssim": float(bs.mean()),
                   "mask": "true" if true_masks is not None else "data"},
           "psnr_per_frame": [round(float(x), 3) for x in p],
           "poses": which, "pose_refinement": refinement,
           "mask": cfg.get("train", {}).get("mask", "none"),
           "background": [round(c * 255) for c in bg]}
    if lpips_weights:
        net = LPIPS.from_file(lpips_weights).eval()
        with torch.no_grad():
            res["lpips"] = float(torch.cat([net(ren[i:i + 8], gt[i:i + 8])
                                            for i in range(0, n, 8)]).mean())
            res["box"]["lpips"] = float(torch.stack([
                net(ren[i:i + 1, :, y0:y1, x0:x1], gt[i:i + 1, :, y0:y1, x0:x1])[0]
                for i, (y0, y1, x0, x1) in enumerate(boxes)]).mean())
    folder = run / "eval" / f"stage{stage}"
    io.write_json(folder / f"{split}.json", res)
    if grid:
        idx = torch.linspace(0, n - 1, min(4, n)).round().long()
        write_grid(folder / f"{split}_grid.png", gt[idx], ren[idx])
    return res


def describe_poses(r: dict) -> str:
    """One line on the poses a split was rendered with and whether its test poses were
    refined (what ``gavatar eval`` prints)."""
    ref = r.get("pose_refinement", {})
    if ref.get("ran"):
        return (f"poses {r['poses']} ({ref['iterations']} iterations per frame, image loss "
                f"{ref['loss_before']:.4f} -> {ref['loss_after']:.4f}, "
                f"{ref['seconds']:.0f} s)")
    why = ref.get("why_not")
    if why:
        return f"poses {r['poses']}, not refined: {why}"
    hint = " (not refined; --refine-test-poses refines them)" if r["poses"] == "estimated" \
        else ""
    return f"poses {r['poses']}{hint}"


def main_eval(run: str, splits: list[str] | None = None, backend: str | None = None,
              stage: int | None = None, lpips_weights: str | None = None,
              quiet: bool = False, smpl: str | None = None, uv: str | None = None,
              refine_test_poses: int | None = None) -> dict:
    """Evaluate ``run`` on each split (default: every split of the subject but train);
    print and return {split: metrics}; writes ``RUN/eval/stage{N}/metrics.json``.
    ``smpl``/``uv``: the body model files, if they moved since training.
    ``refine_test_poses``: iterations per frame of refining the test split's estimated
    poses with the avatar frozen (None: off); each split's record says whether it ran."""
    loaded = load_run(run, stage=stage, smpl=smpl, uv=uv)
    stage = loaded[1]["stage"]
    if splits is None:
        splits = [s for s in loaded[2].splits if s != "train"]
    tr = loaded[1].get("train", {})
    if not quiet:
        bg = tr.get("background") or [255, 255, 255]
        print(f"truth composited with masks {tr.get('mask', 'none')} onto background "
              f"{list(bg)}; renders on the same background")
    out = {}
    for s in splits:
        r = evaluate_run(run, s, backend=backend, stage=stage, lpips_weights=lpips_weights,
                         loaded=loaded, refine_test_poses=refine_test_poses)
        out[s] = r
        if not quiet:
            extra = f", LPIPS {r['lpips']:.4f}" if "lpips" in r else ""
            b = r["box"]
            print(f"stage {stage} {s}: PSNR {r['psnr']:.2f} dB, SSIM {r['ssim']:.4f}{extra}; "
                  f"subject's box PSNR {b['psnr']:.2f} dB, SSIM {b['ssim']:.4f} "
                  f"({r['frames']} frames; {describe_poses(r)})")
    io.write_json(Path(run) / "eval" / f"stage{stage}" / "metrics.json",
                  {k: {m: v[m] for m in ("psnr", "ssim", "lpips", "box", "frames", "poses",
                                         "pose_refinement", "mask", "background") if m in v}
                   for k, v in out.items()})
    return json.loads(json.dumps(out))
