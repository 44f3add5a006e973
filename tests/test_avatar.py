"""GaussianAvatar on a tiny synthetic subject: both stages, backend swap, resume, eval."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from gavatar_cl import backend
from gavatar_cl.app.animate import animate_run
from gavatar_cl.app.cli import main
from gavatar_cl.app.demo import run_demo
from gavatar_cl.app.evaluate import evaluate_run
from gavatar_cl.app.export import export_run
from gavatar_cl.avatar import AvatarConfig
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.export.ply import read_ply
from gavatar_cl.runs import RunError, load_run, read_checkpoint
from gavatar_cl.train import (
    Stage2Config,
    TrainingError,
    losses,
    train_stage1,
    train_stage2,
)
from gavatar_cl.train.stage1 import TrainConfig
from gavatar_cl.train.stage2 import boundary_keep, read_export

# A small decoder and UV map (2558 Gaussians) so that an iteration takes ~0.1 s here.
MODEL = dict(query_res=64, feat_channels=16, feat_res=32, mlp_width=32, mlp_depth=3,
             mlp_skip=2, encoder_width=8, encoder_depth=2)


def _cfg(**kw) -> TrainConfig:
    base = dict(epochs=15, backend="opencl", scale_warmup_iters=0, ckpt_every=0)
    base.update(kw)
    return TrainConfig(**base)


def _hist(run, stage=1):
    return json.loads((run / f"history_stage{stage}.json").read_text())["iterations"]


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


@pytest.fixture(scope="module")
def trained2(trained, tmp_path_factory):
    run = tmp_path_factory.mktemp("run2") / "run"
    shutil.copytree(trained[0], run)
    summary = train_stage2(run, Stage2Config(epochs=5, ckpt_every=0), progress=False)
    return run, summary


def test_loss_falls_and_psnr_rises(trained):
    run, summary = trained
    hist = _hist(run)
    assert summary["iterations"] == len(hist) == 90
    first = sum(h["loss"] for h in hist[:6]) / 6
    last = sum(h["loss"] for h in hist[-6:]) / 6
    # Measured (this machine, OpenCL on PoCL): loss 0.0988 in the first epoch, 0.0652 in
    # the last; train PSNR 16.15 dB in the first epoch, 18.13 dB in the last (the rate falls
    # x0.1 at epochs 5 and 10, so it plateaus there). The thresholds keep ~2/3 of the gain.
    assert last < 0.8 * first
    psnr_first = sum(h["psnr"] for h in hist[:6]) / 6
    psnr_last = sum(h["psnr"] for h in hist[-6:]) / 6
    assert psnr_last > 17.6 and psnr_last > psnr_first + 1.0
    log = (run / "train.log").read_text()
    assert "LPIPS: off" in log and "motion refinement off (ground-truth poses)" in log


def test_eval_writes_metrics_and_grid(trained):
    run, _ = trained
    for split in ("test", "novel_pose", "novel_view"):
        res = evaluate_run(run, split)
        assert res["stage"] == 1 and res["frames"] == 2 and 10 < res["psnr"] < 60
        assert 0 < res["ssim"] <= 1
        assert (run / "eval" / "stage1" / f"{split}_grid.png").stat().st_size > 0
        saved = json.loads((run / "eval" / "stage1" / f"{split}.json").read_text())
        assert saved["psnr"] == res["psnr"]


def test_backend_swap_same_curve(subject, tmp_path):
    curves = {}
    for be in ("torch", "opencl"):
        train_stage1(subject, tmp_path / be, _cfg(backend=be), AvatarConfig(**MODEL),
                     progress=False, stop_after=3)
        curves[be] = torch.tensor([h["loss"] for h in _hist(tmp_path / be)])
    assert len(curves["torch"]) == 3
    # Both backends are float32 with different summation orders (tile blending, per-pixel
    # reductions): the losses agree to ~1e-6 relative after one step and the Adam steps
    # amplify that little in 3 iterations; 1e-4 is far below a wrong gradient's effect.
    torch.testing.assert_close(curves["opencl"], curves["torch"], rtol=1e-4, atol=1e-6)


def test_resume_reproduces_uninterrupted_run(subject, tmp_path):
    cfg = _cfg(epochs=2, scale_warmup_iters=4)
    mc = AvatarConfig(**{**MODEL, "motion_refinement": True})  # the pose optimizer too
    train_stage1(subject, tmp_path / "a", cfg, mc, progress=False, stop_after=9)
    train_stage1(subject, tmp_path / "b", cfg, mc, progress=False,
                 stop_after=5)  # "killed" mid-epoch, inside the warm-up...
    train_stage1(None, tmp_path / "b", cfg, mc, progress=False, resume=True,
                 stop_after=9)  # ...and resumed
    ha, hb = _hist(tmp_path / "a"), _hist(tmp_path / "b")
    assert [h["loss"] for h in ha] == [h["loss"] for h in hb]
    sa, sb = (torch.load(tmp_path / r / "stage1.pt", weights_only=False) for r in "ab")
    assert sa["iteration"] == sb["iteration"] == 9
    for k, v in sa["model"].items():
        assert torch.equal(v, sb["model"][k]), k


def test_nan_loss_stops_with_clear_error(subject, tmp_path, monkeypatch):
    def nan_ssim(a, b):
        s, l1, se = backend.stages("torch").photometric(a, b)
        return s * float("nan"), l1, se

    # the D-SSIM term comes from the backend registry's photometric stage (train/losses.py)
    monkeypatch.setattr(losses, "stages", lambda be=None: dataclasses.replace(
        backend.stages(be), photometric=nan_ssim))
    with pytest.raises(TrainingError, match="iteration 0.*dssim.*last good checkpoint: none"):
        train_stage1(subject, tmp_path, _cfg(), AvatarConfig(**MODEL), progress=False)


def test_corrupt_checkpoint_refused(trained, tmp_path):
    (tmp_path / "config.json").write_text((trained[0] / "config.json").read_text())
    (tmp_path / "stage1.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RunError, match="corrupt"):
        load_run(tmp_path)


def test_mismatched_checkpoint_refused(trained, tmp_path):
    shutil.copy(trained[0] / "stage1.pt", tmp_path / "stage1.pt")
    cfg = json.loads((trained[0] / "config.json").read_text())
    cfg["model"]["query_res"] = 48  # another model: fewer Gaussians
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(RunError, match="Gaussians"):
        load_run(tmp_path)


# -- stage 2 ---------------------------------------------------------------------------------
def test_stage2_starts_at_stage1(trained):
    """The encoder's last layer starts at std 1e-4: stage 2's first avatar is stage 1's.

    Pose features are then O(1e-4) and move colours and positions by at most that times
    the decoder's gain (measured 5e-5 and 2e-6); the bounds below hold that with margin,
    while a default-initialised last layer (std ~0.1) fails them by orders of magnitude.
    In float32 math: bfloat16 math rounds each product's inputs to 8 bits, so any change
    that moves an input across a rounding boundary, however small, moves the output by
    bf16's resolution (test_fused.py bounds that)."""
    model, cfg, subject = load_run(trained[0], stage=1)
    model.network_bf16 = False
    sp = subject["test"]
    pose = torch.as_tensor(sp.body_pose, dtype=torch.float32).reshape(len(sp), -1, 3)[:1]
    trans = torch.as_tensor(sp.trans, dtype=torch.float32)[:1]
    with torch.no_grad():
        a = model.posed(pose, trans)
        model.use_pose_encoder = True
        b = model.posed(pose, trans)
    assert b.decoded.pose_features is not None and a.decoded.pose_features is None
    assert float(b.decoded.pose_features.abs().max()) < 1e-3
    torch.testing.assert_close(b.means, a.means, rtol=0, atol=1e-4)
    torch.testing.assert_close(b.decoded.colors[0], a.decoded.colors[0], rtol=0, atol=1e-3)


def test_stage2_trains_on_stage1_output(trained, trained2):
    run, summary = trained2
    assert summary["stage"] == 2 and summary["iterations"] == 30
    h1, h2 = _hist(trained[0]), _hist(run, 2)
    assert "pose_feature" in h2[0] and "scale" in h2[0] and "feature" in h2[0]
    # Stage 2 starts where stage 1 ended (the same images) and must not get worse.
    p1 = np.mean([h["psnr"] for h in h1[-6:]])
    p2 = np.mean([h["psnr"] for h in h2[-6:]])
    assert p2 > p1 - 0.1
    ck = read_checkpoint(run / "stage2.pt")
    assert ck["stage"] == 2
    # The feature tensor and the poses were frozen.
    ck1 = read_checkpoint(run / "stage1.pt")
    for k in ("features", "pose_embed.weight", "trans_embed.weight"):
        assert torch.equal(ck["model"][k], ck1["model"][k]), k
    assert not torch.equal(ck["model"]["pose_encoder.out.weight"],
                           ck1["model"]["pose_encoder.out.weight"])


def test_stage2_constant_rate_and_trained_features(trained, tmp_path):
    """``lr_steps=False`` keeps the rate (the default steps it x0.1 twice) and
    ``train_features`` trains the feature tensor (frozen by default)."""
    lrs = {}
    for steps in (True, False):
        run = tmp_path / f"steps_{steps}"
        shutil.copytree(trained[0], run)
        train_stage2(run, Stage2Config(epochs=3, ckpt_every=0, lr_warmup=0, lr_steps=steps,
                                       train_features=not steps), progress=False)
        lrs[steps] = [float(line.rsplit("lr ", 1)[1]) for line in
                      (run / "train.log").read_text().splitlines() if "stage 2 epoch" in line]
        ck, ck1 = read_checkpoint(run / "stage2.pt"), read_checkpoint(run / "stage1.pt")
        assert torch.equal(ck["model"]["features"], ck1["model"]["features"]) == steps
        assert torch.equal(ck["model"]["pose_embed.weight"], ck1["model"]["pose_embed.weight"])
    assert lrs[False] == [Stage2Config.lr_network] * 3
    assert lrs[True][-1] == pytest.approx(Stage2Config.lr_network * 0.01)


def test_boundary_keep_masks_a_band_around_the_mask_edge():
    """mask_band's map: 0 within the band of the (resized) mask's boundary, 1 elsewhere."""
    class Split:
        def __len__(self):
            return 1

        def mask(self, i):
            m = np.zeros((64, 64), np.uint8)
            m[16:48, 16:48] = 255
            return m

    k = boundary_keep(Split(), 32, 2)[0, 0]  # the square is rows/cols 8..23 at 32 px
    assert k.shape == (32, 32)
    assert k[16, 16] == 1 and k[0, 0] == 1  # deep inside, far outside
    for r in (6, 7, 8, 9, 23, 24, 25):
        assert k[r, 16] == 0, r  # the band: 2 px either side of the edge
    assert k[5, 16] == 1 and k[10, 16] == 1 and k[26, 16] == 1
    assert torch.equal(boundary_keep(Split(), 32, 0), torch.ones(1, 1, 32, 32))
    with pytest.raises(ValueError, match="mask_band"):
        boundary_keep(Split(), 32, -1)


def test_export_has_refined_train_poses_and_test_split(subject, tmp_path):
    run = tmp_path / "r"
    mc = AvatarConfig(**{**MODEL, "motion_refinement": True})
    train_stage1(subject, run, _cfg(epochs=1), mc, progress=False)
    train_stage2(run, Stage2Config(epochs=1, ckpt_every=0), progress=False, stop_after=1)
    model, _, subj = load_run(run, stage=1)
    tr = read_export(run, "train", 6)
    te = read_export(run, "test", 2)
    refined = model.pose_embed.weight.detach().view(6, -1, 3)
    data = torch.as_tensor(subj["train"].body_pose, dtype=torch.float32).view(6, -1, 3)
    assert torch.equal(tr["pose"], refined) and not torch.equal(refined, data)
    assert torch.equal(te["pose"], torch.as_tensor(subj["test"].body_pose,
                                                   dtype=torch.float32).view(2, -1, 3))
    assert te["pose_maps"].shape == (2, 3, 32, 32)
    torch.testing.assert_close(te["pose_maps"], model.pose_maps(te["pose"]))


def test_stage2_refuses_unfinished_stage1(subject, tmp_path):
    train_stage1(subject, tmp_path, _cfg(), AvatarConfig(**MODEL), progress=False,
                 stop_after=2)
    with pytest.raises(RunError, match="stage 1 stopped at iteration 2 of 90"):
        train_stage2(tmp_path, Stage2Config(epochs=1), progress=False)


def test_stage2_resume_reproduces(trained, tmp_path):
    for r in "ab":
        shutil.copytree(trained[0], tmp_path / r)
    c2 = Stage2Config(epochs=2, ckpt_every=0)
    train_stage2(tmp_path / "a", c2, progress=False)
    train_stage2(tmp_path / "b", c2, progress=False, stop_after=7)
    train_stage2(tmp_path / "b", None, progress=False, resume=True)
    ha, hb = _hist(tmp_path / "a", 2), _hist(tmp_path / "b", 2)
    assert len(ha) == 12 and [h["loss"] for h in ha] == [h["loss"] for h in hb]


def test_eval_after_stage2(trained2):
    run, _ = trained2
    res = evaluate_run(run, "novel_pose")
    assert res["stage"] == 2 and 10 < res["psnr"] < 60
    assert (run / "eval" / "stage2" / "novel_pose_grid.png").is_file()
    res1 = evaluate_run(run, "novel_pose", stage=1)
    assert res1["stage"] == 1 and res1["psnr"] != res["psnr"]


def test_cli_stage2_and_resume(trained, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained[0], run)
    small = ["--stage2-epochs", "1", "--ckpt-every", "0", "--quiet"]
    assert main(["train", "--out", str(run), "--stage", "2", *small]) == 0
    assert "stage 2: 6 iterations" in capsys.readouterr().out
    # --stage all --resume on a finished run trains nothing more.
    assert main(["train", "--out", str(run), "--stage", "all", "--resume", *small]) == 0
    assert "stage" not in capsys.readouterr().out
    assert main(["eval", str(run), "--splits", "test"]) == 0
    assert "stage 2 test: PSNR" in capsys.readouterr().out


def test_animate_and_export_after_stage2(trained2, tmp_path):
    run, _ = trained2
    r = animate_run(run, "squat", tmp_path / "squat.mp4", n_frames=3, stage=2,
                    write_frames=False, progress=False)
    assert r["stage"] == 2 and r["frames"] == 3 and r["fps"] > 0
    assert (tmp_path / "squat.mp4").stat().st_size > 0
    e = export_run(run, tmp_path / "a.ply", "squat", frame=1, n_frames=3, stage=2)
    assert e["stage"] == 2 and len(read_ply(tmp_path / "a.ply")["x"]) == e["gaussians"]


def test_demo_quick(tmp_path):
    """The main job end to end on a toy subject: both stages, eval, animation, report."""
    r = run_demo(tmp_path, quick=True)
    run = tmp_path / "run"
    for s in ("1", "2"):
        assert set(r["metrics"][s]) == {"test", "novel_pose", "novel_view"}
        assert all(10 < v["psnr"] < 60 for v in r["metrics"][s].values())
        assert r["training_seconds"][s] > 0
    assert r["animation"]["stage1"]["fps"] > 0 and r["animation"]["stage2"]["fps"] > 0
    text = (run / "report.md").read_text()
    assert "stage 1 PSNR" in text and "report_curves.png" in text
    for f in ("report.json", "report_curves.png", "avatar_canonical.ply", "stage2.pt",
              "animate/novel_pose_stage2.mp4", "animate/turntable.gif"):
        assert (run / f).stat().st_size > 0, f
    # Re-running continues: everything is done, so nothing is trained again.
    mtime = (run / "stage2.pt").stat().st_mtime_ns
    run_demo(tmp_path, quick=True)
    assert (run / "stage2.pt").stat().st_mtime_ns == mtime


def test_checkpoint_of_another_body_refused(trained, tmp_path):
    """A run folder whose checkpoint was made for another body model is refused by name."""
    (tmp_path / "config.json").write_text((trained[0] / "config.json").read_text())
    ck = torch.load(trained[0] / "stage1.pt", weights_only=False)
    ck["body"] = "smpl"
    torch.save(ck, tmp_path / "stage1.pt")
    with pytest.raises(RunError, match="made for body 'smpl'"):
        load_run(tmp_path)


def test_cli_train_refuses_invalid_data_folder(subject, tmp_path, capsys):
    """A data folder that fails validation: exit 1 with the loader's list of problems."""
    bad = tmp_path / "bad"
    shutil.copytree(subject, bad)
    (bad / "train" / "cam_parms.npz").unlink()
    assert main(["train", "--data", str(bad), "--out", str(tmp_path / "run"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "gavatar train:" in err and "cam_parms.npz" in err


@pytest.mark.parametrize("query_res, feat_res", [(32, 32), (64, 32), (48, 32)])
def test_feature_sampling_is_grid_sample(subject, query_res, feat_res):
    """decode()'s fixed-tap gather gives grid_sample's values and gradients: bitwise when
    the texels are the feature map's pixel centres (one tap), else to the rounding of
    grid_sample's float32 pixel coordinate (|err| <= R * 2^-24 ~ 2e-6 px at R = 32, so a
    value error <= 2e-6 * the largest step between neighbours (2 here) per tap; 4 taps)."""
    import torch.nn.functional as F

    from gavatar_cl.data import load_subject
    from gavatar_cl.runs import build_model

    model = build_model(load_subject(subject, splits=["train"]), AvatarConfig(
        **{**MODEL, "query_res": query_res, "feat_res": feat_res}))
    assert model.tap_index.shape[1] == (1 if query_res == feat_res else 4)
    g = torch.Generator().manual_seed(0)
    feat = (torch.rand(2, 5, feat_res, feat_res, generator=g) * 2 - 1).requires_grad_(True)
    u, v = model.texel_uv[:, 0], model.texel_uv[:, 1]
    grid = torch.stack((u * 2 - 1, (1 - v) * 2 - 1), -1).view(1, 1, -1, 2).expand(2, -1, -1, -1)
    want = F.grid_sample(feat, grid, mode="bilinear", align_corners=False)[:, :, 0]
    want = want.transpose(1, 2)
    up = torch.rand(want.shape, generator=g)
    (gw,) = torch.autograd.grad(want, feat, up)
    for layout in (torch.contiguous_format, torch.channels_last):
        got = model.sample_features(feat.contiguous(memory_format=layout))
        (gg,) = torch.autograd.grad(got, feat, up)
        if query_res == feat_res:
            assert torch.equal(got, want) and torch.equal(gg, gw)
        else:
            tol = 4 * 2 * feat_res * 2.0 ** -24 * 2
            torch.testing.assert_close(got, want, rtol=0, atol=tol)
            # each feature pixel's gradient sums <= 4 * (texels per pixel) such terms
            torch.testing.assert_close(gg, gw, rtol=0, atol=tol * 16)


@pytest.mark.parametrize("conv_kernel", [5, 3])
def test_decode_fused_layers_keep_the_bits(subject, conv_kernel, monkeypatch):
    """decode() on the fused oneDNN layers gives the plain nn layers' attributes and
    gradients bit for bit, at the paper's 5x5 convolutions and at ``conv_kernel=3`` (in
    float32 math; test_fused.py bounds bfloat16's)."""
    from gavatar_cl.avatar import fused
    from gavatar_cl.data import load_subject
    from gavatar_cl.runs import build_model

    if not fused.fusable(torch.zeros(1)):
        pytest.skip("this torch has no oneDNN: decode() takes the plain path only")
    torch.manual_seed(0)
    model = build_model(load_subject(subject, splits=["train"]),
                        AvatarConfig(**{**MODEL, "conv_kernel": conv_kernel,
                                        "network_precision": "float32"}))
    assert model.convs[0].kernel_size == (conv_kernel, conv_kernel)
    with torch.no_grad():  # away from the init, so that some ReLUs are off
        model.features.normal_()

    def run():
        d = model.decode()
        loss = (d.offsets * 3).sum() + d.scales.sum() + (d.colors ** 2).sum()
        params = [model.features, *model.network_parameters()]
        return d, torch.autograd.grad(loss, params)

    got, g_got = run()
    monkeypatch.setattr(fused, "_HAVE_ONEDNN", False)
    want, g_want = run()
    for a, b in zip((got.offsets, got.scales, got.colors, *g_got),
                    (want.offsets, want.scales, want.colors, *g_want), strict=True):
        assert torch.equal(a, b)


def test_conv_kernel_must_be_odd(subject):
    from gavatar_cl.data import load_subject
    from gavatar_cl.runs import build_model

    with pytest.raises(ValueError, match="conv_kernel"):
        build_model(load_subject(subject, splits=["train"]),
                    AvatarConfig(**{**MODEL, "conv_kernel": 4}))
