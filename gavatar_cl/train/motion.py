"""Motion refinement: per-frame poses and translations optimised against the image loss.

Stage 1 refines the training poses jointly with the appearance (GaussianAvatar's joint
optimisation of motion and appearance; :func:`motion_optim` is its optimiser). Evaluation
refines estimated *test* poses with the avatar frozen (:func:`refine_poses`), as the
literature does for People-Snapshot, whose test poses are estimated too: without it a test
score measures the pose estimator's error as much as the avatar.
"""

from __future__ import annotations

import dataclasses
import time

import torch
from torch import nn

from gavatar_cl.avatar.model import AvatarModel
from gavatar_cl.eval.metrics import ssim
from gavatar_cl.train.loop import Optim, milestones
from gavatar_cl.train.losses import image_terms, weighted

#: Iterations per test frame of ``gavatar eval --refine-test-poses`` without a number
#: (the literature uses a few dozen to a few hundred).
DEFAULT_REFINE_ITERS = 50
#: Stage 1's pose learning rate (the paper's), also the test refinement's.
POSE_LR = 5e-3


def motion_optim(params: list[torch.Tensor], lr: float, epochs: int,
                 start: int = 0, decay: bool = True) -> Optim:
    """The optimiser of per-frame pose and translation embeddings (sparse: SparseAdam moves
    only the frames of the batch; dense Adam would keep moving the others on stale
    momentum), its rate x0.1 at the paper's milestones scaled to the ``epochs - start``
    epochs (steps) from ``start`` on (``decay=False``: a constant rate); before epoch
    ``start`` it does not step."""
    if not 0 <= start < epochs:
        raise ValueError(f"refine_start: must be in [0, {epochs}) (the epochs), got {start}")
    opt = torch.optim.SparseAdam(list(params), lr=lr)
    sched = torch.optim.lr_scheduler.MultiStepLR(
        opt, milestones=milestones(epochs - start), gamma=0.1) if decay else None
    return Optim("pose", opt, sched, start_epoch=start)


def prior_term(pose: torch.Tensor, trans: torch.Tensor, est_pose: torch.Tensor,
               est_trans: torch.Tensor) -> torch.Tensor:
    """The pull of refined poses toward the estimate: the squared distance of pose [B, J, 3]
    (axis-angle, radians, summed over the joints) and translation [B, 3] (metres) from the
    estimate's, averaged over the batch. Under Adam a joint whose image gradient is noise
    (too small to see at the render's size) would otherwise random-walk by about the
    learning rate every step; with this term it stays by the estimate."""
    return ((pose - est_pose) ** 2).sum((1, 2)).mean() + \
        ((trans - est_trans) ** 2).sum(1).mean()


@dataclasses.dataclass
class Refined:
    """The outcome of :func:`refine_poses`."""

    pose: torch.Tensor  #: [N, J, 3] the refined poses
    trans: torch.Tensor  #: [N, 3]
    loss_before: torch.Tensor  #: [N] each frame's image loss at the given poses
    loss_after: torch.Tensor  #: [N] at the returned poses (never above loss_before)
    iterations: int  #: per frame
    seconds: float
    kept_initial: int  #: frames whose refinement did not lower the loss (left as given)

    def summary(self) -> dict:
        """The record evaluation stores: whether it ran, iterations, losses, time."""
        return {"ran": True, "iterations": self.iterations, "frames": len(self.pose),
                "loss_before": float(self.loss_before.mean()),
                "loss_after": float(self.loss_after.mean()),
                "frames_left_as_given": self.kept_initial,
                "seconds": round(self.seconds, 2)}


def frame_loss(cfg, pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """The image loss of each frame [B] (L1 and D-SSIM at ``cfg``'s weights)."""
    return cfg.w_l1 * (pred - gt).abs().flatten(1).mean(1) + \
        cfg.w_dssim * (1 - ssim(pred, gt))


def refine_poses(model: AvatarModel, images: torch.Tensor, K: torch.Tensor,
                 extrinsics: torch.Tensor, pose: torch.Tensor, trans: torch.Tensor, *,
                 iterations: int, loss_cfg, lr: float = POSE_LR, backend: str | None = None,
                 bg=(1.0, 1.0, 1.0), expression: torch.Tensor | None = None,
                 chunk: int = 8) -> Refined:
    """Fit each frame's pose and translation to its image with the avatar frozen.

    Args:
        model: a trained avatar (stage 1 or 2; its parameters are not changed).
        images: [N, 3, S, S] the truth, as training saw it (composited, resized).
        K: [3, 3] intrinsics at S; extrinsics: [4, 4] or [N, 4, 4].
        pose, trans: [N, J, 3], [N, 3] the starting (estimated) poses.
        iterations: optimiser steps per frame (the learning rate falls x0.1 at the
            paper's milestones scaled to them).
        loss_cfg: the photometric weights (``w_l1``, ``w_dssim``): the run's stage 1.
        chunk: frames optimised together (independent: each frame's loss moves only its
            own pose).
    A frame whose loss the refinement did not lower keeps its given pose.
    """
    if iterations < 1:
        raise ValueError(f"iterations: must be >= 1, got {iterations}")
    t0 = time.perf_counter()
    n, size = images.shape[0], images.shape[-1]
    frozen = [(p, p.requires_grad) for p in model.parameters()]
    for p, _ in frozen:
        p.requires_grad_(False)
    try:
        decoded = None
        if not model.use_pose_encoder:  # stage 1's attributes do not depend on the pose
            with torch.no_grad():
                decoded = model.decode()
        out_pose, out_trans = pose.detach().clone().float(), trans.detach().clone().float()
        before, after = torch.zeros(n), torch.zeros(n)
        for s in range(0, n, chunk):
            sl = slice(s, min(n, s + chunk))
            b = sl.stop - sl.start
            ext = extrinsics if extrinsics.ndim == 2 else extrinsics[sl]
            expr = None if expression is None else expression[sl]
            gt = images[sl]
            pe = nn.Embedding(b, out_pose[sl].reshape(b, -1).shape[1], sparse=True)
            te = nn.Embedding(b, 3, sparse=True)
            with torch.no_grad():
                pe.weight.copy_(out_pose[sl].reshape(b, -1))
                te.weight.copy_(out_trans[sl])
            ids = torch.arange(b)

            def render(pe=pe, te=te, ids=ids, b=b, ext=ext, expr=expr):
                return model.render(None, K, ext, size, size, pose=pe(ids).view(b, -1, 3),
                                    trans=te(ids), backend=backend, bg=bg, decoded=decoded,
                                    expression=expr).images

            with torch.no_grad():
                before[sl] = frame_loss(loss_cfg, render(), gt)
            opt = motion_optim([pe.weight, te.weight], lr, iterations)
            for _ in range(iterations):
                loss = weighted(image_terms(loss_cfg, render(), gt, None, False, backend))
                opt.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                opt.optimizer.step()
                opt.scheduler.step()
            with torch.no_grad():
                got = frame_loss(loss_cfg, render(), gt)
                better = got < before[sl]
                out_pose[sl] = torch.where(better[:, None, None],
                                           pe.weight.view(b, -1, 3), out_pose[sl])
                out_trans[sl] = torch.where(better[:, None], te.weight, out_trans[sl])
                after[sl] = torch.minimum(got, before[sl])
    finally:
        for p, req in frozen:
            p.requires_grad_(req)
    return Refined(out_pose, out_trans, before, after, iterations,
                   time.perf_counter() - t0, int((after >= before).sum()))
