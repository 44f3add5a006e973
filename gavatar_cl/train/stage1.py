"""Stage 1: feature tensor, decoder and (optionally) per-frame motion refinement.

The learning rate steps per *epoch* (x0.1 at the paper's epochs 66 and 133 of 200, scaled);
the original stepped per iteration, so its rate fell 100x after 133 iterations. All the
paper's loss terms: L1, D-SSIM, LPIPS (with local weights, from the paper's epoch 30 of
200), offset L2 (decayed x0.85 every 20 of 200 epochs), scale mean and feature L2.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import torch

from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.body.spec import BodySpec
from gavatar_cl.data import io, load_subject
from gavatar_cl.data.masks import MASK_MODES, parse_background
from gavatar_cl.eval.lpips import LPIPS
from gavatar_cl.runs import (
    Log,
    RunError,
    body_spec,
    build_model,
    checkpoint_path,
    history_path,
    read_config,
    run_body_spec,
    split_tensors,
)
from gavatar_cl.train import distributed
from gavatar_cl.train.loop import Optim, TrainingError, adam, fit, milestones
from gavatar_cl.train.losses import frames, image_terms, mean_square, weighted
from gavatar_cl.train.motion import motion_optim, prior_term, refine_poses


@dataclasses.dataclass
class TrainConfig:
    """Stage-1 training options (stored in ``config.json``)."""

    epochs: int = 20
    batch_size: int = 1
    backend: str = "opencl"
    image_size: int | None = None  #: square render size; None: the data's size
    lr_network: float = 3e-3
    lr_features: float = 5e-4
    lr_pose: float = 5e-3
    #: motion refinement: the weight of the pull toward the estimated poses
    #: (:func:`~gavatar_cl.train.motion.prior_term`; 0: none, the paper's)
    w_pose_prior: float = 0.0
    #: motion refinement starts at this epoch (0: at once, the paper's), once the avatar
    #: is sharp enough for its gradients to say where a limb is
    refine_start: int = 0
    #: motion refinement moves the root along the camera's optical axis too (the paper's);
    #: False: only across it. Depth trades against body size (a body 1.5 % too tall fits
    #: the frames 1.5 % further away), so with an estimated body shape the refined depth
    #: absorbs the shape's error, and the avatar is then the wrong size wherever it is
    #: placed at its true depth (novel poses)
    refine_depth: bool = True
    #: motion refinement's corrections keep a zero mean over the training frames
    #: (:meth:`~gavatar_cl.avatar.model.AvatarModel.center_motion`; False: the paper's)
    refine_mean_zero: bool = False
    #: with ``refine_mean_zero``, the joint rotations' corrections are centred too (True);
    #: False: only the translations'. An estimator's mean rotation error over a video is
    #: not zero (the hard subject's: 2.17 of its 4.14 degrees RMS a joint), and centring
    #: keeps it; the shared translation drifts (1.2 cm on the hard subject) when free
    refine_mean_zero_rotations: bool = True
    #: motion refinement's learning rate falls x0.1 at the paper's milestones (True, the
    #: paper's: 200 steps a frame there); False: it stays at ``lr_pose``. A frame's pose
    #: steps once an epoch, so at a short budget the decayed rate moves each rotation
    #: component at most 2.2 degrees (20 steps at 5e-3, x0.1 twice). Held, on the hard
    #: subject at the demo's budget, the poses moved further but mostly in noise (the
    #: posed surface 6.15 cm from the truth against 5.75 decayed; novel-pose PSNR -0.3 dB)
    refine_lr_decay: bool = True
    #: motion refinement's steps per iteration (1: the paper's, one with the appearance);
    #: each extra one first moves the batch's poses alone against the current avatar
    #: (stage 1's attributes decoded once, not differentiated: its cost is the render's,
    #: not the network's)
    refine_steps: int = 1
    #: motion refinement: at the start of this stage-1 epoch (0: never) every training
    #: frame's pose is fitted to its image with the avatar frozen (``refit_iters`` steps,
    #: :func:`~gavatar_cl.train.motion.refine_poses`, a frame kept as it was unless its loss
    #: fell), then training goes on from the fitted poses. One step a visit moves a pose
    #: against an avatar that changes between visits; many steps against one avatar
    #: converge further (on the hard subject at the demo's budget, a fit at epoch 12 of 24
    #: took the posed surface to 5.42 cm from the truth against 5.75 without, and the
    #: training PSNR up 1 dB, but left novel-pose PSNR where it was)
    refit_epoch: int = 0
    refit_iters: int = 20
    w_l1: float = 0.8
    w_dssim: float = 0.2
    w_lpips: float = 0.2  #: used only with ``lpips_weights``
    lpips_weights: str | None = None  #: local LPIPS (AlexNet) weights; None: LPIPS off
    w_offset: float = 10.0
    offset_decay: float = 0.85  #: per ``offset_decay_epochs`` (20 of the paper's 200)
    w_scale: float = 0.03
    w_feature: float = 1.0
    scale_warmup_iters: int | None = None  #: None: the paper's 1000 of 22800, scaled
    ckpt_every: int = 200
    seed: int = 0
    #: frames composited onto ``background`` with their masks: "binary" (at 128, the
    #: original's), "soft" (coverage), "none"; "auto": soft for the synthetic subject's
    #: anti-aliased masks, binary otherwise (stored resolved)
    mask: str = "auto"
    background: tuple[int, int, int] = (255, 255, 255)  #: RGB 0..255, also the render's
    #: the training split's pose file (None: the layout's, e.g. smpl_parms.pth)
    pose_file: str | None = None


def offset_weight(cfg: TrainConfig, epoch: int) -> float:
    """The offset regulariser's weight: x0.85 every 20 of the paper's 200 epochs (scaled,
    keeping the number of decays)."""
    step = max(1, round(20 * cfg.epochs / 200))
    return cfg.w_offset * cfg.offset_decay ** (epoch // step)


def load_lpips(path: str | None, log: Log | None = None):
    """The LPIPS module from local weights, or None (logged: nothing is downloaded)."""
    if not path:
        if log:
            log("LPIPS: off (no --lpips-weights given; nothing is downloaded)")
        return None
    try:
        net = LPIPS.from_file(path)
    except (OSError, ValueError) as exc:
        raise TrainingError(f"--lpips-weights: {exc}") from None
    net.eval().requires_grad_(False)
    if log:
        log(f"LPIPS: on (AlexNet weights {path})")
    return net


def _resolve_model_config(model_cfg: AvatarConfig, subject) -> AvatarConfig:
    if model_cfg.motion_refinement is None:  # auto: refine only estimated poses
        return dataclasses.replace(model_cfg, motion_refinement=not subject.poses_exact)
    return model_cfg


def resolve_mask(mode: str, subject, background) -> str:
    """The mask mode "auto" stands for on ``subject``: binary for a segmenter's masks; for
    anti-aliased coverage masks (the synthetic subject's) soft, or none when the frames
    were rendered on ``background`` already (compositing them again would darken their
    anti-aliased edges)."""
    if mode == "auto":
        if not subject.masks_soft:
            return "binary"
        on = subject.metadata.get("background")
        return "none" if on is not None and list(on) == list(background) else "soft"
    if mode not in MASK_MODES:
        raise TrainingError(f"--mask: {mode!r} is not one of auto, {', '.join(MASK_MODES)}")
    return mode


def train_stage1(data: str | os.PathLike | None, out: str | os.PathLike,
                 train_cfg: TrainConfig, model_cfg: AvatarConfig, *, resume: bool = False,
                 progress: bool = True, stop_after: int | None = None,
                 body: BodySpec | None = None, time_limit: float | None = None) -> dict:
    """Train stage 1. Returns a summary dict (iterations, final loss and PSNR, timings).

    Args:
        data: subject folder (:func:`gavatar_cl.data.load_subject`).
        out: run folder (created).
        model_cfg: ``motion_refinement=None`` decides from the data (off for ground-truth
            poses).
        resume: continue from ``out/stage1.pt`` (the stored configuration wins).
        body: the body model (``--body/--smpl/--gender/--uv``); None: the subject's
            (SMPL/SMPL-X from ``$GAVATAR_SMPL_DIR``). Remembered in ``config.json``.
        stop_after: stop (with a checkpoint) after this many iterations in total, as if
            killed there; used to test resuming.
        time_limit: stop (with a checkpoint) once the loop has run this many seconds
            (a wall-clock cap; one process only, ignored under torchrun).
    Raises:
        TrainingError: NaN/Inf loss (naming the iteration and the last good checkpoint).
        RunError: a missing, corrupt or mismatched checkpoint on resume.
    """
    out = Path(out)
    if resume:
        cfg = read_config(out)
        train_cfg = TrainConfig(**cfg["train"])
        model_cfg = AvatarConfig(**cfg["model"])
        data = cfg["data"]
        body = run_body_spec(out, cfg)
        if not checkpoint_path(out, 1).is_file():
            raise RunError(f"{out}: nothing to resume (no stage1.pt)")
    subject = load_subject(data, splits=["train"], body=None if body is None else body.type,
                           pose_file=train_cfg.pose_file)
    model_cfg = _resolve_model_config(model_cfg, subject)
    bg_rgb = tuple(parse_background(train_cfg.background))
    train_cfg = dataclasses.replace(train_cfg, background=bg_rgb,
                                    mask=resolve_mask(train_cfg.mask, subject, bg_rgb))
    spec = body_spec(subject, body)
    try:
        spec = spec.resolved()
    except FileNotFoundError as exc:
        raise TrainingError(str(exc)) from None
    tr = subject["train"]
    size = train_cfg.image_size or tr.image_size[0]
    torch.manual_seed(train_cfg.seed)  # the initial weights depend on the seed only
    model = build_model(subject, model_cfg, spec)
    images, K, ext, est_pose, est_trans = split_tensors(
        tr, size, model.body.num_joints, train_cfg.mask, train_cfg.background)
    bg = tuple(c / 255 for c in train_cfg.background)
    n = len(tr)
    # Only now, with the data and the body model checked: a refused run writes nothing.
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        cfg = {"data": str(Path(data).resolve()), "image_size": size,
               "backend": train_cfg.backend, "train": dataclasses.asdict(train_cfg),
               "model": dataclasses.asdict(model_cfg), "body": spec.to_json()}
    dist = distributed.current()
    dist.check_same({"stage": 1, "config": {k: v for k, v in cfg.items() if k != "data"},
                     "resume": resume, "frames": n,
                     "subject": distributed.subject_fingerprint(tr),
                     "checkpoint": distributed.file_digest(checkpoint_path(out, 1))
                     if resume else None,
                     "initial parameters": distributed.params_digest(model)})
    if not resume and dist.is_main:
        io.write_json(out / "config.json", cfg)
        for name in ("train.log", "history_stage1.json"):
            (out / name).unlink(missing_ok=True)
    dist.barrier("the run-folder barrier")  # rank 0 cleared the folder before any log line
    log = distributed.rank_log(dist, out / "train.log")
    e = train_cfg.epochs
    opt = adam([
        {"params": model.network_parameters(), "lr": train_cfg.lr_network},
        {"params": [model.features], "lr": train_cfg.lr_features}])
    optims = [Optim("main", opt, torch.optim.lr_scheduler.MultiStepLR(
        opt, milestones=milestones(e), gamma=0.1))]
    if model_cfg.motion_refinement:
        if model_cfg.motion_knots and dist.active:
            raise TrainingError("motion_knots: not supported in a distributed job (the "
                                "gradient all-reduce sums per-frame rows only)")
        if train_cfg.refit_epoch and dist.active:
            raise TrainingError("refit_epoch: not supported in a distributed job (each rank "
                                "would fit every frame)")
        if not 0 <= train_cfg.refit_epoch < e or train_cfg.refit_iters < 1:
            raise TrainingError(f"refit_epoch: must be in [0, {e}) (the epochs) with "
                                f"refit_iters >= 1, got {train_cfg.refit_epoch} and "
                                f"{train_cfg.refit_iters}")
        if train_cfg.refine_steps > 1 and dist.active:
            raise TrainingError("refine_steps: only 1 in a distributed job (the pose-only "
                                "steps would move each rank's copy of the poses apart)")
        try:
            optims.append(motion_optim(model.motion_parameters(), train_cfg.lr_pose, e,
                                       train_cfg.refine_start, train_cfg.refine_lr_decay))
        except ValueError as exc:
            raise TrainingError(str(exc)) from None
        if train_cfg.refine_mean_zero:
            optims[-1].after_step = lambda: model.center_motion(
                est_pose, est_trans, train_cfg.refine_mean_zero_rotations)
    prior = train_cfg.w_pose_prior if model_cfg.motion_refinement else 0.0
    if train_cfg.refine_steps < 1:
        raise TrainingError(f"refine_steps: must be >= 1, got {train_cfg.refine_steps}")
    pose_steps = train_cfg.refine_steps - 1 if model_cfg.motion_refinement else 0
    refit_on = bool(model_cfg.motion_refinement and train_cfg.refit_epoch)
    iters_per_epoch = -(-n // (train_cfg.batch_size * dist.world))
    total = e * iters_per_epoch
    warm = train_cfg.scale_warmup_iters
    if warm is None:  # the paper's 1000 of its 200 epochs x 114 iterations (228 frames,
        warm = round(1000 * total / (200 * 114))  # batch 2): the same fraction
    lpips_from = round(30 * e / 200)
    if not resume:
        log(f"stage 1: data {cfg['data']}, {n} train frames at {size}x{size}, "
            f"{model.num_gaussians} Gaussians (UV {model_cfg.query_res}), backend "
            f"{train_cfg.backend}, {e} epochs x {iters_per_epoch} iterations, batch "
            f"{train_cfg.batch_size}, scale warm-up {warm} iterations, motion refinement "
            f"{'on' if model_cfg.motion_refinement else 'off'}"
            + (f" (from epoch {train_cfg.refine_start}, prior weight "
               f"{train_cfg.w_pose_prior:g}, knots every {model_cfg.motion_knots} frames"
               + ("" if train_cfg.refine_depth else ", depth held")
               + ((", zero-mean corrections" if train_cfg.refine_mean_zero_rotations else
                   ", zero-mean translation corrections") if train_cfg.refine_mean_zero else "")
               + ("" if train_cfg.refine_lr_decay else ", constant learning rate")
               + (f", {train_cfg.refine_steps} steps an iteration"
                  if train_cfg.refine_steps > 1 else "")
               + (f", poses fitted to the frozen avatar at epoch {train_cfg.refit_epoch} "
                  f"({train_cfg.refit_iters} steps)" if train_cfg.refit_epoch else "") + ")"
               if model_cfg.motion_refinement else "")
            + (" (ground-truth poses)" if subject.poses_exact and
               not model_cfg.motion_refinement else "")
            + f"; body {spec.type}" + (f" from {spec.path} ({spec.gender})" if spec.path
                                       else "")
            + (f", UV layout {spec.uv}" if spec.uv else "")
            + f"; {subject.layout} layout, poses {tr.pose_path}; masks {train_cfg.mask}, "
            f"background {list(train_cfg.background)}")
        for note in subject.notes:
            log(note)
    if dist.active:
        log(distributed.describe(dist, train_cfg.batch_size))
    lpips_net = load_lpips(train_cfg.lpips_weights, None if resume else log)

    def along_axis(delta, e_idx):
        """The component of ``delta`` [B, 3] along each frame's optical axis."""
        axis = (e_idx[..., 2, :3] if e_idx.ndim == 3 else
                e_idx[None, 2, :3].expand(len(delta), 3)).to(delta.dtype)
        return (delta * axis).sum(-1, keepdim=True) * axis

    def frame_motion(idx, e_idx):
        pose, trans = model.frame_pose(idx)
        if not train_cfg.refine_depth:  # no gradient along the axis: its depth stays
            trans = trans - along_axis(trans - est_trans[idx], e_idx)
        return pose, trans

    def photometric(idx, pose, trans, e_idx, it, epoch, decoded=None, metrics=None):
        """(the render, the batch's frames, the image terms)."""
        ren = model.render(None, K, e_idx, size, size, pose=pose, trans=trans,
                           expression=model.frame_expression(idx),
                           backend=train_cfg.backend, warmup=it < warm, bg=bg,
                           decoded=decoded)
        gt = frames(images, idx)
        return ren, gt, image_terms(train_cfg, ren.images, gt, lpips_net,
                                    epoch >= lpips_from, train_cfg.backend, metrics=metrics)

    def add_prior(terms, idx, pose, trans):
        if prior:
            terms["pose_prior"] = (prior, prior_term(pose, trans, est_pose[idx],
                                                     est_trans[idx]))
        return terms

    def pose_only_steps(idx, e_idx, it, epoch):
        """``refine_steps - 1`` steps of the batch's poses alone (the avatar frozen)."""
        o = optims[-1]
        with torch.no_grad():
            decoded = model.decode(it < warm)
        for _ in range(pose_steps):
            pose, trans = frame_motion(idx, e_idx)
            _, _, terms = photometric(idx, pose, trans, e_idx, it, epoch, decoded)
            o.optimizer.zero_grad(set_to_none=True)
            weighted(add_prior(terms, idx, pose, trans)).backward()
            o.step()
        o.optimizer.zero_grad(set_to_none=True)

    def refit(epoch):
        """Fit every training frame's pose to its image with the avatar frozen; the
        embeddings take the change (the knots' correction stays)."""
        every = torch.arange(n)
        with torch.no_grad():
            pose, trans = frame_motion(every, ext)
        r = refine_poses(model, images, K, ext, pose, trans, iterations=train_cfg.refit_iters,
                         loss_cfg=train_cfg, lr=train_cfg.lr_pose, backend=train_cfg.backend,
                         bg=bg, expression=model.frame_expression(every))
        with torch.no_grad():
            dp, dt = r.pose - pose, r.trans - trans
            if not train_cfg.refine_depth:
                dt = dt - along_axis(dt, ext)
            model.pose_embed.weight += dp.reshape(n, -1)
            model.trans_embed.weight += dt
        if train_cfg.refine_mean_zero:
            model.center_motion(est_pose, est_trans, train_cfg.refine_mean_zero_rotations)
        log(f"stage 1 epoch {epoch + 1}: poses fitted to the frozen avatar, "
            f"{train_cfg.refit_iters} steps a frame: loss {float(r.loss_before.mean()):.5f} "
            f"-> {float(r.loss_after.mean()):.5f}, {r.kept_initial} of {n} frames left as "
            f"they were, {r.seconds:.0f} s")

    def step(idx, it, epoch):
        e_idx = ext if ext.ndim == 2 else ext[idx]
        if refit_on and epoch == train_cfg.refit_epoch and it == epoch * iters_per_epoch:
            refit(epoch)
        if pose_steps and epoch >= train_cfg.refine_start:
            pose_only_steps(idx, e_idx, it, epoch)
        pose, trans = frame_motion(idx, e_idx)
        extras: dict = {}
        ren, gt, terms = photometric(idx, pose, trans, e_idx, it, epoch, metrics=extras)
        d = ren.decoded
        terms["offset"] = (offset_weight(train_cfg, epoch), (d.offsets ** 2).sum(-1).mean())
        terms["scale"] = (train_cfg.w_scale, d.scales.mean())
        terms["feature"] = (train_cfg.w_feature, mean_square(model.features))
        return ren.images, gt, add_prior(terms, idx, pose, trans), ren.timings, extras

    summary = fit(stage=1, model=model, n_frames=n, epochs=e,
               batch_size=train_cfg.batch_size, seed=train_cfg.seed,
               ckpt_every=train_cfg.ckpt_every, optims=optims, step=step,
               ckpt=checkpoint_path(out, 1), history_file=history_path(out, 1), log=log,
               resume=resume, progress=progress, stop_after=stop_after, time_limit=time_limit)
    summary["notes"] = list(subject.notes)  # e.g. which pose file was read
    return summary
