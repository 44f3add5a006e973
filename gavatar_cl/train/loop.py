"""The training loop both stages share: epochs of shuffled frames, the weighted loss, the NaN
stop, per-epoch learning-rate steps, checkpoints and exact resume, logs and history."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from gavatar_cl.data import io
from gavatar_cl.eval.metrics import psnr, psnr_from_mse
from gavatar_cl.runs import (
    Log,
    RunError,
    model_config_dict,
    read_checkpoint,
    write_checkpoint,
)
from gavatar_cl.train.allocator import keep_freed_memory
from gavatar_cl.train.distributed import Dist, DistError, current
from gavatar_cl.train.losses import weighted

#: One iteration: (frame indices, iteration, epoch) -> (prediction [B,3,H,W], truth,
#: {term: (weight, value)}, {phase: seconds}[, extras]); extras (optional): {"mse": the
#: per-image mean squared error of the prediction clamped to [0, 1]} where the loss pass
#: gave it already (the PSNR then costs no pass of its own).
StepFn = Callable[[torch.Tensor, int, int], tuple]


class TrainingError(RunError):
    """Training cannot go on: a non-finite loss (naming the iteration and the last good
    checkpoint) or unusable LPIPS weights. A :class:`~gavatar_cl.runs.RunError`, so whoever
    runs a job on a run folder catches both."""


@dataclasses.dataclass
class Optim:
    """An optimizer with its per-epoch scheduler, saved under ``name``."""

    name: str
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
    #: neither the optimizer nor its scheduler steps before this epoch (the scheduler
    #: counts the epochs from it)
    start_epoch: int = 0
    #: called after each of its steps (e.g. to project the parameters onto a constraint)
    after_step: Callable[[], None] | None = None

    def step(self) -> None:
        """One optimizer step, then ``after_step``."""
        self.optimizer.step()
        if self.after_step is not None:
            self.after_step()


def adam(groups: list[dict]) -> torch.optim.Adam:
    """Adam over parameter ``groups``, on torch's fused kernel where every parameter is a
    dense float CPU tensor: one pass per tensor instead of about ten ops (the demo's
    optimizer step several times faster, bench/train_ab.py), the same update up to float
    rounding (a few ulp per step) and as deterministic."""
    params = [p for g in groups for p in g["params"]]
    fused = all(p.device.type == "cpu" and p.dtype in (torch.float32, torch.float64)
                and p.layout == torch.strided for p in params)
    return torch.optim.Adam(groups, fused=fused or None)


def milestones(epochs: int) -> list[int]:
    """The paper's x0.1 steps at epochs 66 and 133 of 200, scaled to ``epochs``."""
    return sorted({max(1, round(epochs * 66 / 200)), max(1, round(epochs * 133 / 200))})


def _perm(seed: int, epoch: int, n: int) -> torch.Tensor:
    # Each epoch's frame order depends only on (seed, epoch): a resumed run sees the same one.
    g = torch.Generator().manual_seed(seed * 100003 + epoch)
    return torch.randperm(n, generator=g)


def fit(*, stage: int, model: torch.nn.Module, n_frames: int, epochs: int,
        batch_size: int, seed: int, ckpt_every: int, optims: list[Optim], step: StepFn,
        ckpt: Path, history_file: Path, log: Log, resume: bool, progress: bool,
        stop_after: int | None, lr_warmup: int = 0, dist: Dist | None = None,
        time_limit: float | None = None) -> dict:
    """Run (or resume) one stage. Returns a summary dict; raises :class:`TrainingError` on
    a non-finite loss, naming the iteration and the last good checkpoint.

    ``time_limit``: stop (with a checkpoint, as ``stop_after`` does) at the first iteration
    end past this many seconds of this session's loop: a wall-clock cap on the stage.

    ``lr_warmup``: the first iterations' learning rates ramp linearly up to the schedule's
    (Adam's first steps are full-sized whatever the gradient, which would knock a trained
    network off its optimum when a new stage starts).

    ``dist``: the ranks of a distributed job (default :func:`~.distributed.current`);
    ``batch_size`` is then per rank, each global batch of ``world * batch_size`` frames is
    split over the ranks and their gradients summed: the same iterations as one process
    with the global batch. Rank 0 writes the checkpoint, history, log and progress bar.

    The process's C allocator then keeps freed memory for reuse
    (:func:`~.allocator.keep_freed_memory`): every iteration frees and allocates the same
    blocks again."""
    keep_freed_memory()
    dist = dist or current()
    global_batch = batch_size * dist.world
    iters_per_epoch = -(-n_frames // global_batch)
    total = epochs * iters_per_epoch
    it, history = 0, []
    if resume and ckpt.is_file():
        ck = read_checkpoint(ckpt, model, stage)
        if ck.get("world_size", 1) != dist.world:
            raise RunError(f"{ckpt}: written by a job of {ck.get('world_size', 1)} rank(s), "
                           f"resumed with {dist.world}: the global batch (and so the "
                           f"schedule) would change; resume with the same number of ranks")
        model.load_state_dict(ck["model"])
        for o in optims:
            o.optimizer.load_state_dict(ck["optimizers"][o.name])
            if o.scheduler is not None:
                o.scheduler.load_state_dict(ck["schedulers"][o.name])
        torch.set_rng_state(ck["rng"])
        it = ck["iteration"]
        if history_file.is_file():
            history = io.read_json(history_file)["iterations"][:it]
        log(f"stage {stage}: resumed at iteration {it} from {ckpt}")
    last_good = ckpt if resume and ckpt.is_file() else None

    dense = [p for o in optims if not isinstance(o.optimizer, torch.optim.SparseAdam)
             for g in o.optimizer.param_groups for p in g["params"]]
    sparse = [p for o in optims if isinstance(o.optimizer, torch.optim.SparseAdam)
              for g in o.optimizer.param_groups for p in g["params"]]

    def save(iteration: int) -> None:
        nonlocal last_good
        dist.check_in_sync(model, iteration)
        if not dist.is_main:
            last_good = ckpt
            return
        write_checkpoint(ckpt, {
            "stage": stage, "iteration": iteration, "total_iterations": total,
            "model": model.state_dict(),
            "optimizers": {o.name: o.optimizer.state_dict() for o in optims},
            "schedulers": {o.name: o.scheduler.state_dict() for o in optims if o.scheduler},
            "rng": torch.get_rng_state(), "body": model.body.name,
            "num_gaussians": model.num_gaussians,
            "model_config": model_config_dict(model.config), "world_size": dist.world})
        io.write_json(history_file, {"stage": stage, "iterations_per_epoch": iters_per_epoch,
                                     "iterations": history})
        last_good = ckpt

    stop = total if stop_after is None else min(total, stop_after)
    bar = tqdm(total=total, initial=it, disable=not (progress and dist.is_main),
               desc=f"stage {stage}",
               dynamic_ncols=True)
    t_start = time.perf_counter()
    try:
        while it < stop:
            epoch, k = divmod(it, iters_per_epoch)
            batch = _perm(seed, epoch, n_frames)[k * global_batch:(k + 1) * global_batch]
            idx, share = dist.shard(batch)
            model.train()
            t0 = time.perf_counter()
            pred, gt, terms, timings, *extras = step(idx, it, epoch)
            loss = weighted(terms)
            mse = extras[0].get("mse") if extras else None
            with torch.no_grad():
                p = psnr(pred.detach().clamp(0, 1), gt) if mse is None else psnr_from_mse(mse)
                p = float(p if p.numel() == 1 else p.mean())  # one image's mean: itself
            # the global batch's mean over the ranks (one process: the values themselves)
            metrics = dist.reduce_metrics(
                {"loss": loss.item(), **{k: v.item() for k, (_, v) in terms.items()},
                 "psnr": p}, share)
            t1 = time.perf_counter()
            if not np.isfinite(metrics["loss"]):
                bad = [k for k in terms if not np.isfinite(metrics[k])]
                raise TrainingError(
                    f"stage {stage}: loss is {metrics['loss']} at iteration {it} (epoch {epoch}; "
                    f"non-finite terms: {', '.join(bad) or 'none'}); last good checkpoint: "
                    f"{last_good or 'none written yet'}. Likely causes: a learning rate too "
                    f"high, or a frame whose pose puts the body behind the camera")
            for o in optims:
                o.optimizer.zero_grad(set_to_none=True)
            if dist.active:  # each rank's share of the global batch's mean
                (loss * share).backward()
                t_ar = time.perf_counter()
                dist.reduce_grads(dense, sparse, idx, share)
                timings = {**timings, "allreduce": time.perf_counter() - t_ar}
            else:
                loss.backward()
            t2 = time.perf_counter()
            ramp = min(1.0, (it + 1) / lr_warmup) if lr_warmup else 1.0
            for o in optims:
                if epoch < o.start_epoch:
                    continue
                saved = [g["lr"] for g in o.optimizer.param_groups]
                for g in o.optimizer.param_groups:
                    g["lr"] *= ramp
                o.step()
                for g, lr in zip(o.optimizer.param_groups, saved, strict=True):
                    g["lr"] = lr  # the scheduler's state stays as if unramped
            t3 = time.perf_counter()
            it += 1
            if it % iters_per_epoch == 0:
                for o in optims:  # per epoch, not per iteration (the original's defect)
                    if o.scheduler is not None and epoch >= o.start_epoch:
                        o.scheduler.step()
            p = metrics["psnr"]
            ar = timings.pop("allreduce", None)
            rec = {"iteration": it, "epoch": epoch, **metrics,
                   "time": {**timings, "loss": t1 - t0 - sum(timings.values()),
                            "backward": t2 - t1 - (ar or 0.0),
                            **({"allreduce": ar} if ar is not None else {}),
                            "optimizer": t3 - t2, "total": t3 - t0}}
            history.append(rec)
            bar.set_postfix(loss=f"{metrics['loss']:.4f}", psnr=f"{p:.2f}")
            bar.update(1)
            if it % iters_per_epoch == 0 or it == stop:
                ep = [h for h in history if h["epoch"] == epoch]
                lr = optims[0].optimizer.param_groups[0]["lr"]
                log(f"stage {stage} epoch {epoch + 1}/{epochs} iter {it}: loss "
                    f"{np.mean([h['loss'] for h in ep]):.5f} PSNR "
                    f"{np.mean([h['psnr'] for h in ep]):.2f} dB, "
                    f"{np.mean([h['time']['total'] for h in ep]):.3f} s/iter, lr {lr:.2e}")
            if ckpt_every and it % ckpt_every == 0 and it < stop:
                save(it)
            # one process only: ranks that disagreed on stopping would deadlock
            if (time_limit is not None and not dist.active
                    and time.perf_counter() - t_start >= time_limit):
                break
    except DistError as exc:
        raise DistError(f"stage {stage}, iteration {it}: {exc}; last good checkpoint: "
                        f"{last_good or 'none written yet'} (continue with --resume)") from None
    finally:
        bar.close()
    save(it)
    dist.barrier("the end-of-stage barrier")  # the next stage reads rank 0's checkpoint
    wall = time.perf_counter() - t_start
    log(f"stage {stage}: checkpoint {ckpt} at iteration {it}/{total} ({wall:.1f} s this "
        f"session)")
    recent = history[-min(len(history), 20):]
    phases = {k: float(np.median([h["time"][k] for h in recent])) for k in recent[0]["time"]} \
        if recent else {}
    return {"stage": stage, "iterations": it, "total_iterations": total,
            "loss": history[-1]["loss"] if history else None,
            "psnr": history[-1]["psnr"] if history else None, "seconds": wall,
            "time_per_iteration": phases, "num_gaussians": model.num_gaussians}
