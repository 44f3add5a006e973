"""Speed against error: model only what the scene needs.

    python bench/pareto.py --data /tmp/subj   # 9 configurations around the DEMO point
    python bench/pareto.py                    # the same on a reduced generated subject
    python bench/pareto.py --quick            # a tiny generated subject, 3 configs (tests)
    python bench/pareto.py --data HARD --time-budget 4 --configs budget demo img128 img512 \
        --eval-frames 8 --json bench/results/pareto_hard.json
                                              # budget by need against fixed configs, 4 min each

One axis at a time is varied around the DEMO point of gavatar_cl/app/demo.py (256 px renders,
UV 128, a 32-channel feature tensor, a 6x128 MLP, isotropic Gaussians of opacity 1 -- the
paper's kernel): the query UV resolution (how many Gaussians), the render size, the
network width (with the feature channels), and the kernel variant (anisotropic scales and
rotations; a learned opacity). Each configuration trains stage 1 only, from the same seed,
for the same fixed number of iterations (motion refinement off, LPIPS off), then is
measured for

- training time: the median iteration (after two warm-up iterations) and the budget's
  time (that median x the iterations; the loop's wall time is stored too);
- animation FPS at its render size: stage 1 with the decode cached once, skinning and
  rasterizing every frame of the ``walk`` motion, median over frames after warm-up;
- test and novel-pose PSNR (gavatar_cl.eval.metrics.evaluate_run on the first
  ``--eval-frames`` frames of each split, at the configuration's render size).

The Pareto fronts (maximise FPS and test PSNR; minimise training time and maximise test
PSNR) are listed in the JSON and drawn in the PNG (FPS on a log axis, the front as a step
line, the DEMO point starred; a second panel: training seconds against PSNR). The budget
is short: PSNRs are those of an early avatar, comparable with each other (same data, seed
and schedule), not with a fully trained one.

With ``--time-budget MIN`` the table asks what ``gavatar train --time-budget MIN`` buys:
a ``budget`` row is added, the render size and UV resolution that
gavatar_cl.app.train.budget_configs plans for the subject and MIN (the plan is stored),
and every row, budget included, trains stage 1 for the same wall time, MIN minutes,
instead of the same iterations: its epochs are what MIN holds at its own measured
iteration time (the median of a short probe of the same training), so its learning-rate
schedule runs to the end, and a wall-clock cap stops it at MIN if the estimate was short.
A cheap configuration so gets more iterations, a costly one fewer, as a user with MIN
minutes would. The scale warm-up is TrainConfig's default (what ``gavatar train`` uses);
motion refinement and LPIPS stay off. Scores are taken at the subject's native size (the
renders enlarged bilinearly to it, so a 256 px avatar is judged on the 512 px truth
like a 512 px one), over the whole frame and over the subject's box, on test (the
stored, for the hard subject estimated, poses) and novel_pose (the true poses).
"""

from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sys
import time
from pathlib import Path

import tables
import torch
from avatars import CACHE, animation_setup, cached_subject
from common import BenchParser, command, environment, median, print_environment, write_json
from tables import PARETO

from gavatar_cl.app.demo import DEMO, QUICK
from gavatar_cl.app.evaluate import evaluate_run
from gavatar_cl.app.train import budget_configs
from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.data import io, load_subject
from gavatar_cl.data.synth import SynthConfig
from gavatar_cl.runs import history_path, read_config
from gavatar_cl.train.loop import milestones
from gavatar_cl.train.stage1 import TrainConfig, train_stage1
from gavatar_cl.train.stage2 import Stage2Config

MOTION = "walk"
MODEL_KEYS = ("query_res", "feat_channels", "feat_res", "mlp_width", "mlp_depth", "mlp_skip")


def _base(quick: bool) -> dict:
    """The DEMO point (QUICK's toy with ``quick``): model options and render size."""
    s = QUICK if quick else DEMO
    return {"image_size": s["image_size"], **{k: s[k] for k in MODEL_KEYS},
            "anisotropic": False, "learn_opacity": False}


#: (name, axis, changes to the DEMO point); the DEMO point itself is "demo".
CONFIGS = [
    ("demo", "demo", {}),
    ("uv64", "query_res", {"query_res": 64}),
    ("uv256", "query_res", {"query_res": 256}),
    ("img128", "image_size", {"image_size": 128}),
    ("img512", "image_size", {"image_size": 512}),
    ("w32c16", "width", {"mlp_width": 32, "feat_channels": 16}),
    ("w64c32", "width", {"mlp_width": 64, "feat_channels": 32}),
    ("aniso", "kernel", {"anisotropic": True}),
    ("opacity", "kernel", {"learn_opacity": True}),
]
QUICK_CONFIGS = [
    ("demo", "demo", {}),  # QUICK's toy point stands in for DEMO
    ("uv32", "query_res", {"query_res": 32}),
    ("aniso", "kernel", {"anisotropic": True}),
]
#: --time-budget: the configs compared with the plan's by default (the plan's row is "budget").
BUDGET_CONFIGS = ("demo", "img512", "uv256")
QUICK_BUDGET_CONFIGS = ("demo", "img32")
#: --quick --time-budget's extra point: renders smaller than the subject, to be enlarged.
QUICK_EXTRA = [("img32", "image_size", {"image_size": 32})]
#: The reduced subject made when no --data is given (512 px: the largest render size).
SUBJECT = dict(size=512, n_train=24, n_test=4, n_novel_pose=4, n_novel_view=0, supersample=1,
               texture_size=1024)
QUICK_SUBJECT = dict(size=64, n_train=8, n_test=2, n_novel_pose=2, n_novel_view=0,
                     supersample=1, texture_size=128)


def variant(c: dict) -> str:
    """The rasterizer kernel variant of a configuration."""
    if c["anisotropic"] and c["learn_opacity"]:
        return "aniso+opacity"
    return "anisotropic" if c["anisotropic"] else (
        "learned opacity" if c["learn_opacity"] else "isotropic, opacity 1")


def subject(quick: bool, cache: Path = CACHE) -> Path:
    """A reduced synthetic default subject, generated into ``cache`` (reused if present)."""
    return cached_subject(SynthConfig(**(QUICK_SUBJECT if quick else SUBJECT)), cache,
                          "pareto_subject")


def model_config(c: dict) -> AvatarConfig:
    """The AvatarConfig of a configuration (motion refinement off)."""
    return AvatarConfig(**{k: c[k] for k in MODEL_KEYS}, anisotropic=c["anisotropic"],
                        learn_opacity=c["learn_opacity"], motion_refinement=False)


def base_train_config(args) -> TrainConfig:
    """The DEMO schedule's stage-1 TrainConfig every configuration starts from (its render
    size, and with --time-budget its epochs, are set per configuration)."""
    return TrainConfig(epochs=DEMO["epochs"], image_size=DEMO["image_size"],
                       backend=args.backend, ckpt_every=0, seed=0)


def plan(data: Path, base: dict, args) -> tuple[dict, dict]:
    """(the budget row's configuration, the plan's record): the render size and UV
    resolution budget_configs (``gavatar train --time-budget``) plans for ``data``."""
    tc, mc, _, b = budget_configs(data, args.time_budget, base_train_config(args),
                                  model_config(base), Stage2Config(),
                                  log=lambda m: print(f"    {m}", flush=True))
    return {**base, "image_size": tc.image_size, "query_res": mc.query_res}, b.to_json()


#: --time-budget: iterations of the probe that times a configuration's training.
PROBE_ITERS = 24


def epochs_within(data: Path, n_frames: int, run: Path, c: dict, args) -> tuple[int, float]:
    """(stage-1 epochs that fill --time-budget at ``c``, the s/iteration they assume): the
    median iteration (after two) of a probe, ``PROBE_ITERS`` iterations of the same
    training (optimiser steps included; a few timed renders without them, the plan's
    budget.iteration_seconds, read 1.5x slow here)."""
    if run.exists():
        shutil.rmtree(run)
    tc = dataclasses.replace(base_train_config(args), image_size=c["image_size"])
    torch.manual_seed(0)
    train_stage1(data, run, tc, model_config(c), progress=False, stop_after=PROBE_ITERS)
    tot = [h["time"]["total"] for h in io.read_json(history_path(run, 1))["iterations"]]
    s1 = median(tot[min(2, len(tot) - 1):])
    shutil.rmtree(run)
    return max(1, round(60 * args.time_budget / (n_frames * s1))), s1


def train(data: Path, run: Path, c: dict, args, epochs: int | None = None) -> dict:
    """Stage 1 of the DEMO schedule, stopped after ``args.iters`` iterations; with
    ``epochs`` (--time-budget) that many epochs, capped at the budget's wall time."""
    if run.exists():
        shutil.rmtree(run)
    mc = model_config(c)
    tc = dataclasses.replace(base_train_config(args), image_size=c["image_size"])
    if epochs is None:
        tc = dataclasses.replace(tc, scale_warmup_iters=args.scale_warmup)
        stop, limit = args.iters, None
    else:
        tc = dataclasses.replace(tc, epochs=epochs)
        stop, limit = None, 60 * args.time_budget
    torch.manual_seed(0)
    s = train_stage1(data, run, tc, mc, progress=False, stop_after=stop, time_limit=limit)
    hist = io.read_json(history_path(run, 1))["iterations"]
    tot = [h["time"]["total"] for h in hist]
    skip = min(2, len(tot) - 1)  # the first iterations build kernels, warm caches
    per = median(tot[skip:])
    return {"iterations": s["iterations"], "s_per_iter": per, "budget_s": per * len(tot),
            "s_per_iter_min": min(tot[skip:]),
            "wall_s": s["seconds"], "train_psnr_last": s["psnr"],
            "num_gaussians": s["num_gaussians"],
            "lr_first_step_iteration": s["total_iterations"] // tc.epochs
            * milestones(tc.epochs)[0]}


def _animation_setup(run: Path, args) -> dict:
    anim = animation_setup(run, 1)
    model, size = anim.model, anim.cfg["image_size"]
    pose, trans, K, E = anim.frames(MOTION, args.frames + args.warmup, size)
    t0 = time.perf_counter()
    cached = model.decode()  # stage 1: pose-independent, decoded once
    decode_s = time.perf_counter() - t0
    params = sum(p.numel() for p in model.network_parameters()) + model.features.numel()
    return {"model": model, "size": size, "K": K, "E": E, "pose": pose, "trans": trans,
            "bg": anim.bg, "cached": cached, "decode_s": decode_s, "parameters": int(params)}


@torch.no_grad()
def animation_fps(runs: dict[str, Path], args) -> dict[str, dict]:
    """Stage-1 animation of every run: decode once, then skin + rasterize each frame of the
    motion. The runs take turns frame by frame (the order rotating), so the machine's load
    bursts hit every configuration alike."""
    setups = {name: _animation_setup(run, args) for name, run in runs.items()}
    names = list(setups)
    times = {n: {"total": [], "skinning": [], "rasterize": []} for n in names}
    finite = dict.fromkeys(names, True)
    for i in range(args.frames + args.warmup):
        for name in names[i % len(names):] + names[:i % len(names)]:
            s = setups[name]
            t0 = time.perf_counter()
            r = s["model"].render(None, s["K"], s["E"], s["size"], s["size"],
                                  pose=s["pose"][i:i + 1], trans=s["trans"][i:i + 1],
                                  backend=args.backend, bg=s["bg"], decoded=s["cached"])
            dt = time.perf_counter() - t0
            finite[name] &= bool(torch.isfinite(r.images).all())
            if i >= args.warmup:
                times[name]["total"].append(dt)
                for k in ("skinning", "rasterize"):
                    times[name][k].append(r.timings[k])
    out = {}
    for name in names:
        t = times[name]
        out[name] = {"fps": 1.0 / median(t["total"]), "ms_per_frame": 1e3 * median(t["total"]),
                     "ms": {k: 1e3 * median(t[k]) for k in ("skinning", "rasterize")},
                     "decode_once_ms": 1e3 * setups[name]["decode_s"], "frames": args.frames,
                     "warmup_frames": args.warmup, "parameters": setups[name]["parameters"],
                     "frame_ms": [round(1e3 * v, 2) for v in t["total"]],
                     "images_finite": finite[name]}
    return out


def evaluate(run: Path, args, score_size: int | None = None) -> dict:
    """Test and novel-pose scores at the run's size; with ``score_size`` at that size (the
    renders resized to it), with the subject's box and the poses used too."""
    splits = load_subject(read_config(run)["data"], check_images=False).splits
    out = {}
    for split in ("test", "novel_pose"):
        if split in splits:
            r = evaluate_run(run, split, backend=args.backend, max_frames=args.eval_frames,
                             grid=False, stage=1, score_size=score_size)
            out[split] = {"psnr": r["psnr"], "ssim": r["ssim"], "frames": r["frames"]}
            if score_size is not None:
                out[split].update(box=r["box"], size=r["size"], poses=r["poses"])
    return out


def dominates(a: tuple, b: tuple) -> bool:
    """``a`` dominates ``b`` (both maximised in every coordinate)."""
    return all(x >= y for x, y in zip(a, b, strict=True)) and a != b


def pareto_front(points: dict[str, tuple]) -> list[str]:
    """Names of the non-dominated points (every coordinate maximised)."""
    return [k for k, p in points.items()
            if not any(dominates(q, p) for j, q in points.items() if j != k)]


def fronts(rows: list[dict]) -> dict:
    ok = [r for r in rows if math.isfinite(r["test_psnr"])]
    return {
        "fps_vs_test_psnr": pareto_front({r["name"]: (r["fps"], r["test_psnr"]) for r in ok}),
        "train_time_vs_test_psnr": pareto_front(
            {r["name"]: (-r["budget_s"], r["test_psnr"]) for r in ok}),
    }


def _save_figure(fig, title: str, path: Path) -> Path:
    """The plots' common finish: a grid and a legend on each panel, the title, the PNG
    written atomically."""
    for ax in fig.axes:
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    io.write_figure(path, fig, dpi=110)
    return path


def plot(rows: list[dict], fr: dict, path: Path, title: str,
         base_label: str = "DEMO point") -> Path:
    """Both panels to a PNG, written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    panels = [(axes[0], "fps", "animation FPS (stage 1, log)", fr["fps_vs_test_psnr"], 1),
              (axes[1], "budget_s", "training seconds for the budget (log)",
               fr["train_time_vs_test_psnr"], -1)]
    for ax, key, xlabel, front, sign in panels:
        for r in rows:
            demo, on = r["name"] == "demo", r["name"] in front
            ax.scatter(r[key], r["test_psnr"], s=220 if demo else 45,
                       marker="*" if demo else "o", zorder=3,
                       c="tab:red" if demo else ("tab:blue" if on else "tab:gray"),
                       edgecolors="tab:blue" if on else "none", linewidths=1.5,
                       label=base_label if demo else None)
            ax.annotate(r["name"], (r[key], r["test_psnr"]), textcoords="offset points",
                        xytext=(6, 5), fontsize=8)
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.margins(0.12)
        (x0, x1), (y0, _) = ax.get_xlim(), ax.get_ylim()
        pts = sorted((r[key], r["test_psnr"]) for r in rows if r["name"] in front)
        if pts:  # the boundary of the region the front dominates, as a staircase
            if sign > 0:  # more FPS is better: PSNR falls along the front
                xs, ys = [x0], [pts[0][1]]
                for (xa, ya), (_, yb) in zip(pts, pts[1:] + [(None, y0)], strict=True):
                    xs += [xa, xa]
                    ys += [ya, yb]
            else:  # fewer seconds are better: PSNR rises along the front
                xs, ys = [pts[0][0]], [y0]
                for (xa, ya), (xb, _) in zip(pts, pts[1:] + [(x1, None)], strict=True):
                    xs += [xa, xb]
                    ys += [ya, ya]
            ax.plot(xs, ys, c="tab:blue", lw=1.2, zorder=2, label="Pareto front")
            ax.set_xlim(x0, x1)
            ax.set_ylim(bottom=y0)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("test PSNR (dB)")
    return _save_figure(fig, title, path)


def budget_fronts(rows: list[dict]) -> dict:
    """--time-budget's fronts: FPS against the box PSNR of test and of novel_pose (the
    training time is the same for every row, so it is no axis)."""
    ok = [r for r in rows if r["test_box_psnr"] is not None
          and math.isfinite(r["test_box_psnr"])]
    return {f"fps_vs_{split}_psnr": pareto_front(
        {r["name"]: (r["fps"], r[f"{split}_box_psnr"]) for r in ok
         if r[f"{split}_box_psnr"] is not None}) for split in ("test", "novel_pose")}


def plot_budget(rows: list[dict], fr: dict, path: Path, title: str, native: int) -> Path:
    """--time-budget's PNG: FPS (log) against test and novel-pose box PSNR, the plan's row
    starred, a row that is the plan's point named with it, the fronts joined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    alias = {r["same_as"]: r["name"] for r in rows if r.get("same_as")}
    shown = [r for r in rows if not r.get("same_as")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for ax, split in zip(axes, ("test", "novel_pose"), strict=True):
        key, front = f"{split}_box_psnr", set(fr[f"fps_vs_{split}_psnr"])
        for r in shown:
            plan = r["name"] == "budget" or alias.get(r["name"]) == "budget"
            on = r["name"] in front
            ax.scatter(r["fps"], r[key], s=220 if plan else 45, marker="*" if plan else "o",
                       c="tab:red" if plan else ("tab:blue" if on else "tab:gray"), zorder=3,
                       edgecolors="tab:blue" if on else "none", linewidths=1.5)
            label = r["name"] + (f" = {alias[r['name']]}" if r["name"] in alias else "")
            ax.annotate(f"{label} ({r['config']['image_size']} px, UV "
                        f"{r['config']['query_res']})", (r["fps"], r[key]),
                        textcoords="offset points", xytext=(6, 5), fontsize=8)
        pts = sorted((r["fps"], r[key]) for r in shown if r["name"] in front)
        ax.plot(*zip(*pts, strict=True), c="tab:blue", lw=1, zorder=2, label="Pareto front")
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.margins(0.15)
        ax.set_xlabel("animation FPS (stage 1, log)")
        ax.set_ylabel(f"{split} PSNR, subject's box, at {native} px (dB)")
    return _save_figure(fig, title, path)


def by_time(p, args, argv, data: Path, source: dict, env: dict, base: dict,
            t_all: float) -> int:
    """--time-budget MIN: the plan's row and the chosen configs, each trained for MIN
    minutes of wall time, scored at the subject's size (the module docstring)."""
    q, minutes = args.quick, args.time_budget
    load0 = os.getloadavg()
    print(f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}", flush=True)
    known = (QUICK_CONFIGS + QUICK_EXTRA) if q else CONFIGS
    names = args.configs or list(QUICK_BUDGET_CONFIGS if q else BUDGET_CONFIGS)
    unknown = set(names) - {n for n, _, _ in known} - {"budget"}
    if unknown:
        p.error(f"unknown configs {sorted(unknown)}; known: budget, "
                f"{', '.join(n for n, _, _ in known)}")
    subject = load_subject(data, splits=["train"])
    native = max(subject["train"].image_size)
    print(f"budget by need: what `gavatar train --time-budget {minutes:g}` plans for {data} "
          f"...", flush=True)
    t0 = time.perf_counter()
    bc, plan_record = plan(data, base, args)
    plan_s = time.perf_counter() - t0
    print(f"  plan ({plan_s:.0f} s): {bc['image_size']} px, UV {bc['query_res']}", flush=True)
    configs = [("budget", "budget", bc)] + [(n, a, {**base, **ch}) for n, a, ch in known
                                            if n in names and n != "budget"]
    print(f"{len(configs)} configurations, stage 1 only, each for {minutes:g} min of wall "
          f"time (epochs from its probed s/iter, capped at {minutes:g} min), motion "
          f"refinement off, LPIPS off; scored at {native} px (the subject's size); FPS: "
          f"{args.frames} frames of `{MOTION}` after {args.warmup}; PSNR: first "
          f"{args.eval_frames} frames of test and novel_pose", flush=True)
    work = Path(args.workdir or CACHE / f"{'pareto_quick' if q else 'pareto'}_budget_runs")
    rows, same = [], {}
    for name, axis, c in configs:
        twin = next((r["name"] for r in rows if r.get("config") == c), None)
        if twin is not None:  # the plan's point is one of the fixed ones: trained once
            same[name] = twin
            rows.append({"name": name, "axis": axis, "same_as": twin})
            print(f"  {name}: the same configuration as {twin}: not trained again", flush=True)
            continue
        print(f"  {name}: UV {c['query_res']}, {c['image_size']} px, MLP {c['mlp_depth']}x"
              f"{c['mlp_width']}, {c['feat_channels']} ch, {variant(c)} ...", flush=True)
        t0 = time.perf_counter()
        run = work / name
        epochs, s1 = epochs_within(data, len(subject["train"]), work / f"{name}_probe", c,
                                   args)
        tr = train(data, run, c, args, epochs=epochs)
        ev = evaluate(run, args, score_size=native)
        rows.append({"name": name, "axis": axis, "config": c, "variant": variant(c), **tr,
                     "epochs": epochs, "probe_s_per_iter": s1,
                     "total_iterations": epochs * len(subject["train"]),
                     "schedule_done": tr["iterations"] / (epochs * len(subject["train"])),
                     "test_psnr": ev["test"]["psnr"],
                     "test_box_psnr": ev["test"]["box"]["psnr"],
                     "novel_pose_psnr": ev.get("novel_pose", {}).get("psnr"),
                     "novel_pose_box_psnr": ev.get("novel_pose", {}).get("box", {}).get("psnr"),
                     "eval": ev, "run": str(run), "seconds": time.perf_counter() - t0})
        r = rows[-1]
        print(f"    {epochs} epochs planned ({s1:.3f} s/iter probed), {r['iterations']} "
              f"iterations in {r['wall_s']:.0f} s ({r['s_per_iter']:.3f} s/iter); test "
              f"{r['test_psnr']:.2f} dB (box {r['test_box_psnr']:.2f}) at {native} px",
              flush=True)
    print("  animation FPS, all configs taking turns frame by frame ...", flush=True)
    anim = animation_fps({r["name"]: Path(r["run"]) for r in rows if "run" in r}, args)
    for r in rows:
        if "run" in r:
            r["fps"] = anim[r["name"]]["fps"]
            r["animation"] = anim[r["name"]]
    by = {r["name"]: r for r in rows}
    rows = [{**by[r["same_as"]], **r} if "same_as" in r else r for r in rows]
    fr = budget_fronts(rows)
    print(tables.PARETO_BUDGET.text({"results": rows, "fronts": fr}))
    for k, v in fr.items():
        print(f"Pareto front {k} (PSNR over the subject's box): {', '.join(v)}")
    elapsed = time.perf_counter() - t_all
    title = (f"budget by need ({minutes:g} min) against fixed configs, each trained "
             f"{minutes:g} min (stage 1; {env['opencl_device'].split(' (')[0]})")
    png = plot_budget(rows, fr, args.png, title, native)
    load = os.getloadavg()
    out = write_json(args.json, {
        "benchmark": "pareto", "mode": "time_budget", "command": command("pareto.py", argv),
        "environment": env, "data": source, "base_point": {"name": "QUICK" if q else "DEMO",
                                                            **base},
        "time_budget": {"minutes": minutes, "plan": plan_record, "plan_seconds": plan_s,
                        "budget_row": {k: bc[k] for k in ("image_size", "query_res")},
                        "same_as": same},
        "protocol": {
            "training": f"stage 1 only, every row for {minutes:g} min of wall time: "
                        f"epochs = round({minutes:g} min / (train frames x its stage-1 "
                        f"s/iter: the median of a {PROBE_ITERS}-iteration probe of the same "
                        f"training), the loop capped "
                        f"at {minutes:g} min (time_limit); TrainConfig's defaults "
                        f"(scale warm-up scaled from the paper's), batch 1, seed 0, motion "
                        f"refinement off, LPIPS off",
            "time_limit_s": 60 * minutes, "motion_refinement": False, "lpips": False,
            "score_size": native,
            "psnr": f"evaluate_run, first {args.eval_frames} frames of test (stored poses) "
                    f"and novel_pose (true poses where the subject has them), at {native} px "
                    f"(the subject's size; renders enlarged bilinearly), whole frame and "
                    f"the subject's box (true masks)",
            "fps": f"stage 1, decode cached once, model.render per frame of `{MOTION}` at "
                   f"the config's render size, median of {args.frames} frames after "
                   f"{args.warmup}; configs take turns frame by frame",
            "budget_s": "s_per_iter (median after 2) x iterations; wall_s: the loop's",
            "backend": args.backend},
        "fronts": fr, "fronts_note": "FPS against the PSNR in the subject's box at the "
                                     "subject's size, of test and of novel_pose (every row "
                                     "trained for the same wall time)",
        "load_average_start": list(load0), "load_average_end": list(load),
        "threads": {k: os.environ[k] for k in ("OMP_NUM_THREADS", "POCL_MAX_PTHREAD_COUNT")
                    if k in os.environ},
        "results": rows, "plot": str(png), "seconds": elapsed})
    print(f"wrote {out} and {png} ({elapsed:.0f} s)")
    return 0


def main(argv=None) -> int:
    p = BenchParser(__doc__, "pareto", "tiny subject, 3 configs (< 1 min)")
    p.add_argument("--data", default=None,
                   help="a subject folder (default: a reduced generated subject, cached)")
    p.add_argument("--configs", nargs="+", default=None, help="a subset of the configs, by name")
    p.add_argument("--iters", type=int, default=None,
                   help="training iterations, the same for every config (default 150; quick 12)")
    p.add_argument("--scale-warmup", type=int, default=None,
                   help="scale warm-up iterations (default: a tenth of --iters, at least 1)")
    p.add_argument("--eval-frames", type=int, default=None,
                   help="frames evaluated per split (default 4; quick 2)")
    p.add_argument("--frames", type=int, default=None, help="animation frames measured")
    p.add_argument("--warmup", type=int, default=None, help="animation frames before those")
    p.add_argument("--backend", default="opencl", choices=["opencl", "torch"])
    p.add_argument("--workdir", default=None, help="where the runs go (default: the cache)")
    p.add_argument("--png", default=None)
    p.add_argument("--time-budget", type=float, default=None, metavar="MIN",
                   help="add the `budget` row (what gavatar train --time-budget MIN plans) "
                   "and train every row for MIN minutes of wall time, not --iters; scored "
                   "at the subject's size (default configs: budget, "
                   f"{', '.join(BUDGET_CONFIGS)})")
    args = p.parse_args(argv)
    if args.time_budget is not None and not args.time_budget > 0:
        p.error(f"--time-budget: minutes must be > 0, got {args.time_budget}")
    q = args.quick
    args.iters = args.iters or (12 if q else 150)
    if args.scale_warmup is None:
        args.scale_warmup = max(1, args.iters // 10)
    args.eval_frames = args.eval_frames or (2 if q else 4)
    args.frames = args.frames or (6 if q else 40)
    args.warmup = args.warmup if args.warmup is not None else (1 if q else 2)
    stem = "pareto_quick" if q else "pareto"
    args.png = Path(args.png or args.json.with_suffix(".png"))
    work = Path(args.workdir or CACHE / f"{stem}_runs")

    env = environment()
    print_environment(env)
    t_all = time.perf_counter()
    if args.data:
        data = Path(args.data)
        source = {"source": "given subject", "path": str(data.resolve())}
    else:
        t0 = time.perf_counter()
        data = subject(q)
        opts = QUICK_SUBJECT if q else SUBJECT
        source = {"source": "generated reduced subject (cached)", "path": str(data),
                  "options": opts, "seconds": time.perf_counter() - t0}
        print(f"data: no --data given: a reduced synthetic default subject ({opts['size']} px, "
              f"{opts['n_train']} train / {opts['n_test']} test / {opts['n_novel_pose']} "
              f"novel-pose frames, 1 sample per pixel) in {data} (reused if present)")
    if args.data:
        print(f"data: {data}")
    base = _base(q)
    if args.time_budget is not None:
        return by_time(p, args, argv, data, source, env, base, t_all)
    configs = QUICK_CONFIGS if q else CONFIGS
    if args.configs:
        unknown = set(args.configs) - {n for n, _, _ in configs}
        if unknown:
            p.error(f"unknown configs {sorted(unknown)}; known: {[n for n, _, _ in configs]}")
        configs = [c for c in configs if c[0] in args.configs]
    print(f"{len(configs)} configurations, one axis at a time around the "
          f"{'QUICK toy' if q else 'DEMO'} point; stage 1 only, {args.iters} iterations each "
          f"(scale warm-up {args.scale_warmup}), motion refinement off, LPIPS off; FPS: "
          f"{args.frames} frames of `{MOTION}` after {args.warmup}; PSNR: first "
          f"{args.eval_frames} frames of test and novel_pose", flush=True)
    rows = []
    for name, axis, change in configs:
        c = {**base, **change}
        print(f"  {name}: UV {c['query_res']}, {c['image_size']} px, MLP {c['mlp_depth']}x"
              f"{c['mlp_width']}, {c['feat_channels']} ch, {variant(c)} ...", flush=True)
        t0 = time.perf_counter()
        run = work / name
        tr = train(data, run, c, args)
        ev = evaluate(run, args)
        rows.append({"name": name, "axis": axis, "config": c, "variant": variant(c),
                     **tr, "test_psnr": ev["test"]["psnr"],
                     "novel_pose_psnr": ev["novel_pose"]["psnr"] if "novel_pose" in ev else None,
                     "eval": ev, "run": str(run), "seconds": time.perf_counter() - t0})
        r = rows[-1]
        print(f"    {r['s_per_iter']:.3f} s/iter, test {r['test_psnr']:.2f} dB "
              f"({r['seconds']:.0f} s)", flush=True)
    print("  animation FPS, all configs taking turns frame by frame ...", flush=True)
    anim = animation_fps({r["name"]: Path(r["run"]) for r in rows}, args)
    for r in rows:
        r["fps"] = anim[r["name"]]["fps"]
        r["animation"] = anim[r["name"]]
    lr_step = min(r["lr_first_step_iteration"] for r in rows)
    if lr_step < args.iters:
        print(f"  note: few training frames: the learning rate steps x0.1 at iteration "
              f"{lr_step}, inside the budget")
    fr = fronts(rows)
    print(PARETO.text({"results": rows, "fronts": fr}))
    for k, v in fr.items():
        print(f"Pareto front {k}: {', '.join(v)}")
    elapsed = time.perf_counter() - t_all
    title = (f"{'QUICK toy' if q else 'DEMO'} point and one-axis variations: stage 1, "
             f"{args.iters} iterations each ({env['opencl_device'].split(' (')[0]})")
    png = plot(rows, fr, args.png, title, "QUICK point" if q else "DEMO point")
    cmd = command("pareto.py", argv)
    data_out = {
        "benchmark": "pareto", "command": cmd, "environment": env, "data": source,
        "base_point": {"name": "QUICK" if q else "DEMO", **base},
        "protocol": {
            "training": f"stage 1 only, TrainConfig's defaults on the DEMO schedule "
                        f"(24 epochs) stopped after {args.iters} iterations (the same for "
                        f"every config; the first x0.1 LR step: iteration {lr_step}), "
                        f"batch 1, seed 0, scale warm-up {args.scale_warmup} iterations, "
                        "motion refinement off, LPIPS off",
            "iterations": args.iters, "lr_first_step_iteration": lr_step,
            "scale_warmup_iters": args.scale_warmup,
            "motion_refinement": False, "lpips": False,
            "s_per_iter": "median iteration wall time after 2 warm-up iterations",
            "budget_s": "s_per_iter x iterations (the loop's wall time: wall_s)",
            "s_per_iter_min": "the fastest iteration after warm-up (least disturbed by load)",
            "fps": f"stage 1, decode cached once, model.render (skin + rasterize) per frame "
                   f"of `{MOTION}` at the config's render size, median of {args.frames} "
                   f"frames after {args.warmup}; the configs take turns frame by frame (order "
                   f"rotating) so load bursts hit all alike",
            "psnr": f"evaluate_run, first {args.eval_frames} frames of test and novel_pose, "
                    f"at the config's render size",
            "backend": args.backend},
        "fronts": fr,
        "fronts_note": "fps_vs_test_psnr maximises FPS and test PSNR; "
                       "train_time_vs_test_psnr minimises budget_s and maximises test PSNR",
        "results": rows, "plot": str(png), "seconds": elapsed}
    out = write_json(args.json, data_out)
    print(f"wrote {out} and {png} ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
