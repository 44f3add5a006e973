"""GaussianAvatar stage 1 on a tiny synthetic subject: training, backend swap, resume, eval."""

from __future__ import annotations

import json

import pytest
import torch

from gavatar_cl.avatar import AvatarConfig
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.eval import evaluate_run
from gavatar_cl.train import stage1
from gavatar_cl.train.stage1 import TrainConfig, TrainingError, train_stage1

# A small decoder and UV map (2558 Gaussians) so that an iteration takes ~0.1 s here.
MODEL = dict(query_res=64, feat_channels=16, feat_res=32, mlp_width=32, mlp_depth=3,
             mlp_skip=2)


def _cfg(**kw) -> TrainConfig:
    base = dict(epochs=15, backend="opencl", scale_warmup_iters=0, ckpt_every=0)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny_subject")
    generate(out, SynthConfig(size=64, n_train=6, n_test=2, n_novel_pose=2, n_novel_view=2,
                              supersample=1), progress=False)
    return out


@pytest.fixture(scope="module")
def trained(subject, tmp_path_factory):
    run = tmp_path_factory.mktemp("run")
    summary = train_stage1(subject, run, _cfg(), AvatarConfig(**MODEL), progress=False)
    return run, summary


def test_loss_falls_and_psnr_rises(trained):
    run, summary = trained
    hist = json.loads((run / "history.json").read_text())["iterations"]
    assert summary["iterations"] == len(hist) == 90
    first = sum(h["loss"] for h in hist[:6]) / 6
    last = sum(h["loss"] for h in hist[-6:]) / 6
    # Measured (this machine, OpenCL on PoCL): loss 0.0928 in the first epoch, 0.0530 in the
    # last; train PSNR 16.47 dB in the first epoch, 18.22 dB in the last (the paper's
    # schedule cuts the rate x0.1 at epochs 5 and 10, so it plateaus there).
    assert last < 0.7 * first
    psnr_first = sum(h["psnr"] for h in hist[:6]) / 6
    psnr_last = sum(h["psnr"] for h in hist[-6:]) / 6
    assert psnr_last > 17.5 and psnr_last > psnr_first + 1.0
    assert "LPIPS: off" in (run / "train.log").read_text()


def test_eval_writes_metrics_and_grid(trained):
    run, _ = trained
    for split in ("test", "novel_pose", "novel_view"):
        res = evaluate_run(run, split)
        assert res["frames"] == 2 and 10 < res["psnr"] < 60 and 0 < res["ssim"] <= 1
        assert (run / "eval" / f"{split}_grid.png").stat().st_size > 0
        assert json.loads((run / "eval" / f"{split}.json").read_text())["psnr"] == res["psnr"]


def test_backend_swap_same_curve(subject, tmp_path):
    curves = {}
    for be in ("torch", "opencl"):
        train_stage1(subject, tmp_path / be, _cfg(backend=be), AvatarConfig(**MODEL),
                     progress=False, stop_after=3)
        hist = json.loads((tmp_path / be / "history.json").read_text())["iterations"]
        curves[be] = torch.tensor([h["loss"] for h in hist])
    assert len(curves["torch"]) == 3
    torch.testing.assert_close(curves["opencl"], curves["torch"], rtol=1e-4, atol=1e-6)


def test_resume_reproduces_uninterrupted_run(subject, tmp_path):
    cfg = _cfg(epochs=2, scale_warmup_iters=4)
    train_stage1(subject, tmp_path / "a", cfg, AvatarConfig(**MODEL), progress=False,
                 stop_after=9)
    train_stage1(subject, tmp_path / "b", cfg, AvatarConfig(**MODEL), progress=False,
                 stop_after=5)  # "killed" mid-epoch, inside the warm-up...
    train_stage1(None, tmp_path / "b", cfg, AvatarConfig(**MODEL), progress=False,
                 resume=True, stop_after=9)  # ...and resumed
    ha, hb = (json.loads((tmp_path / r / "history.json").read_text())["iterations"]
              for r in "ab")
    assert [h["loss"] for h in ha] == [h["loss"] for h in hb]
    sa, sb = (torch.load(tmp_path / r / "checkpoint.pt", weights_only=False) for r in "ab")
    assert sa["iteration"] == sb["iteration"] == 9
    for k, v in sa["model"].items():
        assert torch.equal(v, sb["model"][k]), k


def test_nan_loss_stops_with_clear_error(subject, tmp_path, monkeypatch):
    monkeypatch.setattr(stage1, "ssim", lambda a, b: torch.full((a.shape[0],), float("nan")))
    with pytest.raises(TrainingError, match="iteration 0.*last good checkpoint: none"):
        train_stage1(subject, tmp_path, _cfg(), AvatarConfig(**MODEL), progress=False)


def test_corrupt_checkpoint_refused(trained, tmp_path):
    (tmp_path / "config.json").write_text((trained[0] / "config.json").read_text())
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TrainingError, match="corrupt"):
        stage1.load_run(tmp_path)


def test_cli_refuses_stage2(subject, tmp_path, capsys):
    from gavatar_cl.cli import main

    assert main(["train", "--data", str(subject), "--out", str(tmp_path), "--stage", "2"]) == 2
    assert "stage 2" in capsys.readouterr().err
