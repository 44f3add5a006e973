"""Stage 2: the pose encoder, trained with the decoder on top of a finished stage 1.

First the between-stage export (``RUN/export/{split}.npz``) for the train *and* test
splits: the poses stage 2 sees (the train split's *refined* poses from stage 1's
embeddings; the data's poses elsewhere) and their UV position maps. The original read the
unrefined poses and prepared no test split. Then the encoder and the decoder (lr 3e-4
each; the paper's 3e-3 for the encoder diverged here) train with the feature tensor and
the poses frozen, under every loss term of stage 1 (the original dropped the scale and
feature terms here) plus the pose-feature L2.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import cv2
import numpy as np
import torch

from gavatar_cl.avatar.model import AvatarConfig, AvatarModel
from gavatar_cl.data import io, load_subject
from gavatar_cl.runs import (
    Log,
    RunError,
    build_model,
    checkpoint_path,
    history_path,
    read_checkpoint,
    read_config,
    render_background,
    run_body_spec,
    training_images,
)
from gavatar_cl.train import distributed
from gavatar_cl.train.loop import Optim, adam, fit, milestones
from gavatar_cl.train.losses import frames, image_terms, mean_square
from gavatar_cl.train.stage1 import TrainConfig, load_lpips, offset_weight

EXPORT_SPLITS = ("train", "test")


@dataclasses.dataclass
class Stage2Config:
    """Stage-2 training options (stored in ``config.json`` under ``stage2``)."""

    epochs: int = 10
    lr_network: float = 3e-4
    #: the paper's 3e-3 made the pose features diverge here (to ~3000 within 150
    #: iterations, stage-2 test PSNR 22 dB); 1e-3 showed the start of it; 3e-4 is stable
    lr_encoder: float = 3e-4
    w_l1: float = 0.8
    w_dssim: float = 0.2
    w_lpips: float = 0.2
    lpips_weights: str | None = None
    w_offset: float | None = None  #: None: stage 1's final (decayed) offset weight
    w_scale: float = 0.03
    w_feature: float = 1.0  #: on the pose-conditioned feature tensor
    w_pose_feature: float = 10.0
    lr_warmup: int = 100  #: iterations of linear learning-rate ramp (stage 2 starts trained)
    #: the paper's x0.1 steps at 1/3 and 2/3 of the epochs; False: a constant rate
    lr_steps: bool = True
    #: train stage 1's feature tensor too (at stage 1's rate, lr_features), beside the
    #: encoder and decoder; the paper freezes it
    train_features: bool = False
    #: pixels (at the training size) either side of each training mask's boundary left out
    #: of the photometric loss: a segmenter's mask errors there are a function of the frame,
    #: so of its pose, and the pose encoder can learn them (0: none, the paper's). Measured
    #: on the hard subject (bench/results/stage2_sweep.json): 2 px at 256 lost 0.9 dB on
    #: novel poses -- the boundary is also where the silhouette is learnt
    mask_band: int = 0
    ckpt_every: int = 200
    seed: int = 0


def export_path(run: str | os.PathLike, split: str) -> Path:
    return Path(run) / "export" / f"{split}.npz"


@torch.no_grad()
def export_between_stages(run: str | os.PathLike, model: AvatarModel, subject,
                          log: Log | None = None) -> dict[str, Path]:
    """Write ``RUN/export/{train,test}.npz`` (pose [N,J,3], trans [N,3], pose_maps
    [N,3,R,R] float32) from a stage-1 model; the train split's poses are the refined ones."""
    paths = {}
    for split in EXPORT_SPLITS:
        if split not in subject.splits:
            continue
        if split == "train":
            pose, trans = model.frame_pose(torch.arange(len(subject[split])))
        else:
            sp = subject[split]
            pose = torch.as_tensor(sp.body_pose, dtype=torch.float32).reshape(len(sp), -1, 3)
            trans = torch.as_tensor(sp.trans, dtype=torch.float32)
        maps = torch.cat([model.pose_maps(pose[i:i + 16]) for i in range(0, len(pose), 16)])
        paths[split] = export_path(run, split)
        io.write_npz(paths[split], {"pose": pose.numpy(), "trans": trans.numpy(),
                                    "pose_maps": maps.numpy()})
        if log:
            log(f"export: {split} ({len(pose)} frames, position maps "
                f"{tuple(maps.shape[1:])}) -> {paths[split]}")
    return paths


def read_export(run: str | os.PathLike, split: str, n: int) -> dict[str, torch.Tensor]:
    path = export_path(run, split)
    try:
        with np.load(path) as z:
            d = {k: torch.from_numpy(z[k]) for k in ("pose", "trans", "pose_maps")}
    except (OSError, KeyError, ValueError) as exc:
        raise RunError(f"{path}: missing or unreadable between-stage export ({exc})") \
            from None
    if d["pose"].shape[0] != n:
        raise RunError(f"{path}: {d['pose'].shape[0]} frames, the {split} split has {n}")
    return d


def boundary_keep(split, size: int, band: int) -> torch.Tensor:
    """[N, 1, S, S] float: 0 within ``band`` pixels of each frame's mask boundary (the
    mask resized to the training size S), 1 elsewhere."""
    if band < 0:
        raise ValueError(f"mask_band: must be >= 0, got {band}")
    kernel = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    out = []
    for i in range(len(split)):
        m = cv2.resize(split.mask(i), (size, size), interpolation=cv2.INTER_AREA) >= 128
        m = m.astype(np.uint8)
        out.append(cv2.dilate(m, kernel) == cv2.erode(m, kernel))
    return torch.from_numpy(np.stack(out)).float()[:, None]


def train_stage2(out: str | os.PathLike, cfg2: Stage2Config | None = None, *,
                 resume: bool = False, progress: bool = True,
                 stop_after: int | None = None) -> dict:
    """Train stage 2 of the run ``out``, whose stage 1 must be finished.

    Raises:
        RunError: no finished stage 1, a mismatched checkpoint.
        TrainingError: a NaN loss.
    """
    out = Path(out)
    cfg = read_config(out)
    if resume and "stage2" in cfg:
        cfg2 = Stage2Config(**cfg["stage2"])
    cfg2 = cfg2 or Stage2Config()
    train_cfg = TrainConfig(**cfg["train"])
    root = Path(cfg["data"])
    subject = load_subject(root, splits=[s for s in EXPORT_SPLITS if (root / s).is_dir()],
                           pose_file=train_cfg.pose_file)
    tr = subject["train"]
    size = cfg["image_size"]
    model = build_model(subject, AvatarConfig(**cfg["model"]), run_body_spec(out, cfg))
    ck1 = read_checkpoint(checkpoint_path(out, 1), model, 1)
    if ck1["iteration"] < ck1["total_iterations"]:
        raise RunError(f"{checkpoint_path(out, 1)}: stage 1 stopped at iteration "
                       f"{ck1['iteration']} of {ck1['total_iterations']}; finish it "
                       f"first (gavatar train --out {out} --resume)")
    model.load_state_dict(ck1["model"])
    dist = distributed.current()
    log = distributed.rank_log(dist, out / "train.log")
    ck2 = checkpoint_path(out, 2)
    resume = resume and ck2.is_file()
    dist.check_same({"stage": 2, "config": {k: v for k, v in cfg.items() if k != "data"},
                     "stage2": dataclasses.asdict(cfg2), "resume": resume,
                     "subject": distributed.subject_fingerprint(tr),
                     "stage 1": distributed.file_digest(checkpoint_path(out, 1)),
                     "checkpoint": distributed.file_digest(ck2) if resume else None})
    if not resume and dist.is_main:
        cfg["stage2"] = dataclasses.asdict(cfg2)
        io.write_json(out / "config.json", cfg)
        history_path(out, 2).unlink(missing_ok=True)
    if (not all(export_path(out, s).is_file() for s in EXPORT_SPLITS if s in subject.splits)
            or not resume) and dist.is_main:
        model.eval()
        export_between_stages(out, model, subject, log)
    dist.barrier("the between-stage export barrier")  # every rank reads rank 0's export
    exp = read_export(out, "train", len(tr))
    images, K, ext, _, _ = training_images(tr, cfg, size, model.body.num_joints)
    bg = render_background(cfg, subject)
    n = len(tr)
    keep = boundary_keep(tr, size, cfg2.mask_band) if cfg2.mask_band else None

    # Frozen: the (refined) poses and, unless train_features, the feature tensor;
    # trained: encoder and decoder.
    model.features.requires_grad_(cfg2.train_features)
    for p in model.motion_parameters():
        p.requires_grad_(False)
    model.use_pose_encoder = True
    torch.manual_seed(cfg2.seed + 1)
    groups = [{"params": model.network_parameters(), "lr": cfg2.lr_network},
              {"params": list(model.pose_encoder.parameters()), "lr": cfg2.lr_encoder}]
    if cfg2.train_features:
        groups.append({"params": [model.features], "lr": train_cfg.lr_features})
    opt = adam(groups)
    e = cfg2.epochs
    optims = [Optim("main", opt, torch.optim.lr_scheduler.MultiStepLR(
        opt, milestones=milestones(e) if cfg2.lr_steps else [], gamma=0.1))]
    w_off = cfg2.w_offset if cfg2.w_offset is not None else \
        offset_weight(train_cfg, train_cfg.epochs - 1)
    if not resume:
        n_enc = sum(p.numel() for p in model.pose_encoder.parameters())
        log(f"stage 2: {n} train frames, pose encoder of {n_enc} parameters over "
            f"{tuple(exp['pose_maps'].shape[1:])} position maps, {e} epochs, "
            f"offset weight {w_off:.3g}")
    lpips_net = load_lpips(cfg2.lpips_weights, None if resume else log)

    def step(idx, it, epoch):
        e_idx = ext if ext.ndim == 2 else ext[idx]
        ren = model.render(None, K, e_idx, size, size, pose=frames(exp["pose"], idx),
                           trans=frames(exp["trans"], idx),
                           pose_maps=frames(exp["pose_maps"], idx),
                           backend=train_cfg.backend, bg=bg,
                           expression=model.frame_expression(idx))
        gt = frames(images, idx)
        pred = ren.images
        if keep is not None:  # the band shows the truth: no loss, no gradient there
            k = keep[idx]
            pred = pred * k + gt * (1 - k)
        d = ren.decoded
        extras: dict = {}
        terms = image_terms(cfg2, pred, gt, lpips_net, True, train_cfg.backend,
                            metrics=extras)
        terms["offset"] = (w_off, (d.offsets ** 2).sum(-1).mean())
        terms["scale"] = (cfg2.w_scale, d.scales.mean())
        terms["feature"] = (cfg2.w_feature, mean_square(model.features + d.pose_features))
        terms["pose_feature"] = (cfg2.w_pose_feature, mean_square(d.pose_features))
        return pred, gt, terms, ren.timings, extras

    return fit(stage=2, model=model, n_frames=n, epochs=e,
               batch_size=train_cfg.batch_size, seed=cfg2.seed, ckpt_every=cfg2.ckpt_every,
               optims=optims, step=step, ckpt=ck2, history_file=history_path(out, 2),
               log=log, resume=resume, progress=progress, stop_after=stop_after,
               lr_warmup=min(cfg2.lr_warmup,
                             e * -(-n // (train_cfg.batch_size * dist.world))))
