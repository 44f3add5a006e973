"""Stage 1's motion refinement and its controls: the knots' shared, temporally smooth
correction, the delayed start and the prior toward the estimated poses."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from gavatar_cl.app.cli import main
from gavatar_cl.avatar import AvatarConfig
from gavatar_cl.data import load_subject
from gavatar_cl.data.dataset import POSE_FILE, TRUE_POSE_FILE
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.runs import build_model, load_run, read_checkpoint, write_checkpoint
from gavatar_cl.train import train_stage1
from gavatar_cl.train.loop import TrainingError
from gavatar_cl.train.motion import motion_optim
from gavatar_cl.train.stage1 import TrainConfig

MODEL = dict(query_res=64, feat_channels=16, feat_res=32, mlp_width=32, mlp_depth=3,
             mlp_skip=2, encoder_width=8, encoder_depth=2, motion_refinement=True)
N_TRAIN = 6


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    """A tiny synthetic subject whose training poses are estimates (the truth beside)."""
    out = tmp_path_factory.mktemp("mr_subject")
    generate(out, SynthConfig(size=48, n_train=N_TRAIN, n_test=0, n_novel_pose=0,
                              n_novel_view=0, supersample=1), progress=False)
    tr = out / "train"
    shutil.copy(tr / POSE_FILE, tr / TRUE_POSE_FILE)
    d = dict(np.load(tr / POSE_FILE))
    g = np.random.default_rng(0)
    d["body_pose"] = (d["body_pose"] + np.deg2rad(4.0) * g.standard_normal(
        d["body_pose"].shape)).astype(np.float32)
    np.savez(tr / POSE_FILE, **d)
    meta = json.loads((out / "metadata.json").read_text())
    meta["poses"] = "estimated"
    meta["true_pose_file"] = TRUE_POSE_FILE
    (out / "metadata.json").write_text(json.dumps(meta))
    return out


def _train(subject, out, stop_after=None, model=None, **kw):
    cfg = TrainConfig(**{"epochs": 6, "scale_warmup_iters": 0, "ckpt_every": 0, **kw})
    train_stage1(subject, out, cfg, AvatarConfig(**{**MODEL, **(model or {})}),
                 progress=False, stop_after=stop_after)
    m, _, subj = load_run(out, stage=1)
    with torch.no_grad():
        pose, trans = m.frame_pose(torch.arange(N_TRAIN))
    tr = subj["train"]
    stored = torch.as_tensor(tr.body_pose, dtype=torch.float32).view(N_TRAIN, -1, 3)
    return pose - stored, trans - torch.as_tensor(tr.trans, dtype=torch.float32)


def test_knots_interpolate_a_shared_correction(subject):
    """With knots every 4 frames the correction of frame 4 is knot 1's, frame 2's the
    mean of knots 0 and 1, frame 5's 3/4 of knot 1 and 1/4 of knot 2; at start it is zero."""
    subj = load_subject(subject, splits=["train"])
    m = build_model(subj, AvatarConfig(**MODEL, motion_knots=4))
    assert m.pose_knots.num_embeddings == 3  # frames 0..5: knots at 0, 4 (and 8)
    base_p, base_t = (x.detach().clone() for x in m.frame_pose(torch.arange(N_TRAIN)))
    assert torch.equal(base_p, m.pose_embed.weight.detach().view(N_TRAIN, -1, 3))
    with torch.no_grad():
        for k in range(3):
            m.pose_knots.weight[k] = k + 1.0
            m.trans_knots.weight[k] = 10.0 * (k + 1)
    pose, trans = (x.detach() for x in m.frame_pose(torch.arange(N_TRAIN)))
    dp = (pose - base_p)[:, 0, 0]
    torch.testing.assert_close(dp, torch.tensor([1.0, 1.25, 1.5, 1.75, 2.0, 2.25]))
    torch.testing.assert_close((trans - base_t)[:, 1], 10.0 * torch.tensor(
        [1.0, 1.25, 1.5, 1.75, 2.0, 2.25]))
    assert len(m.motion_parameters()) == 4
    assert all(p.requires_grad for p in m.motion_parameters())


def test_knots_move_in_training_and_are_frozen_off(subject, tmp_path):
    _train(subject, tmp_path / "on", model={"motion_knots": 3}, epochs=2)
    ck = read_checkpoint(tmp_path / "on" / "stage1.pt")
    assert ck["model"]["pose_knots.weight"].abs().max() > 1e-4
    assert ck["model"]["trans_knots.weight"].abs().max() > 1e-5
    dp, dt = _train(subject, tmp_path / "off", model={"motion_knots": 3,
                                                      "motion_refinement": False}, epochs=1)
    assert float(dp.abs().max()) == 0.0 and float(dt.abs().max()) == 0.0


def test_delayed_start_leaves_poses_untouched_before(subject, tmp_path):
    """refine_start=3: after 3 epochs (3 x 6 iterations) the poses are the stored ones;
    one epoch later they have moved."""
    dp, dt = _train(subject, tmp_path / "r", refine_start=3, stop_after=3 * N_TRAIN)
    assert float(dp.abs().max()) == 0.0 and float(dt.abs().max()) == 0.0
    dp, dt = _train(subject, tmp_path / "r2", refine_start=3, stop_after=4 * N_TRAIN)
    assert float(dp.abs().max()) > 1e-3


def test_delayed_start_schedule_and_bad_value():
    w = torch.nn.Parameter(torch.zeros(4, 3))
    o = motion_optim([w], 5e-3, epochs=20, start=8)
    # the paper's steps at 66 and 133 of 200 epochs, over the 12 from epoch 8 on
    assert o.start_epoch == 8 and sorted(o.scheduler.milestones) == [4, 8]
    with pytest.raises(ValueError, match="refine_start"):
        motion_optim([w], 5e-3, epochs=20, start=20)


def test_refine_start_past_the_epochs_refused(subject, tmp_path):
    with pytest.raises(TrainingError, match="refine_start"):
        train_stage1(subject, tmp_path, TrainConfig(epochs=2, refine_start=2),
                     AvatarConfig(**MODEL), progress=False)


def test_prior_keeps_refined_poses_near_the_estimate(subject, tmp_path):
    """Without the prior Adam moves every joint by about its learning rate each step (many
    joints have no visible effect at 48 px); with a strong prior the refined poses stay
    within a fraction of that of the estimate."""
    free, free_t = _train(subject, tmp_path / "free")
    held, held_t = _train(subject, tmp_path / "held", w_pose_prior=100.0)
    rms = lambda x: float(x.pow(2).mean().sqrt())  # noqa: E731
    assert rms(free) > 3e-3  # it does move: a few steps of lr 5e-3
    assert rms(held) < 0.5 * rms(free)
    assert rms(held_t) < 0.5 * rms(free_t)


def test_old_checkpoint_without_knots_option_loads(subject, tmp_path):
    """A run written before ``motion_knots`` existed (its stored options lack it) loads:
    the missing option takes its default."""
    out = tmp_path / "old"
    _train(subject, out, epochs=1)
    ck = read_checkpoint(out / "stage1.pt")
    ck["model_config"].pop("motion_knots")
    write_checkpoint(out / "stage1.pt", {k: v for k, v in ck.items() if k != "format"})
    cfg = json.loads((out / "config.json").read_text())
    cfg["model"].pop("motion_knots")
    (out / "config.json").write_text(json.dumps(cfg))
    model, _, _ = load_run(out, stage=1)
    assert model.config.motion_knots == 0


def test_center_motion_zeroes_the_mean_correction(subject):
    """After center_motion the corrections (with knots) average to zero over the frames,
    and each frame's correction differs from before by the same shift."""
    subj = load_subject(subject, splits=["train"])
    m = build_model(subj, AvatarConfig(**MODEL, motion_knots=4))
    est_p, est_t = (x.detach().clone() for x in m.frame_pose(torch.arange(N_TRAIN)))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in m.motion_parameters():
            p += 0.01 * torch.randn(p.shape, generator=g) + 0.02
    before_p, before_t = (x.detach().clone() for x in m.frame_pose(torch.arange(N_TRAIN)))
    m.center_motion(est_p, est_t)
    p, t = (x.detach() for x in m.frame_pose(torch.arange(N_TRAIN)))
    assert float((p - est_p).mean(0).abs().max()) < 1e-6
    assert float((t - est_t).mean(0).abs().max()) < 1e-6
    shift = before_p - p
    torch.testing.assert_close(shift, shift[:1].expand_as(shift), atol=1e-6, rtol=0)
    assert float(shift.abs().max()) > 0.01  # it did move them


def test_mean_zero_training_keeps_the_mean(subject, tmp_path):
    dp, dt = _train(subject, tmp_path / "mz", refine_mean_zero=True, epochs=2)
    assert float(dp.abs().max()) > 1e-3  # refined
    assert float(dp.mean(0).abs().max()) < 1e-5 and float(dt.mean(0).abs().max()) < 1e-6


def test_mean_zero_translations_only(subject, tmp_path):
    """refine_mean_zero_rotations=False: the translations' corrections keep a zero mean,
    the rotations' need not."""
    dp, dt = _train(subject, tmp_path / "mzt", refine_mean_zero=True,
                    refine_mean_zero_rotations=False, epochs=2)
    assert float(dt.mean(0).abs().max()) < 1e-6
    assert float(dp.mean(0).abs().max()) > 1e-4


def test_cli_options_reach_the_run(subject, tmp_path):
    """gavatar train's refinement options are stored in the run's config.json."""
    run = tmp_path / "cli"
    assert main(["train", "--data", str(subject), "--out", str(run), "--stage", "1",
                 "--epochs", "2", "--query-res", "64", "--feat-channels", "16",
                 "--feat-res", "32", "--mlp-width", "32", "--mlp-depth", "3",
                 "--mlp-skip", "2", "--pose-prior", "0.01", "--refine-start", "1",
                 "--no-refine-depth", "--refine-mean-zero", "--motion-knots", "4",
                 "--no-refine-lr-decay", "--refine-steps", "2", "--refit-epoch", "1",
                 "--no-refine-mean-zero-rotations",
                 "--ckpt-every", "0", "--quiet"]) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train"]["w_pose_prior"] == 0.01 and cfg["train"]["refine_start"] == 1
    assert cfg["train"]["refine_depth"] is False and cfg["train"]["refine_mean_zero"] is True
    assert cfg["model"]["motion_knots"] == 4 and cfg["model"]["motion_refinement"] is True
    assert cfg["train"]["refine_lr_decay"] is False and cfg["train"]["refine_steps"] == 2
    assert cfg["train"]["refit_epoch"] == 1
    assert cfg["train"]["refine_mean_zero_rotations"] is False


def test_constant_rate_has_no_schedule():
    """decay=False: no scheduler, the rate stays at lr through every epoch."""
    w = torch.nn.Parameter(torch.zeros(4, 3))
    o = motion_optim([w], 5e-3, epochs=20, start=4, decay=False)
    assert o.scheduler is None and o.start_epoch == 4
    assert o.optimizer.param_groups[0]["lr"] == 5e-3


def test_constant_rate_moves_poses_further(subject, tmp_path):
    """With the paper's decay over 6 epochs the rate falls x0.1 after 2 and 4; held at
    5e-3 the poses move further from the estimate in the same iterations."""
    rms = lambda x: float(x.pow(2).mean().sqrt())  # noqa: E731
    decayed, _ = _train(subject, tmp_path / "d")
    kept, _ = _train(subject, tmp_path / "k", refine_lr_decay=False)
    assert rms(kept) > 1.5 * rms(decayed)


def test_pose_only_steps(subject, tmp_path):
    """refine_steps=3: the pose optimiser steps 3 times an iteration (2 alone, 1 with the
    appearance), so the poses move further; the appearance's optimiser still once."""
    rms = lambda x: float(x.pow(2).mean().sqrt())  # noqa: E731
    one, _ = _train(subject, tmp_path / "one", epochs=2)
    three, _ = _train(subject, tmp_path / "three", epochs=2, refine_steps=3)
    ck = read_checkpoint(tmp_path / "three" / "stage1.pt")
    opt = ck["optimizers"]
    steps = {n: max(int(s["step"]) for s in o["state"].values()) for n, o in opt.items()}
    assert steps == {"main": 2 * N_TRAIN, "pose": 3 * 2 * N_TRAIN}
    assert rms(three) > 1.3 * rms(one)
    with pytest.raises(TrainingError, match="refine_steps"):
        train_stage1(subject, tmp_path / "bad", TrainConfig(epochs=2, refine_steps=0),
                     AvatarConfig(**MODEL), progress=False)


def test_pose_only_steps_are_off_without_refinement(subject, tmp_path):
    """refine_steps does nothing when motion refinement is off: the poses stay stored."""
    dp, dt = _train(subject, tmp_path / "off", epochs=1, refine_steps=3,
                    model={"motion_refinement": False})
    assert float(dp.abs().max()) == 0.0 and float(dt.abs().max()) == 0.0


def test_refit_fits_every_frame_at_its_epoch(subject, tmp_path):
    """refit_epoch=1: the log records the fit at epoch 2, its loss not above the loss
    before; the poses stopped after epoch 1 plus the fit differ from those without it."""
    run = tmp_path / "refit"
    dp, _ = _train(subject, run, epochs=2, refit_epoch=1, refit_iters=3)
    log = (run / "train.log").read_text()
    line = next(x for x in log.splitlines() if "fitted to the frozen avatar, " in x)
    before, after = (float(v) for v in line.split("loss ")[1].split(",")[0].split(" -> "))
    assert after <= before
    plain, _ = _train(subject, tmp_path / "plain", epochs=2)
    assert float((dp - plain).abs().max()) > 1e-4
    with pytest.raises(TrainingError, match="refit_epoch"):
        train_stage1(subject, tmp_path / "bad", TrainConfig(epochs=2, refit_epoch=2),
                     AvatarConfig(**MODEL), progress=False)
