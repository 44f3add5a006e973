"""Data-parallel training on torch.distributed: two gloo ranks over the loopback against
one process, a rank that dies, ranks that disagree, and ``gavatar train-many``.

Every subprocess runs under a timeout and is killed past it (tests/dist_helpers.py).
"""

from __future__ import annotations

import json
import math
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from gavatar_cl.app.cli import main
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.runs import read_checkpoint
from gavatar_cl.train.distributed import Dist
from tests.dist_helpers import (
    ROOT,
    free_port,
    kill_all,
    rank_env,
    start_ranks,
    train_plan,
    wait_all,
)

# tests/test_avatar.py's small model (2558 Gaussians); motion refinement on, so that the
# sparse pose embeddings (SparseAdam) are trained and reduced too.
#: float32 math in the network: the error bounds below are float32's, and in bfloat16 math
#: one process rounds a batch's summed gradient where each rank rounds its image's
#: (test_fused.py bounds bfloat16's products)
MODEL = dict(query_res=64, feat_channels=16, feat_res=32, mlp_width=32, mlp_depth=3,
             mlp_skip=2, motion_refinement=True, network_precision="float32")
MODEL_ARGS = ["--query-res", "64", "--feat-channels", "16", "--feat-res", "32",
              "--mlp-width", "32", "--mlp-depth", "3", "--mlp-skip", "2",
              "--network-precision", "float32"]
N_GAUSSIANS = 2558
U = 2.0 ** -24  # float32 unit roundoff
TIMEOUT = 240  # s, any launch of ranks (generous: this machine is shared and loaded)


@pytest.fixture(scope="module")
def subject(tmp_path_factory) -> Path:
    """3 training frames: with a global batch of 2 the second iteration has one frame, so
    one rank renders with weight 0 (a last batch smaller than the world)."""
    s = tmp_path_factory.mktemp("dist") / "subject"
    generate(s, SynthConfig(size=64, n_train=3, n_test=1, n_novel_pose=0, n_novel_view=0,
                            supersample=1), progress=False)
    return s


def test_shard_covers_the_batch_once():
    batch = torch.tensor([5, 2, 7])
    for world in (1, 2, 3, 4):
        parts = [Dist(r, world).shard(batch) for r in range(world)]
        got = torch.cat([p for p, w in parts if w > 0])
        assert torch.equal(got, batch)  # in order: one rank is the single-process batch
        assert math.isclose(sum(w for _, w in parts), 1.0)


def _grads(ck: dict) -> dict:
    """Iteration 1's gradients from a checkpoint written after it: Adam's first moment
    is then (1 - beta1) * g, for Adam and SparseAdam alike."""
    return {(o, i): s["exp_avg"] / 0.1 for o, st in ck["optimizers"].items()
            for i, s in st["state"].items()}


def test_two_ranks_equal_one_process_with_twice_the_batch(subject, tmp_path):
    """2 ranks of batch 1 against 1 process of batch 2, stage 1, 3 iterations.

    Where the two differ: every per-image computation is the same (the rasteriser runs per
    image, without float atomics; each rank's loss is its batch share -- 1/2 here, a power
    of two, so the per-image gradients are bitwise equal). They differ only where the
    images' contributions meet: the loss's mean over all pixels (one sum against two sums
    averaged) and the gradients of the shared parameters (autograd summing the images'
    upstream gradients before the decoder's backward, against two backwards summed by the
    all-reduce).

    * Loss, iteration 1 (same parameters): torch's pairwise sums of M = 2 * 3 * 64 * 64
      positive terms err by at most log2(M) u relatively each: |dL| / L <= 2 log2(M) u.
    * Gradients, iteration 1 (read from Adam's first moment): the backward is a chain of
      reductions of length <= N = 2558 (Gaussians) through at most 8 layers (3 convolutions,
      4 MLP layers, the sum); rounding errors of such sums grow like sqrt(N) u (Higham &
      Mary's probabilistic bound), so per tensor max|dg| <= 8 sqrt(N) u max|g|. The pose
      embeddings' rows are touched by one image each: equal exactly.
    * Parameters after iteration 1: Adam's first step is lr * g / (|g| + eps); its slope
      eps / (|g| + eps)^2 reaches 1/eps at g = 0, so a tiny gradient's rounding is
      amplified up to 1e8 times. The bound is elementwise, from the measured gradients:
      |dtheta| <= lr |dg| eps / (m + eps)^2 (m = the smaller |g|, 0 across a sign change;
      dg widened by 2 u |g| per run for reading g back from the first moment; doubled:
      where Adam amplifies, this first-order bound is nearly an equality),
      capped at 2 lr, plus the update's own rounding in each run: a few u of the
      step's size (<= lr) and of |theta_0| <= |theta_1| + lr (theta_1 may be the small
      difference of the two): 8 u (|theta_1| + 2 lr) for both.
    * Losses, iterations 2-3 (parameters now differ by dtheta): to first order
      |dL| <= sum |g| |dtheta| with |g| bounded from the moments (|g_k| <= (|m_k| + beta1
      |m_{k-1}|) / (1 - beta1)), doubled for the second order, plus the rounding bound.
    The later parameters are not compared: their difference compounds the amplification
    above through the curvature, which no argument here bounds.
    """
    base = dict(epochs=2, backend="opencl", scale_warmup_iters=0, ckpt_every=0)
    stops = [1, 2, 3]
    one, two = tmp_path / "one", tmp_path / "two"
    spec = {"data": str(subject), "out": str(two), "stops": stops, "timeout": 60,
            "train": {**base, "batch_size": 1}, "model": MODEL}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    procs = start_ranks(["-m", "tests.dist_helpers", str(tmp_path / "spec.json")], 2)
    try:  # the single process meanwhile, in this one
        train_plan({**spec, "out": str(one), "train": {**base, "batch_size": 2}})
    finally:
        res = wait_all(procs, TIMEOUT)
    assert [rc for rc, _ in res] == [0, 0], res[0][1][-3000:] + res[1][1][-3000:]

    ha = json.loads((one / "history_stage1.json").read_text())["iterations"]
    hb = json.loads((two / "history_stage1.json").read_text())["iterations"]
    assert len(ha) == len(hb) == 3
    ck_a = {k: read_checkpoint(one / f"stage1_it{k}.pt") for k in stops}
    ck_b = {k: read_checkpoint(two / f"stage1_it{k}.pt") for k in stops}
    assert ck_b[3]["world_size"] == 2

    rel_loss = 2 * math.log2(2 * 3 * 64 * 64) * U
    assert abs(ha[0]["loss"] - hb[0]["loss"]) <= rel_loss * ha[0]["loss"]

    ga, gb = _grads(ck_a[1]), _grads(ck_b[1])
    assert ga.keys() == gb.keys()
    for k in ga:
        tol = 8 * math.sqrt(N_GAUSSIANS) * U * float(ga[k].abs().max())
        if k[0] == "pose":
            tol = 0.0  # one image per row: no reduction differs
        assert float((ga[k] - gb[k]).abs().max()) <= tol, k

    # parameters after iteration 1, by optimizer state id: Adam's parameters are listed
    # group by group (network, then features); SparseAdam's: pose, trans embeddings
    eps = 1e-8
    ids = _state_ids(ck_a[1])
    for (opt, i), name in ids.items():
        lr = _lr(ck_a[1], opt, i)
        g_a, g_b = ga[(opt, i)], gb[(opt, i)]
        m = torch.where(g_a * g_b > 0, torch.minimum(g_a.abs(), g_b.abs()),
                        torch.zeros_like(g_a))
        dg = (g_a - g_b).abs() + 2 * U * (g_a.abs() + g_b.abs())  # + reading them back
        bound = torch.clamp(2 * lr * dg * eps / (m + eps) ** 2, max=2 * lr)
        th_a, th_b = ck_a[1]["model"][name], ck_b[1]["model"][name]
        bound = bound + 8 * U * (th_a.abs() + 2 * lr)
        assert bool(((th_a - th_b).abs() <= bound).all()), name

    # losses of iterations 2 and 3, to first order in the parameters' difference
    for k in (2, 3):
        dl = 0.0
        for (opt, i), name in ids.items():
            m_k = ck_a[k]["optimizers"][opt]["state"][i]["exp_avg"].abs()
            m_p = ck_a[k - 1]["optimizers"][opt]["state"][i]["exp_avg"].abs()
            g_max = (m_k + 0.9 * m_p) / 0.1
            d = (ck_a[k - 1]["model"][name] - ck_b[k - 1]["model"][name]).abs()
            dl += float((g_max * d).sum())
        la, lb = ha[k - 1]["loss"], hb[k - 1]["loss"]
        assert abs(la - lb) <= 2 * dl + rel_loss * la, (k, la, lb, dl)


def _state_ids(ck: dict) -> dict:
    """{(optimizer, state id): model parameter name} of stage 1's optimizers."""
    model = ck["model"]
    net = [n for n in model if n.startswith(("mlp.", "convs."))]
    ids = {}
    main_ids = [i for g in ck["optimizers"]["main"]["param_groups"] for i in g["params"]]
    assert len(main_ids) == len(net) + 1
    names = _network_order(net) + ["features"]
    ids.update({("main", i): n for i, n in zip(main_ids, names, strict=True)})
    pose_ids = [i for g in ck["optimizers"]["pose"]["param_groups"] for i in g["params"]]
    ids.update({("pose", i): n for i, n in
                zip(pose_ids, ["pose_embed.weight", "trans_embed.weight"], strict=True)})
    return ids


def _network_order(names: list[str]) -> list[str]:
    # AvatarModel.network_parameters(): the convolutions, then the MLP (module order)
    return [n for n in names if n.startswith("convs.")] + \
        [n for n in names if n.startswith("mlp.")]


def _lr(ck: dict, opt: str, i: int) -> float:
    for g in ck["optimizers"][opt]["param_groups"]:
        if i in g["params"]:
            return g["lr"]
    raise KeyError(i)


def _train_argv(subject, run, *extra) -> list[str]:
    return ["-m", "gavatar_cl", "train", "--data", str(subject), "--out", str(run),
            "--quiet", "--scale-warmup", "0", *MODEL_ARGS, *extra]


def test_a_rank_that_dies_stops_the_other_and_the_run_resumes(subject, tmp_path):
    run = tmp_path / "run"
    procs = start_ranks(_train_argv(subject, run, "--epochs", "6", "--ckpt-every", "1",
                                    "--dist-timeout", "30"), 2)
    try:
        deadline = time.monotonic() + TIMEOUT
        while not (run / "stage1.pt").is_file():
            assert time.monotonic() < deadline, "no checkpoint written"
            assert procs[0].poll() is None, procs[0].communicate()[1][-3000:]
            time.sleep(0.05)
        procs[1].send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        _, err = procs[0].communicate(timeout=30 + 60)  # the timeout, and slack
        waited = time.monotonic() - t_kill
    finally:
        kill_all(procs)
    assert procs[0].returncode == 1, err[-3000:]
    assert "another rank died or stalled" in err and "last good checkpoint" in err, err
    assert waited < 90
    ck = read_checkpoint(run / "stage1.pt")  # intact: written atomically by rank 0
    assert 1 <= ck["iteration"] < ck["total_iterations"] == 12
    res = wait_all(start_ranks(["-m", "gavatar_cl", "train", "--out", str(run), "--resume",
                                "--quiet", "--dist-timeout", "30"], 2), TIMEOUT)
    assert [rc for rc, _ in res] == [0, 0], res[0][1][-3000:]
    ck = read_checkpoint(run / "stage1.pt")
    assert ck["iteration"] == ck["total_iterations"] == 12
    assert "resumed at iteration" in (run / "train.log").read_text()


def test_ranks_with_different_options_are_refused(subject, tmp_path):
    run = tmp_path / "run"
    procs = _start_mismatched(subject, run)  # rank r asks for seed r
    res = wait_all(procs, TIMEOUT)
    for rc, err in res:
        assert rc == 1, err[-3000:]
        assert "differs from rank 0 before training: config.train.seed is 1 there, 0 on " \
            "rank 0" in err, err[-3000:]
    assert not (run / "stage1.pt").exists()


def _start_mismatched(subject, run) -> list[subprocess.Popen]:
    port = free_port()
    return [subprocess.Popen([sys.executable, *_train_argv(subject, run, "--epochs", "1",
                                                           "--seed", str(r))],
                             env=rank_env(r, 2, port), cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
            for r in range(2)]


def test_train_many_two_subjects_and_resume(subject, tmp_path, capsys):
    other = tmp_path / "second"
    shutil.copytree(subject, other)
    runs = tmp_path / "runs"
    argv = ["train-many", str(subject), str(other), "--out", str(runs), "--procs", "2",
            "--job-timeout", str(TIMEOUT), "--train-args",
            " ".join(["--epochs", "1", "--scale-warmup", "0", *MODEL_ARGS])]
    assert main(argv) == 0
    out = capsys.readouterr().out
    summary = json.loads((runs / "summary.json").read_text())["runs"]
    assert [r["name"] for r in summary] == ["subject", "second"]
    for r in summary:
        assert r["status"] == "done" and not r["resumed"]
        assert r["metrics"]["stage1"]["iterations"] == 3
        assert r["name"] in out and f"{r['metrics']['stage1']['psnr']:.2f}" in out
    assert main(argv) == 0  # again: every run resumed, already finished
    assert all(r["resumed"] and r["status"] == "done"
               for r in json.loads((runs / "summary.json").read_text())["runs"])


def test_train_many_bad_input(subject, tmp_path, capsys):
    assert main(["train-many", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["train-many", str(subject), str(subject), "--out", str(tmp_path)]) == 2
    assert "share the run folder" in capsys.readouterr().err
    assert main(["train-many", str(subject), "--out", str(tmp_path),
                 "--train-args", "--epochs two"]) == 2
    assert "not gavatar train options" in capsys.readouterr().err
