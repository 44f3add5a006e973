"""Stage-2 variants from one finished stage 1: what the pose encoder gains on novel poses.

    python bench/stage2_sweep.py --base /tmp/abl_demo/runs/true_poses --work /tmp/st2 \\
        --variant demo --variant lr1e-3:lr_network=1e-3,lr_encoder=1e-3,epochs=24

Each variant copies the base run's stage 1 (config, checkpoint, history) into
``WORK/NAME`` -- the base run is never written -- trains stage 2 there with the base run's
stage-2 options overridden by the variant's ``KEY=VALUE`` list (Stage2Config's fields), and
scores it as bench/ablation.py scores a row: the novel-pose split rendered with the true
poses, PSNR over the whole frame and over the subject's box (and the test split, its
estimated poses refined with ``--refine-iters`` unless the run trained on the true poses).
``--stage1`` scores the base run's stage 1 the same way (the reference). Reruns read back a
finished variant. JSON: ``--json`` (default bench/results/stage2_sweep.json).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import time
from pathlib import Path

from common import BenchParser, command, environment, print_environment, write_json

from gavatar_cl.app.evaluate import evaluate_run
from gavatar_cl.data import io
from gavatar_cl.runs import history_path, load_run, read_config
from gavatar_cl.train.stage2 import Stage2Config, train_stage2

STAGE1_FILES = ("config.json", "stage1.pt", "history_stage1.json")


def parse_variant(spec: str) -> tuple[str, dict]:
    """``NAME[:KEY=VALUE,...]`` -> (name, Stage2Config overrides, values parsed as the
    field's type)."""
    name, _, rest = spec.partition(":")
    fields = {f.name: f for f in dataclasses.fields(Stage2Config)}
    over = {}
    for item in filter(None, rest.split(",")):
        k, sep, v = item.partition("=")
        if not sep or k not in fields:
            raise SystemExit(f"--variant {spec!r}: {item!r} is not KEY=VALUE with KEY one of "
                             f"{', '.join(fields)}")
        default = getattr(Stage2Config, k)
        if v == "None":
            over[k] = None
        elif isinstance(default, bool):
            over[k] = v.lower() in ("1", "true", "yes")
        elif isinstance(default, int):
            over[k] = int(v)
        else:
            over[k] = float(v)
    return name, over


def stage_seconds(run: Path, stage: int) -> float:
    return float(sum(h["time"]["total"] for h in io.read_json(history_path(run, stage))
                     ["iterations"]))


def score(run: Path, stage: int, refine_iters: int) -> dict:
    """novel_pose (true poses) and test scores of ``run`` at ``stage``, as bench/ablation.py
    makes them (cached in the run folder)."""
    cache = run / f"sweep_score_stage{stage}.json"
    if cache.is_file():
        got = io.read_json(cache)
        if got.get("refine") == refine_iters:
            return got["scores"]
    loaded = load_run(run, stage=stage)
    out = {}
    for split in ("novel_pose", "test"):
        t0 = time.perf_counter()
        r = evaluate_run(run, split, stage=stage, loaded=loaded,
                         refine_test_poses=refine_iters if split == "test" and
                         loaded[1]["train"].get("pose_file") is None else None)
        out[split] = {"psnr": r["psnr"], "box_psnr": r["box"]["psnr"], "ssim": r["ssim"],
                      "box_ssim": r["box"]["ssim"], "frames": r["frames"],
                      "poses": r["poses"], "psnr_per_frame": r["psnr_per_frame"],
                      "eval_seconds": round(time.perf_counter() - t0, 1)}
    io.write_json(cache, {"refine": refine_iters, "scores": out})
    return out


def run_variant(base: Path, dest: Path, over: dict, quiet: bool) -> dict:
    """Copy ``base``'s stage 1 into ``dest`` and train stage 2 there with ``over``."""
    cfg = read_config(base)
    c2 = dataclasses.replace(Stage2Config(**cfg.get("stage2", {})), **over)
    if (dest / "stage2.pt").is_file() and history_path(dest, 2).is_file():
        have = read_config(dest).get("stage2")
        if have == dataclasses.asdict(c2) and \
                len(io.read_json(history_path(dest, 2))["iterations"]) > 0:
            try:
                train_stage2(dest, c2, resume=True, progress=not quiet)  # finish if cut
                return dataclasses.asdict(c2)
            except Exception:  # noqa: BLE001  (a broken copy: train it again)
                pass
        shutil.rmtree(dest)
    dest.mkdir(parents=True, exist_ok=True)
    for f in STAGE1_FILES:
        shutil.copy2(base / f, dest / f)
    train_stage2(dest, c2, progress=not quiet)
    return dataclasses.asdict(c2)


def main(argv: list[str] | None = None) -> int:
    p = BenchParser(__doc__, "stage2_sweep", "(no quick mode: give small epochs instead)")
    p.add_argument("--base", type=Path, required=True, help="a run with a finished stage 1")
    p.add_argument("--work", type=Path, required=True, help="where the variants' runs go")
    p.add_argument("--variant", action="append", default=[], metavar="NAME[:K=V,...]")
    p.add_argument("--stage1", action="store_true", help="score the base's stage 1 too")
    p.add_argument("--refine-iters", type=int, default=30)
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    env = environment()
    print_environment(env)
    out = io.read_json(args.json) if Path(args.json).is_file() else {}
    d = {"command": command("stage2_sweep.py", argv), "environment": env,
         "base": str(args.base), "variants": out.get("variants", {}),
         **({"stage1": out["stage1"]} if "stage1" in out else {})}
    if args.stage1:
        s1dir = args.work / "stage1"
        if not (s1dir / "stage1.pt").is_file():
            s1dir.mkdir(parents=True, exist_ok=True)
            for f in STAGE1_FILES:
                shutil.copy2(args.base / f, s1dir / f)
        d["stage1"] = {"run": str(s1dir), "seconds": stage_seconds(s1dir, 1),
                       "scores": score(s1dir, 1, args.refine_iters)}
        write_json(args.json, d)
        n = d["stage1"]["scores"]["novel_pose"]
        print(f"[sweep] stage 1: novel_pose {n['psnr']:.2f} / {n['box_psnr']:.2f}", flush=True)
    for spec in args.variant:
        name, over = parse_variant(spec)
        dest = args.work / name
        load0 = os.getloadavg()[0]
        c2 = run_variant(args.base, dest, over, args.quiet)
        s = score(dest, 2, args.refine_iters)
        d["variants"][name] = {"run": str(dest), "overrides": over, "stage2": c2,
                               "stage2_seconds": stage_seconds(dest, 2),
                               "load_start": load0, "load_end": os.getloadavg()[0],
                               "scores": s}
        write_json(args.json, d)
        n, t = s["novel_pose"], s["test"]
        print(f"[sweep] {name}: {d['variants'][name]['stage2_seconds']:.0f} s; novel_pose "
              f"{n['psnr']:.2f} / {n['box_psnr']:.2f}; test {t['psnr']:.2f} / "
              f"{t['box_psnr']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
