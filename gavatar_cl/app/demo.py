"""``gavatar demo``'s job: the main job, end to end on the default subject.

Synthesises the default subject (if absent), trains both stages on a schedule sized for a
2-core CPU, evaluates each stage on every split, animates the novel-pose motions, exports a
3DGS PLY, and writes a one-page report (``report.md`` with ``report.json`` and a plot).
Re-running continues where a killed demo stopped: every step skips what is already done.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import matplotlib
import numpy as np

from gavatar_cl.app.animate import animate_run
from gavatar_cl.app.evaluate import main_eval
from gavatar_cl.app.export import export_run
from gavatar_cl.app.train import train_stages
from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.data import io, load_subject
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.runs import checkpoint_path, history_path, read_checkpoint, read_config
from gavatar_cl.train.stage1 import TrainConfig
from gavatar_cl.train.stage2 import Stage2Config

#: The demo's model and schedule, chosen by the measurements in the README (quality per
#: minute on 2 cores): 256 px renders of the 512 px subject, UV 128 (10k Gaussians), a
#: 32-channel feature tensor smoothed by 3x3 convolutions (the paper: 5x5; 3x3 trains a
#: stage-1 iteration in 0.76x the time, bench/results/train_ab_quiet2.json, for a test PSNR
#: 0.04-0.16 dB lower after stage 2 and 0.14-0.27 dB after stage 1 in two runs,
#: bench/results/demo_net_check.json and demo.json) and a 6x128 MLP.
DEMO = dict(image_size=256, query_res=128, feat_channels=32, feat_res=128, mlp_width=128,
            mlp_depth=6, mlp_skip=4, conv_kernel=3, encoder_width=16, epochs=24,
            stage2_epochs=8)
#: The same on a toy subject, for a check in a minute (``--quick``; not the paper's target).
QUICK = dict(image_size=64, query_res=64, feat_channels=16, feat_res=32, mlp_width=32,
             mlp_depth=3, mlp_skip=2, conv_kernel=5, encoder_width=8, epochs=6,
             stage2_epochs=2)
QUICK_SUBJECT = dict(size=64, n_train=8, n_test=4, n_novel_pose=4, n_novel_view=4,
                     supersample=1)


#: The schedules' keys that are model options (:class:`AvatarConfig` fields).
MODEL_KEYS = ("query_res", "feat_channels", "feat_res", "mlp_width", "mlp_depth", "mlp_skip",
              "conv_kernel", "encoder_width")


def _configs(sched: dict, backend: str, lpips: str | None):
    """(TrainConfig, AvatarConfig, Stage2Config) of a schedule; the rest at their defaults
    (motion refinement decided by the data)."""
    return (TrainConfig(epochs=sched["epochs"], backend=backend,
                        image_size=sched["image_size"], lpips_weights=lpips),
            AvatarConfig(**{k: sched[k] for k in MODEL_KEYS}),
            Stage2Config(epochs=sched["stage2_epochs"], lpips_weights=lpips))


def _stage_seconds(run: Path, stage: int) -> float | None:
    p = history_path(run, stage)
    if not p.is_file():
        return None
    return float(sum(h["time"]["total"] for h in io.read_json(p)["iterations"]))


def run_demo(workdir: str | Path = "gavatar_demo", *, backend: str = "opencl",
             quick: bool = False, lpips_weights: str | None = None,
             data: str | Path | None = None) -> dict:
    """Run (or continue) the demo in ``workdir``; returns the report dict."""
    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    sched = QUICK if quick else DEMO
    steps: dict[str, float] = {}
    t_all = time.perf_counter()

    # 1. The subject.
    t = time.perf_counter()
    subj = Path(data) if data else work / "subject"
    if data is None:
        cfg = SynthConfig(**QUICK_SUBJECT) if quick else SynthConfig()
        print(f"[demo] subject: {subj} (synthetic default subject; resumes if partial)")
        generate(subj, cfg)
    load_subject(subj)
    steps["subject"] = time.perf_counter() - t

    # 2. Training, both stages (continues a stopped run).
    run = work / "run"
    resume = (run / "config.json").is_file()
    if resume:
        old = read_config(run)
        want = {k: sched[k] for k in MODEL_KEYS}
        # a run written before an option existed has that option's default
        have = {k: old["model"].get(k, getattr(AvatarConfig(), k)) for k in want}
        if have != want or old["train"]["epochs"] != sched["epochs"]:
            raise SystemExit(f"gavatar demo: {run} holds another configuration ({have}); "
                             f"move it away or use another --workdir")
    print(f"[demo] training {run} (backend {backend})"
          + (" — continuing the stopped run" if resume else ""))
    t = time.perf_counter()
    tc, mc, c2 = _configs(sched, backend, lpips_weights)
    train_stages(run, subj, [1, 2], tc, mc, c2, resume=resume)
    steps["training"] = time.perf_counter() - t

    # 3. Evaluation after each stage.
    t = time.perf_counter()
    metrics = {s: main_eval(run, None, backend=backend, stage=s, lpips_weights=lpips_weights)
               for s in (1, 2)}
    steps["evaluation"] = time.perf_counter() - t

    # 4. Animation (the novel-pose motions, after stage 2 and after stage 1) and the PLY.
    t = time.perf_counter()
    anim = {}
    for s in (2, 1):
        anim[s] = animate_run(run, "novel_pose", run / "animate" / f"novel_pose_stage{s}.mp4",
                              backend=backend, stage=s, write_frames=False,
                              n_frames=12 if quick else None)
    turn = animate_run(run, "apose", run / "animate" / "turntable.gif", fmt="gif",
                       turntable=True, backend=backend, stage=2, write_frames=False,
                       n_frames=12 if quick else 36)
    ply = export_run(run, run / "avatar_canonical.ply")
    steps["animation"] = time.perf_counter() - t
    steps["total"] = time.perf_counter() - t_all

    ck = {s: read_checkpoint(checkpoint_path(run, s)) for s in (1, 2)}
    report = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "quick": quick, "backend": backend, "device": anim[2]["device"],
        "machine": f"{platform.processor() or platform.machine()}, {_cpus()} CPUs",
        "subject": str(subj.resolve()), "run": str(run.resolve()),
        "schedule": sched, "gaussians": ck[1]["num_gaussians"],
        "iterations": {s: ck[s]["iteration"] for s in (1, 2)},
        "training_seconds": {s: _stage_seconds(run, s) for s in (1, 2)},
        "metrics": {s: {k: {m: v[m] for m in ("psnr", "ssim", "lpips", "frames") if m in v}
                        for k, v in metrics[s].items()} for s in (1, 2)},
        "animation": {f"stage{s}": {k: anim[s][k] for k in ("frames", "fps", "fps_warm",
                                                            "size")} for s in (2, 1)},
        "turntable": Path(turn["video"]).name,
        "ply": ply["path"], "steps_seconds": steps,
        "lpips": "on" if lpips_weights else "off (no --lpips-weights; nothing downloaded)",
        "target": {"minutes": 30, "test_psnr_db": 28.0},
    }
    report = json.loads(json.dumps(report))  # int keys -> str, as written
    io.write_json(run / "report.json", report)
    _plot(run, run / "report_curves.png")
    io.write_bytes(run / "report.md", _markdown(report, run).encode())
    print(f"[demo] report: {run / 'report.md'}")
    return report


def _cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def _plot(run: Path, path: Path) -> None:
    """Train PSNR against training time for both stages, test PSNR per stage as points."""
    # pyplot only here, after choosing the file-only Agg backend: imported earlier it would
    # pick an interactive backend for every ``gavatar`` command.
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    t0 = 0.0
    for s, colour in ((1, "tab:blue"), (2, "tab:orange")):
        hist = io.read_json(history_path(run, s))["iterations"]
        t = t0 + np.cumsum([h["time"]["total"] for h in hist]) / 60
        p = np.array([h["psnr"] for h in hist])
        k = max(1, len(p) // 60)
        ax.plot(t, p, color=colour, alpha=0.25, lw=0.8)
        smooth = np.convolve(p, np.ones(k) / k, mode="valid")
        ax.plot(t[k - 1:], smooth, color=colour, label=f"stage {s} train PSNR")
        m = run / "eval" / f"stage{s}" / "test.json"
        if m.is_file():
            ax.scatter([t[-1]], [io.read_json(m)["psnr"]], color=colour, marker="*", s=120,
                       zorder=3, label=f"stage {s} test PSNR")
        t0 = float(t[-1])
    ax.axhline(28.0, color="grey", ls="--", lw=0.8, label="target 28 dB")
    ax.set_xlabel("training time (min)")
    ax.set_ylabel("PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    io.write_figure(path, fig)


def _markdown(r: dict, run: Path) -> str:
    m = r["metrics"]
    splits = list(m["1"])
    lines = [f"# gavatar demo report — {r['date']}", "",
             f"Backend **{r['backend']}** on **{r['device']}** ({r['machine']}). "
             f"{r['gaussians']} Gaussians; schedule: "
             + ", ".join(f"{k} {v}" for k, v in r["schedule"].items())
             + f". LPIPS {r['lpips']}.", "",
             "## Metrics per stage and split", "",
             "| split | stage 1 PSNR | stage 1 SSIM | stage 2 PSNR | stage 2 SSIM |",
             "|---|---|---|---|---|"]
    for s in splits:
        a, b = m["1"][s], m["2"][s]
        lines.append(f"| {s} ({a['frames']} frames) | {a['psnr']:.2f} dB | {a['ssim']:.4f} | "
                     f"{b['psnr']:.2f} dB | {b['ssim']:.4f} |")
    tt = r["training_seconds"]
    st = r["steps_seconds"]
    test2 = m["2"].get("test", {}).get("psnr")
    lines += ["", "## Time", "",
              f"- training: stage 1 {tt['1'] / 60:.1f} min ({r['iterations']['1']} iterations), "
              f"stage 2 {tt['2'] / 60:.1f} min ({r['iterations']['2']} iterations)",
              "- steps this session: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in st.items()),
              f"- target: the whole demo in at most {r['target']['minutes']} min and test PSNR "
              f">= {r['target']['test_psnr_db']} dB — "
              + ("met" if test2 is not None and test2 >= r["target"]["test_psnr_db"]
                 and st["total"] <= 60 * r["target"]["minutes"] else "not met")
              + (" (quick mode: a toy subject, not the target's)" if r["quick"] else ""),
              "", "## Animation", ""]
    for k, v in r["animation"].items():
        lines.append(f"- {k}: {v['frames']} frames at {v['size'][0]}x{v['size'][1]}, "
                     f"{v['fps_warm']:.1f} FPS rendering (network, skinning, rasterizer; "
                     f"{v['fps']:.1f} FPS including the first frame)")
    lines += [f"- videos: `animate/novel_pose_stage2.mp4`, `animate/novel_pose_stage1.mp4`, "
              f"`animate/turntable.gif`; 3DGS PLY: `{Path(r['ply']).name}`", "",
              "## Training curves", "", "![curves](report_curves.png)", "",
              "## Test frames (truth | render | error x4)", ""]
    for s in ("1", "2"):
        for split in splits:
            if (run / "eval" / f"stage{s}" / f"{split}_grid.png").is_file():
                lines.append(f"Stage {s}, {split}: ![](eval/stage{s}/{split}_grid.png)")
    return "\n".join(lines) + "\n"


__all__ = ["DEMO", "QUICK", "run_demo"]
