"""Evaluation with estimated poses: test poses refined with the avatar frozen (off by
default, recorded either way), novel poses rendered with the true poses, metrics over the
subject's bounding box, and the training switches of the ablations."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from gavatar_cl.app.cli import main
from gavatar_cl.app.evaluate import evaluate_run
from gavatar_cl.avatar import AvatarConfig
from gavatar_cl.data.dataset import POSE_FILE, TRUE_POSE_FILE, load_true_poses
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.eval.metrics import box_metrics, mask_box, psnr
from gavatar_cl.runs import load_run, training_images
from gavatar_cl.train import train_stage1
from gavatar_cl.train.motion import frame_loss, refine_poses
from gavatar_cl.train.stage1 import TrainConfig

MODEL = dict(query_res=64, feat_channels=16, feat_res=32, mlp_width=32, mlp_depth=3,
             mlp_skip=2, encoder_width=8, encoder_depth=2)
#: The pose error given to the stored test / novel-pose poses: per-joint rotation noise
#: (degrees) and a root translation offset (metres), as a monocular estimator's.
ERR_DEG, ERR_TRANS = 6.0, 0.04


def _perturb(split_dir, seed: int) -> None:
    """Keep the split's poses as the truth and store noisy ones in their place."""
    d = dict(np.load(split_dir / POSE_FILE))
    np.savez(split_dir / TRUE_POSE_FILE, **d)
    g = np.random.default_rng(seed)
    pose = d["body_pose"].reshape(len(d["trans"]), -1, 3)
    pose = pose + np.deg2rad(ERR_DEG) * g.standard_normal(pose.shape).astype(np.float32)
    d["body_pose"] = pose.reshape(d["body_pose"].shape).astype(np.float32)
    d["trans"] = (d["trans"] + ERR_TRANS * np.array([1.0, -0.5, 0.5])).astype(np.float32)
    np.savez(split_dir / POSE_FILE, **d)


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    """A tiny synthetic subject whose test and novel-pose poses are estimates (train: the
    truth in both files, so the avatar itself is not what is being tested)."""
    out = tmp_path_factory.mktemp("est_subject")
    generate(out, SynthConfig(size=64, n_train=6, n_test=3, n_novel_pose=2, n_novel_view=0,
                              supersample=1), progress=False)
    shutil.copy(out / "train" / POSE_FILE, out / "train" / TRUE_POSE_FILE)
    _perturb(out / "test", 1)
    _perturb(out / "novel_pose", 2)
    meta = json.loads((out / "metadata.json").read_text())
    meta["poses"] = "estimated"
    meta["true_pose_file"] = TRUE_POSE_FILE
    (out / "metadata.json").write_text(json.dumps(meta))
    return out


@pytest.fixture(scope="module")
def run(subject, tmp_path_factory):
    out = tmp_path_factory.mktemp("est_run")
    train_stage1(subject, out, TrainConfig(epochs=15, scale_warmup_iters=0, ckpt_every=0),
                 AvatarConfig(**MODEL, motion_refinement=False), progress=False)
    return out


def test_true_poses_load_and_differ(subject):
    pose = load_true_poses(subject, "test")["body_pose"]
    stored = np.load(subject / "test" / POSE_FILE)
    assert pose.shape == (3, stored["body_pose"].reshape(3, -1, 3).shape[1], 3)
    assert np.abs(pose - stored["body_pose"].reshape(pose.shape)).max() > 0.02


def test_refinement_lowers_the_image_loss(run):
    """With the avatar frozen, fitting each test frame's pose lowers its image loss, and
    leaves the avatar's parameters as they were."""
    model, cfg, subject = load_run(run)
    sp = subject["test"]
    images, K, ext, pose, trans = training_images(sp, cfg, cfg["image_size"],
                                                  model.body.num_joints)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    loss_cfg = TrainConfig(**cfg["train"])
    r = refine_poses(model, images, K, ext, pose, trans, iterations=30, loss_cfg=loss_cfg)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    # Measured here: mean loss 0.062 -> 0.048. Each frame at least 5 % lower.
    assert (r.loss_after <= 0.95 * r.loss_before).all(), (r.loss_before, r.loss_after)
    with torch.no_grad():
        ren = torch.cat([model.render(None, K, ext, cfg["image_size"], cfg["image_size"],
                                      pose=r.pose[i:i + 1], trans=r.trans[i:i + 1]).images
                         for i in range(len(sp))])
    assert torch.allclose(frame_loss(loss_cfg, ren, images), r.loss_after, atol=1e-5)
    with pytest.raises(ValueError, match="iterations"):
        refine_poses(model, images, K, ext, pose, trans, iterations=0, loss_cfg=loss_cfg)


def test_eval_refinement_off_by_default_and_recorded(run):
    off = evaluate_run(run, "test", grid=False)
    assert off["pose_refinement"] == {"ran": False} and off["poses"] == "estimated"
    on = evaluate_run(run, "test", grid=False, refine_test_poses=20)
    ref = on["pose_refinement"]
    assert ref["ran"] and ref["iterations"] == 20 and ref["frames"] == 3
    assert ref["loss_after"] < ref["loss_before"]
    assert on["poses"] == "estimated, refined" and on["psnr"] > off["psnr"]
    saved = json.loads((run / "eval" / "stage1" / "test.json").read_text())
    assert saved["pose_refinement"]["ran"]
    # the novel splits are never refined, and say why
    nov = evaluate_run(run, "novel_pose", grid=False, refine_test_poses=5)
    assert not nov["pose_refinement"]["ran"] and "why_not" in nov["pose_refinement"]


def test_score_size(run):
    """``score_size``: the run's own size scores as before; another size compares the
    resized render with the truth at that size (frame and box), and says so."""
    size = json.loads((run / "config.json").read_text())["image_size"]
    base = evaluate_run(run, "novel_pose", grid=False)
    same = evaluate_run(run, "novel_pose", grid=False, score_size=size)
    assert same["psnr"] == base["psnr"] and same["box"] == base["box"]
    big = evaluate_run(run, "novel_pose", grid=False, score_size=2 * size)
    assert base["size"] == size and big["size"] == 2 * size
    assert 0 < big["box"]["psnr"] < 100 and big["psnr"] != base["psnr"]
    with pytest.raises(ValueError, match="score_size"):
        evaluate_run(run, "novel_pose", grid=False, score_size=0)


def test_novel_pose_renders_with_true_poses(run, subject, tmp_path):
    """The novel-pose split renders with body_parms_true.npz: without it, the stored
    (noisy) poses score lower."""
    true = evaluate_run(run, "novel_pose", grid=False)
    assert true["poses"] == "true"
    data = tmp_path / "subject"
    shutil.copytree(subject, data)
    (data / "novel_pose" / TRUE_POSE_FILE).unlink()
    meta = json.loads((data / "metadata.json").read_text())
    del meta["true_pose_file"]  # a subject with estimated poses and no truth, like real data
    (data / "metadata.json").write_text(json.dumps(meta))
    est = evaluate_run(run, "novel_pose", grid=False, data=data)
    assert est["poses"] == "estimated" and est["psnr"] < true["psnr"] - 0.5


def test_box_metrics():
    m = np.zeros((40, 80), np.uint8)
    m[10:20, 30:50] = 255
    assert mask_box(m, 40, pad=0) == (10, 20, 15, 25)  # rows x1, columns x1/2
    assert mask_box(m, 40, pad=2) == (8, 22, 13, 27)
    assert mask_box(np.zeros((8, 8), np.uint8), 16) == (0, 16, 0, 16)
    g = torch.Generator().manual_seed(0)
    a = torch.rand(1, 3, 40, 40, generator=g)
    b = a.clone()
    b[..., 10:20, 15:25] += 0.1  # all the error is inside the box
    p, _ = box_metrics(a, b, [(10, 20, 15, 25)])
    assert p[0] == pytest.approx(20.0, abs=1e-3)
    assert float(psnr(a, b)[0]) == pytest.approx(20.0 + 10 * np.log10(16), abs=1e-3)


def test_eval_cli_prints_box_and_refinement(run, capsys):
    assert main(["eval", str(run), "--splits", "test", "--refine-test-poses", "3"]) == 0
    out = capsys.readouterr().out
    assert "subject's box PSNR" in out and "refined (3 iterations per frame" in out
    m = json.loads((run / "eval" / "stage1" / "metrics.json").read_text())
    assert m["test"]["pose_refinement"]["ran"] and "box" in m["test"]
    assert main(["eval", str(run), "--splits", "test"]) == 0
    assert "--refine-test-poses refines them" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["eval", str(run), "--refine-test-poses", "0"])


def test_train_switches(subject, tmp_path):
    """--poses true trains on body_parms_true.npz (motion refinement then off by default);
    --w-offset / --w-pose-feature reach both stages' configurations."""
    out = tmp_path / "run"
    assert main(["train", "--data", str(subject), "--out", str(out), "--stage", "all",
                 "--poses", "true", "--w-offset", "0", "--w-pose-feature", "0",
                 "--epochs", "1", "--stage2-epochs", "1", "--quiet",
                 *sum(([f"--{k.replace('_', '-')}", str(v)] for k, v in MODEL.items()
                       if k != "encoder_depth"), [])]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["train"]["pose_file"] == TRUE_POSE_FILE and cfg["train"]["w_offset"] == 0
    assert cfg["stage2"]["w_pose_feature"] == 0 and cfg["model"]["motion_refinement"] is False
    log = (out / "train.log").read_text()
    assert TRUE_POSE_FILE in log and "offset weight 0" in log
    r = evaluate_run(out, "test", grid=False, refine_test_poses=2)
    assert r["poses"] == "true" and not r["pose_refinement"]["ran"]
    assert main(["train", "--data", str(subject), "--out", str(tmp_path / "x"),
                 "--poses", "true", "--pose-file", POSE_FILE]) == 2
