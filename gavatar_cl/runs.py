"""Run folders: configuration, checkpoints, logs, and loading a trained avatar.

Below the jobs that use a run (training, evaluation, animation, export); above the data
and the avatar model.

A run folder holds::

    config.json            data folder, image size, backend, model and per-stage options
    train.log              plain-text log of both stages
    stage1.pt, stage2.pt   checkpoints (model, optimizers, schedulers, RNG, position),
                           written atomically every N iterations and at the end of a stage
    history_stage1.json    per-iteration losses, PSNR and phase timings (and stage 2's)
    export/                the between-stage export: poses and position maps per split
    eval/stage1, stage2    metrics JSON and image grids (``gavatar eval``)
    animate/               rendered motions (``gavatar animate``)
"""

from __future__ import annotations

import dataclasses
import io as _io
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from gavatar_cl.avatar.model import AvatarConfig, AvatarModel
from gavatar_cl.body.spec import BODIES, UV_HINT, BodySpec, override
from gavatar_cl.data import io, load_subject
from gavatar_cl.data.dataset import background_colour
from gavatar_cl.data.masks import composite

FORMAT = "gavatar-run-v1"


class RunError(RuntimeError):
    """A run folder cannot be used for what was asked: not a run, no or a corrupt
    checkpoint, one made for another body or configuration, a missing between-stage export,
    a stage not yet finished. Raised by training, evaluation, animation and export alike;
    training's own failures are the subclass :class:`gavatar_cl.train.TrainingError`."""


def checkpoint_path(run: str | os.PathLike, stage: int) -> Path:
    return Path(run) / f"stage{stage}.pt"


def history_path(run: str | os.PathLike, stage: int) -> Path:
    return Path(run) / f"history_stage{stage}.json"


def read_config(run: str | os.PathLike) -> dict:
    run = Path(run)
    try:
        return json.loads((run / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise RunError(f"{run}: not a training run (config.json: {exc})") from None


def scaled_intrinsics(split, size: int) -> torch.Tensor:
    """A split's K [3, 3] (float64) for renders of ``size`` x ``size``, rescaled per axis."""
    h, w = split.image_size
    K = torch.as_tensor(split.intrinsic, dtype=torch.float64).clone()
    K[0] *= size / w
    K[1] *= size / h
    return K


def split_tensors(split, size: int, num_joints: int, mask: str = "none",
                  background=(255, 255, 255)):
    """(images [N,3,S,S] in [0,1], K [3,3] at size S, extrinsics [4,4] or [N,4,4],
    pose [N,J,3], trans [N,3]) of a dataset split, resized to ``size``.

    Each frame is composited onto ``background`` (RGB 0..255) with its mask under ``mask``
    (:mod:`gavatar_cl.data.masks`: binary, soft or none) at its own size, then resized."""
    h, w = split.image_size
    frames = []
    for i in range(len(split)):
        im = split.image(i)
        if mask == "none":  # the frames as they are: resized as 8-bit images, as before
            if (h, w) != (size, size):
                im = cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
            frames.append(im.astype(np.float32) / 255)
            continue
        im = composite(im, split.mask(i), mask, background)
        if (h, w) != (size, size):
            im = cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
        frames.append(im)
    images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()
    K = scaled_intrinsics(split, size)
    ext = torch.as_tensor(split.extrinsics, dtype=torch.float64)
    if ext.ndim == 3 and (ext.shape[0] == 1 or bool((ext == ext[:1]).all())):
        ext = ext[0]  # a static camera
    pose = torch.as_tensor(split.body_pose, dtype=torch.float32).reshape(len(split), -1, 3)
    if pose.shape[1] != num_joints:
        raise RunError(f"{split.folder}: poses have {pose.shape[1]} joints, the body "
                       f"model has {num_joints}")
    trans = torch.as_tensor(split.trans, dtype=torch.float32)
    return images, K, ext, pose, trans


def body_spec(subject, spec: BodySpec | None = None) -> BodySpec:
    """The body model a run on ``subject`` uses: ``spec`` (from ``--body/--smpl/--gender
    /--uv``), else the subject's (SMPL/SMPL-X from ``$GAVATAR_SMPL_DIR``)."""
    name = subject.body_model_name
    if spec is None:
        spec = BodySpec(name if name in BODIES else "anny")
    if spec.type is None:  # --smpl/--uv without --body: the data's body
        spec = dataclasses.replace(spec, type=name)
    if spec.type != name:
        raise RunError(f"{subject.root}: the poses are for the {name} body model, not "
                            f"{spec.type}: pass --body {name}")
    return spec


def _body(subject, spec: BodySpec | None):
    if subject.body_model_name == "anny":
        return subject.body_model(shape_space=False)
    body = subject.body_model(spec)
    if body.uvs is None:
        raise RunError(f"{body.source}: {UV_HINT}")
    return body


def build_model(subject, model_cfg: AvatarConfig, spec: BodySpec | None = None
                ) -> AvatarModel:
    """A fresh model for ``subject`` (its body model, shaped by its betas, and its
    training poses; SMPL-X expressions when the pose file has them)."""
    body = _body(subject, spec)
    tr = subject["train"]
    pose = torch.as_tensor(tr.body_pose, dtype=torch.float32).reshape(len(tr), -1, 3)
    trans = torch.as_tensor(tr.trans, dtype=torch.float32)
    expr = None if tr.expression is None else torch.as_tensor(tr.expression)
    return AvatarModel(body, model_cfg, pose, trans, train_expression=expr)


def read_checkpoint(path: Path, model: AvatarModel | None = None, stage: int | None = None) -> dict:
    """Read and check a checkpoint: refuses a corrupt file, another format, another stage,
    or (given ``model``) another body model, Gaussian count or model configuration."""
    try:
        ck = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise RunError(f"{path}: no checkpoint") from None
    except Exception as exc:  # a truncated or foreign file
        raise RunError(f"{path}: corrupt or unreadable checkpoint ({exc})") from None
    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise RunError(f"{path}: not a {FORMAT} checkpoint")
    if stage is not None and ck.get("stage") != stage:
        raise RunError(f"{path}: a stage-{ck.get('stage')} checkpoint, expected stage {stage}")
    if model is not None:
        if ck["body"] != model.body.name or ck["num_gaussians"] != model.num_gaussians:
            raise RunError(f"{path}: made for body {ck['body']!r} with "
                           f"{ck['num_gaussians']} Gaussians; this data and configuration "
                           f"give {model.body.name!r} with {model.num_gaussians}")
        stored = ck.get("model_config")
        if isinstance(stored, dict):  # an option added since takes its default
            stored = {**model_config_dict(AvatarConfig()), **stored}
        if stored != model_config_dict(model.config):
            raise RunError(f"{path}: made with model options {ck.get('model_config')}, "
                           f"not {model_config_dict(model.config)}")
    return ck


def model_config_dict(cfg: AvatarConfig) -> dict:
    return dataclasses.asdict(cfg)


def write_checkpoint(path: Path, state: dict) -> None:
    buf = _io.BytesIO()
    torch.save({"format": FORMAT, **state}, buf)
    io.write_bytes(path, buf.getvalue())  # atomic: temp file + os.replace


def latest_stage(run: str | os.PathLike) -> int | None:
    """The highest stage with a checkpoint in ``run`` (None: none)."""
    for s in (2, 1):
        if checkpoint_path(run, s).is_file():
            return s
    return None


def run_body_spec(run: Path, cfg: dict, smpl=None, uv=None) -> BodySpec | None:
    """The body model a run remembers (None: an older run, whose data says), with a moved
    model or UV file replaced by ``smpl`` / ``uv``; RunError naming the flag to pass
    when a remembered file is gone."""
    if "body" not in cfg:
        return None
    spec = override(BodySpec.from_json(cfg["body"]), smpl, uv)
    if smpl is not None or uv is not None:
        try:
            spec = spec.resolved()
        except FileNotFoundError as exc:
            raise RunError(str(exc)) from None
    try:
        spec.check_files(f"{run}")
    except FileNotFoundError as exc:
        raise RunError(str(exc)) from None
    return spec


def training_images(split, cfg: dict, size: int | None = None, num_joints: int = 0):
    """:func:`split_tensors` of ``split`` with the run's mask mode and background."""
    tr = cfg.get("train", {})
    return split_tensors(split, size or cfg["image_size"], num_joints,
                         tr.get("mask", "none"), tr.get("background", (255, 255, 255)))


def render_background(cfg: dict, subject=None) -> tuple[float, float, float]:
    """The run's background colour in [0, 1] (the data's, for runs that predate it)."""
    bg = cfg.get("train", {}).get("background")
    if bg is None:
        bg = background_colour(subject.metadata) if subject is not None else (255, 255, 255)
    return tuple(float(c) / 255 for c in bg)


def load_run(run: str | os.PathLike, data: str | os.PathLike | None = None,
             stage: int | None = None, *, smpl: str | os.PathLike | None = None,
             uv: str | os.PathLike | None = None) -> tuple[AvatarModel, dict, object]:
    """(model with a checkpoint's weights, in eval mode; config dict; subject) of a run.

    Args:
        data: the subject folder, if it moved since training.
        stage: 1 or 2; None for the latest stage trained.
        smpl, uv: the SMPL/SMPL-X model file and UV layout, if they moved since training
            (the run remembers them otherwise).
    """
    run = Path(run)
    cfg = read_config(run)
    if stage is None:
        stage = latest_stage(run)
        if stage is None:
            raise RunError(f"{run}: no checkpoint (stage1.pt or stage2.pt)")
    spec = run_body_spec(run, cfg, smpl, uv)
    subject = load_subject(data or cfg["data"], pose_file=cfg.get("train", {}).get("pose_file"))
    model = build_model(subject, AvatarConfig(**cfg["model"]), spec)
    ck = read_checkpoint(checkpoint_path(run, stage), model, stage)
    model.load_state_dict(ck["model"])
    model.use_pose_encoder = stage == 2
    model.eval()
    cfg = {**cfg, "stage": stage}
    return model, cfg, subject


class Log:
    """Appends time-stamped lines to ``train.log``."""

    def __init__(self, path: Path):
        self.path = path

    def __call__(self, msg: str) -> None:
        with open(self.path, "a") as f:
            f.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {msg}\n")
