"""Budget by need (``gavatar train --time-budget``): the render size follows the subject's
detail, the Gaussian count its size in the frame, the epochs the measured cost."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gavatar_cl.app.cli import main
from gavatar_cl.avatar import AvatarConfig
from gavatar_cl.data import load_subject
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.train import budget
from gavatar_cl.train.stage1 import TrainConfig


class _Split:
    """A one-frame split of ``img`` (uint8 [H, W, 3]) whose person is the middle half."""

    def __init__(self, img: np.ndarray):
        h, w = img.shape[:2]
        self.img, self.image_size = img, (h, w)
        self.m = np.zeros((h, w), np.uint8)
        self.m[h // 4:3 * h // 4, w // 4:3 * w // 4] = 255

    def __len__(self) -> int:
        return 1

    def image(self, i: int) -> np.ndarray:
        return self.img

    def mask(self, i: int) -> np.ndarray:
        return self.m


def test_resampling_detail_sees_fine_texture():
    y, x = np.mgrid[:128, :128]
    smooth = np.stack([(x + y) / 2, x, y], -1).astype(np.uint8)  # a slow gradient
    stripes = np.repeat(((x // 2) % 2 * 255)[..., None], 3, -1).astype(np.uint8)
    for img, low in ((smooth, 0.95), (stripes, None)):
        kept, pix = budget.resampling_detail(_Split(img), sizes=(32, 64, 128))
        assert kept[128] == pytest.approx(1.0)  # the frame's own size keeps everything
        assert pix[64] == pytest.approx(64 * 64 / 4)  # the middle half, at 64 px
        if low:
            assert kept[32] > low
        else:  # 2-px stripes vanish at a quarter of the size
            assert kept[32] < 0.2 and kept[64] < kept[128]


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    out = tmp_path_factory.mktemp("budget_subject")
    generate(out, SynthConfig(size=64, n_train=4, n_test=1, n_novel_pose=1, n_novel_view=0,
                              supersample=1), progress=False)
    return out


def test_choice_fits_the_budget_and_steps_down(subject, monkeypatch):
    """With a fixed per-iteration cost the epochs are the budget's; a budget too small for
    ``min_epochs`` steps the size down; more than ``max_epochs`` are not used."""
    cost = {32: {"1": 0.1, "2": 0.2}, 64: {"1": 0.4, "2": 0.8}}
    monkeypatch.setattr(budget, "iteration_seconds",
                        lambda subj, mc, size, tc, iters=3: cost[size])
    sub = load_subject(subject, splits=["train"])
    mc, tc = AvatarConfig(query_res=64, feat_res=32), TrainConfig(mask="none")
    b = budget.choose_budget(sub, 1.0, mc, tc, sizes=(32, 64), detail_kept=0.99,
                             log=lambda m: None)
    # 60 s / (4 frames x (0.4 + 0.8 / 3) s) = 22.5 epochs at 64 px
    assert (b.image_size, b.epochs, b.stage2_epochs) == (64, 22, 7)
    assert b.query_res in budget.UV_RES and b.gaussians[str(b.query_res)] >= \
        b.person_pixels["64"]
    small = budget.choose_budget(sub, 0.05, mc, tc, sizes=(32, 64), detail_kept=0.99,
                                 log=lambda m: None)
    # 3 s: 1 epoch at 64 px (< 6), 4 at 32 px: the smallest size, whatever fits
    assert small.image_size == 32 and small.epochs == 4
    assert any("one size down" in r for r in small.reasons)
    big = budget.choose_budget(sub, 100.0, mc, tc, sizes=(32, 64), detail_kept=0.99,
                               max_epochs=40, log=lambda m: None)
    assert big.epochs == 40 and "capped" in big.reasons[-1]
    with pytest.raises(ValueError, match="time-budget"):
        budget.choose_budget(sub, 0, mc, tc)


def test_cli_plan_only(subject, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--data", str(subject), "--out", str(out), "--time-budget", "0.5",
                 "--plan-only", "--feat-res", "32", "--feat-channels", "8", "--mlp-width",
                 "16", "--mlp-depth", "2", "--mlp-skip", "1"]) == 0
    text = capsys.readouterr().out
    assert "budget: --image-size" in text
    plan = json.loads((out / "budget.json").read_text())
    assert plan["image_size"] in (64,) and plan["epochs"] >= 1 and plan["s_per_iter"]["1"] > 0
    assert not (out / "config.json").exists()  # planned, not trained
    with pytest.raises(SystemExit):
        main(["train", "--data", str(subject), "--out", str(out), "--time-budget", "-1"])


def test_time_limit_stops_the_stage(subject, tmp_path):
    """``time_limit`` caps a stage's wall time: 0 s stops after the first iteration, with
    the checkpoint there (the schedule's length unchanged)."""
    from gavatar_cl.runs import checkpoint_path, read_checkpoint
    from gavatar_cl.train.stage1 import train_stage1

    tc = TrainConfig(epochs=3, image_size=32, ckpt_every=0)
    mc = AvatarConfig(query_res=32, feat_res=16, feat_channels=8, mlp_width=16, mlp_depth=2,
                      mlp_skip=1, motion_refinement=False)
    s = train_stage1(subject, tmp_path / "run", tc, mc, progress=False, time_limit=0.0)
    assert s["iterations"] == 1 and s["total_iterations"] == 3 * 4
    assert read_checkpoint(checkpoint_path(tmp_path / "run", 1))["iteration"] == 1
