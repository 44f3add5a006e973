"""Stage-1 training: feature tensor, decoder and (optionally) per-frame motion refinement.

A run folder holds ``config.json`` (data folder, model and training options), ``train.log``
(plain text), ``history.json`` (per-iteration losses, PSNR and phase timings) and
``checkpoint.pt`` (model, optimizer, scheduler, RNG state and position, written atomically
every ``ckpt_every`` iterations and at the end), from which ``resume=True`` continues
exactly. The learning rate steps per *epoch* (x0.1 at 1/3 and 2/3 of the epochs); the
original stepped per iteration, so its rate fell 100x after 133 iterations.
"""

from __future__ import annotations

import dataclasses
import io as _io
import json
import math
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from gavatar_cl.avatar.model import AvatarConfig, AvatarModel
from gavatar_cl.data import io, load_subject
from gavatar_cl.eval.metrics import psnr, ssim

CHECKPOINT = "checkpoint.pt"
_FORMAT = "gavatar-stage1-v1"


class TrainingError(RuntimeError):
    """Training cannot go on (NaN loss, bad checkpoint); the message says why."""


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
    w_l1: float = 0.8
    w_dssim: float = 0.2
    w_offset: float = 10.0
    offset_decay: float = 0.85  #: per ``offset_decay_epochs`` (20 of the paper's 200)
    w_scale: float = 0.03
    w_feature: float = 1.0
    scale_warmup_iters: int | None = None  #: None: 1000 of the paper's 200 epochs, scaled
    ckpt_every: int = 200
    seed: int = 0


def _offset_step(epochs: int) -> int:
    # The paper decays every 20 of 200 epochs; keep the same number of decays.
    return max(1, round(20 * epochs / 200))


def split_tensors(split, size: int, num_joints: int):
    """(images [N,3,S,S] in [0,1], K [3,3] at size S, extrinsics [4,4] or [N,4,4],
    pose [N,J,3], trans [N,3]) of a dataset split, resized to ``size``."""
    h, w = split.image_size
    imgs = split.images()
    if (h, w) != (size, size):
        imgs = np.stack([cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
                         for im in imgs])
    images = torch.from_numpy(imgs).float().permute(0, 3, 1, 2) / 255
    K = torch.as_tensor(split.intrinsic, dtype=torch.float64).clone()
    K[0] *= size / w
    K[1] *= size / h
    ext = torch.as_tensor(split.extrinsics, dtype=torch.float64)
    if ext.ndim == 3 and ext.shape[0] > 1 and bool((ext == ext[:1]).all()):
        ext = ext[0]
    elif ext.ndim == 3 and ext.shape[0] == 1:
        ext = ext[0]
    pose = torch.as_tensor(split.body_pose, dtype=torch.float32).reshape(len(split), -1, 3)
    if pose.shape[1] != num_joints:
        raise TrainingError(f"{split.folder}: poses have {pose.shape[1]} joints, the body "
                            f"model has {num_joints}")
    trans = torch.as_tensor(split.trans, dtype=torch.float32)
    return images, K, ext, pose, trans


def _body(subject):
    if subject.body_model_name == "anny":
        return subject.body_model(shape_space=False)
    return subject.body_model()


def build_model(subject, model_cfg: AvatarConfig) -> AvatarModel:
    body = _body(subject)
    tr = subject["train"]
    pose = torch.as_tensor(tr.body_pose, dtype=torch.float32).reshape(len(tr), -1, 3)
    trans = torch.as_tensor(tr.trans, dtype=torch.float32)
    return AvatarModel(body, model_cfg, pose, trans)


def load_run(run: str | os.PathLike, data: str | os.PathLike | None = None):
    """(model with the checkpoint's weights, config dict, subject) of a run folder."""
    run = Path(run)
    try:
        cfg = json.loads((run / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise TrainingError(f"{run}: not a training run (config.json: {exc})") from None
    subject = load_subject(data or cfg["data"])
    model = build_model(subject, AvatarConfig(**cfg["model"]))
    ck = _read_checkpoint(run / CHECKPOINT)
    if ck["body"] != model.body.name or ck["num_gaussians"] != model.num_gaussians:
        raise TrainingError(f"{run / CHECKPOINT}: made for body {ck['body']!r} with "
                            f"{ck['num_gaussians']} Gaussians, the data gives "
                            f"{model.body.name!r} with {model.num_gaussians}")
    model.load_state_dict(ck["model"])
    model.eval()
    return model, cfg, subject


def _read_checkpoint(path: Path) -> dict:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise TrainingError(f"{path}: no checkpoint") from None
    except Exception as exc:  # a truncated or foreign file
        raise TrainingError(f"{path}: corrupt or unreadable checkpoint ({exc})") from None
    if not isinstance(ck, dict) or ck.get("format") != _FORMAT:
        raise TrainingError(f"{path}: not a {_FORMAT} checkpoint")
    return ck


def _write_checkpoint(path: Path, state: dict) -> None:
    buf = _io.BytesIO()
    torch.save(state, buf)
    io.write_bytes(path, buf.getvalue())  # atomic: temp file + os.replace


class _Log:
    def __init__(self, path: Path):
        self.path = path

    def __call__(self, msg: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}\n"
        with open(self.path, "a") as f:
            f.write(line)


def _perm(seed: int, epoch: int, n: int) -> torch.Tensor:
    # Each epoch's frame order depends only on (seed, epoch): a resumed run sees the same one.
    g = torch.Generator().manual_seed(seed * 100003 + epoch)
    return torch.randperm(n, generator=g)


def train_stage1(data: str | os.PathLike, out: str | os.PathLike, train_cfg: TrainConfig,
                 model_cfg: AvatarConfig, *, resume: bool = False, progress: bool = True,
                 stop_after: int | None = None) -> dict:
    """Train stage 1. Returns a summary dict (iterations, final loss and PSNR, timings).

    Args:
        data: subject folder (:func:`gavatar_cl.data.load_subject`).
        out: run folder (created).
        resume: continue from ``out/checkpoint.pt`` (the stored config wins).
        stop_after: stop (with a checkpoint) after this many iterations in total, as if
            killed there; used to test resuming.
    Raises:
        TrainingError: NaN/Inf loss (naming the iteration and the last good checkpoint), or
            a missing, corrupt or mismatched checkpoint on resume.
    """
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ck_path = out / CHECKPOINT
    if resume:
        cfg = json.loads((out / "config.json").read_text())
        train_cfg = TrainConfig(**cfg["train"])
        model_cfg = AvatarConfig(**cfg["model"])
        data = cfg["data"]
    subject = load_subject(data, splits=["train"])
    tr = subject["train"]
    size = train_cfg.image_size or tr.image_size[0]
    torch.manual_seed(train_cfg.seed)  # the initial weights depend on the seed only
    model = build_model(subject, model_cfg)
    images, K, ext, _, _ = split_tensors(tr, size, model.body.num_joints)
    n = len(tr)
    cfg = {"data": str(Path(data).resolve()), "image_size": size, "backend": train_cfg.backend,
           "train": dataclasses.asdict(train_cfg), "model": dataclasses.asdict(model_cfg)}
    if not resume:
        io.write_json(out / "config.json", cfg)
        for name in ("train.log", "history.json"):
            (out / name).unlink(missing_ok=True)
    log = _Log(out / "train.log")

    groups = [{"params": model.network_parameters(), "lr": train_cfg.lr_network,
               "name": "network"},
              {"params": [model.features], "lr": train_cfg.lr_features, "name": "features"}]
    opt = torch.optim.Adam(groups)
    e = train_cfg.epochs
    milestones = sorted({max(1, e // 3), max(1, 2 * e // 3)})
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=milestones, gamma=0.1)
    # Motion refinement: SparseAdam updates only the batch's frames (see AvatarModel).
    opt_pose = torch.optim.SparseAdam(
        [model.pose_embed.weight, model.trans_embed.weight], lr=train_cfg.lr_pose) \
        if model_cfg.motion_refinement else None
    sched_pose = torch.optim.lr_scheduler.MultiStepLR(
        opt_pose, milestones=milestones, gamma=0.1) if opt_pose else None
    iters_per_epoch = math.ceil(n / train_cfg.batch_size)
    total = e * iters_per_epoch
    warm = train_cfg.scale_warmup_iters
    if warm is None:  # the paper's 1000 iterations of 200 epochs x 228 frames / 2
        warm = round(1000 * total / (200 * 228))
    it, history = 0, []
    if resume:
        ck = _read_checkpoint(ck_path)
        if ck["num_gaussians"] != model.num_gaussians or ck["body"] != model.body.name:
            raise TrainingError(f"{ck_path}: checkpoint of another model "
                                f"({ck['body']}, {ck['num_gaussians']} Gaussians)")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        if opt_pose is not None:
            opt_pose.load_state_dict(ck["pose_optimizer"])
            sched_pose.load_state_dict(ck["pose_scheduler"])
        torch.set_rng_state(ck["rng"])
        it = ck["iteration"]
        hp = out / "history.json"
        history = json.loads(hp.read_text())["iterations"][:it] if hp.is_file() else []
        log(f"resumed at iteration {it} from {ck_path}")
    else:
        log(f"stage 1: data {cfg['data']}, {n} train frames at {size}x{size}, "
            f"{model.num_gaussians} Gaussians (UV {model_cfg.query_res}), backend "
            f"{train_cfg.backend}, {e} epochs x {iters_per_epoch} iterations, batch "
            f"{train_cfg.batch_size}, scale warm-up {warm} iterations, motion refinement "
            f"{'on' if model_cfg.motion_refinement else 'off'}")
        log("LPIPS: off (no local weights; nothing is downloaded)")
    last_good = ck_path if resume else None

    def save(iteration: int) -> None:
        nonlocal last_good
        _write_checkpoint(ck_path, {
            "format": _FORMAT, "iteration": iteration, "model": model.state_dict(),
            "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
            "pose_optimizer": opt_pose.state_dict() if opt_pose else None,
            "pose_scheduler": sched_pose.state_dict() if sched_pose else None,
            "rng": torch.get_rng_state(), "body": model.body.name,
            "num_gaussians": model.num_gaussians})
        io.write_json(out / "history.json", {"iterations": history})
        last_good = ck_path

    stop = total if stop_after is None else min(total, stop_after)
    bar = tqdm(total=total, initial=it, disable=not progress, desc="stage 1",
               dynamic_ncols=True)
    t_start = time.perf_counter()
    try:
        while it < stop:
            epoch, k = divmod(it, iters_per_epoch)
            perm = _perm(train_cfg.seed, epoch, n)
            idx = perm[k * train_cfg.batch_size:(k + 1) * train_cfg.batch_size]
            model.train()
            t0 = time.perf_counter()
            ren = model.render(idx, K, ext if ext.ndim == 2 else ext[idx], size, size,
                               backend=train_cfg.backend, warmup=it < warm)
            t1 = time.perf_counter()
            gt = images[idx]
            pred = ren.images
            l1 = (pred - gt).abs().mean()
            dssim = 1 - ssim(pred, gt).mean()
            w_off = train_cfg.w_offset * train_cfg.offset_decay ** (epoch // _offset_step(e))
            l_off = (ren.decoded.offsets ** 2).sum(-1).mean()
            l_scale = ren.decoded.scales.mean()
            l_feat = (model.features ** 2).mean()
            loss = (train_cfg.w_l1 * l1 + train_cfg.w_dssim * dssim + w_off * l_off
                    + train_cfg.w_scale * l_scale + train_cfg.w_feature * l_feat)
            t2 = time.perf_counter()
            if not bool(torch.isfinite(loss)):
                raise TrainingError(
                    f"loss is {loss.item()} at iteration {it} (epoch {epoch}); last good "
                    f"checkpoint: {last_good or 'none written yet'}. Likely causes: a "
                    f"learning rate too high, or a frame whose pose puts the body behind "
                    f"the camera")
            opt.zero_grad(set_to_none=True)
            if opt_pose is not None:
                opt_pose.zero_grad(set_to_none=True)
            loss.backward()
            t3 = time.perf_counter()
            opt.step()
            if opt_pose is not None:
                opt_pose.step()
            t4 = time.perf_counter()
            it += 1
            if it % iters_per_epoch == 0:
                sched.step()  # per epoch, not per iteration
                if sched_pose is not None:
                    sched_pose.step()
            with torch.no_grad():
                p = float(psnr(pred.clamp(0, 1), gt).mean())
            rec = {"iteration": it, "epoch": epoch, "loss": loss.item(), "l1": l1.item(),
                   "dssim": dssim.item(), "offset": l_off.item(), "scale": l_scale.item(),
                   "feature": l_feat.item(), "psnr": p,
                   "time": {**ren.timings, "loss": t2 - t1, "backward": t3 - t2,
                            "optimizer": t4 - t3, "total": t4 - t0}}
            history.append(rec)
            bar.set_postfix(loss=f"{loss.item():.4f}", psnr=f"{p:.2f}")
            bar.update(1)
            if it % iters_per_epoch == 0 or it == stop:
                ep = [h for h in history if h["epoch"] == epoch]
                log(f"epoch {epoch + 1}/{e} iter {it}: loss {np.mean([h['loss'] for h in ep]):.5f}"
                    f" PSNR {np.mean([h['psnr'] for h in ep]):.2f} dB, "
                    f"{np.mean([h['time']['total'] for h in ep]):.3f} s/iter, "
                    f"lr {opt.param_groups[0]['lr']:.2e}")
            if train_cfg.ckpt_every and it % train_cfg.ckpt_every == 0 and it < stop:
                save(it)
    finally:
        bar.close()
    save(it)
    wall = time.perf_counter() - t_start
    log(f"checkpoint {ck_path} at iteration {it} ({wall:.1f} s this session)")
    recent = history[-min(len(history), 20):]
    phases = {k: float(np.mean([h["time"][k] for h in recent])) for k in recent[0]["time"]} \
        if recent else {}
    return {"iterations": it, "total_iterations": total,
            "loss": history[-1]["loss"] if history else None,
            "psnr": history[-1]["psnr"] if history else None, "seconds": wall,
            "time_per_iteration": phases, "num_gaussians": model.num_gaussians}
