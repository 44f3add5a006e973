"""The network's precision against test PSNR: the demo's schedule, both stages, at each
``--precisions`` value of ``network_precision`` and each ``--seeds`` seed.

    python bench/precision.py --data gavatar_demo/subject --workdir /tmp/prec --seeds 0,1
    python bench/precision.py --quick         # the QUICK schedule on a toy subject (tests)

Each (precision, seed) is the run WORKDIR/{precision}_s{seed}: trained with the demo's
options (gavatar_cl/app/demo.py: DEMO, or QUICK with ``--quick``) but that precision and
that seed, then evaluated after each stage on every split. A finished run is read back
(its config must name the same options), an unfinished one continued, so a long sweep
survives a stop. Written: per run the PSNR and SSIM of each split after each stage, the
training seconds and the median iteration; per seed and precision the difference to the
first precision's run. Seed to seed, one configuration's scores move by more than the
difference being measured: compare within a seed, and look at the spread across seeds.
"""

from __future__ import annotations

import dataclasses
import statistics
import sys
from pathlib import Path

from avatars import CACHE
from common import BenchParser, command, environment, print_environment, write_json

from gavatar_cl.app.demo import DEMO, MODEL_KEYS, QUICK, QUICK_SUBJECT, _configs
from gavatar_cl.app.evaluate import main_eval
from gavatar_cl.app.train import stage_finished, train_stages
from gavatar_cl.avatar.fused import PRECISIONS, resolve_precision
from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.data import io
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.runs import history_path, read_config


def _stage_record(run: Path, stage: int) -> dict:
    hist = io.read_json(history_path(run, stage))["iterations"]
    total = [h["time"]["total"] for h in hist]
    metrics = io.read_json(run / "eval" / f"stage{stage}" / "metrics.json")
    return {"train_s": float(sum(total)),
            "iteration_ms": 1000 * float(statistics.median(total[2:] or total)),
            "splits": {k: {"psnr": v["psnr"], "ssim": v["ssim"]} for k, v in metrics.items()
                       if isinstance(v, dict) and "psnr" in v}}


def run_one(run: Path, data: Path, sched: dict, precision: str, seed: int) -> dict:
    """Train (or continue, or read back) one run and evaluate it after each stage."""
    tc, mc, c2 = _configs(sched, "opencl", None)
    tc, c2 = dataclasses.replace(tc, seed=seed), dataclasses.replace(c2, seed=seed)
    mc = dataclasses.replace(mc, network_precision=precision)
    resolved = resolve_precision(precision)
    if (run / "config.json").is_file():  # the schedule's options; "auto" as it means here
        cfg = read_config(run)
        stored = {**dataclasses.asdict(AvatarConfig()), **cfg["model"]}
        have = {**{k: stored[k] for k in MODEL_KEYS}, "seed": cfg["train"]["seed"],
                "epochs": cfg["train"]["epochs"],
                "network_precision": resolve_precision(stored["network_precision"])}
        want = {**{k: sched[k] for k in MODEL_KEYS}, "seed": seed, "epochs": sched["epochs"],
                "network_precision": resolved}
        if have != want:
            raise SystemExit(f"{run}: holds a run of other options ({have}); move it away")
    done = stage_finished(run, 1) and stage_finished(run, 2)
    train_stages(run, data, [1, 2], tc, mc, c2, resume=(run / "config.json").is_file())
    for s in (1, 2):
        if not done or not (run / "eval" / f"stage{s}" / "metrics.json").is_file():
            main_eval(str(run), None, backend="opencl", stage=s, quiet=True)
    return {"precision": precision, "math": resolved, "seed": seed,
            "run": str(run), "read_back": done,
            **{f"stage{s}": _stage_record(run, s) for s in (1, 2)}}


def main(argv=None) -> int:
    p = BenchParser(__doc__, "precision", "the QUICK schedule on a toy subject, one seed")
    p.add_argument("--data", type=Path, default=None,
                   help="the subject (default: the demo's generated subject, made in "
                   "WORKDIR/subject)")
    p.add_argument("--workdir", type=Path, default=None,
                   help="where the runs live (default: bench/results/cache/precision)")
    p.add_argument("--precisions", default="float32,bfloat16",
                   help=f"comma-separated, of {', '.join(PRECISIONS)}; the first is the "
                   "baseline")
    p.add_argument("--seeds", default="0", help="comma-separated training seeds")
    args = p.parse_args(argv)
    precisions = args.precisions.split(",")
    for name in precisions:
        resolve_precision(name)  # a clear error for a wrong name, before any training
    seeds = [int(s) for s in args.seeds.split(",")]
    env = environment()
    print_environment(env)
    sched = QUICK if args.quick else DEMO
    work = args.workdir or CACHE / ("precision_quick" if args.quick else "precision")
    data = args.data
    if data is None:
        data = work / "subject"
        generate(data, SynthConfig(**QUICK_SUBJECT) if args.quick else SynthConfig())
    rows = []
    for seed in seeds:
        for prec in precisions:
            print(f"[precision] {prec}, seed {seed}: {work / f'{prec}_s{seed}'}", flush=True)
            rows.append(run_one(work / f"{prec}_s{seed}", data, sched, prec, seed))
    base = {r["seed"]: r for r in rows if r["precision"] == precisions[0]}
    for r in rows:
        b = base[r["seed"]]
        r["vs_first"] = {f"stage{s}": {k: v["psnr"] - b[f"stage{s}"]["splits"][k]["psnr"]
                                       for k, v in r[f"stage{s}"]["splits"].items()}
                         for s in (1, 2)}
        r["iteration_ratio"] = {f"stage{s}": r[f"stage{s}"]["iteration_ms"]
                                / b[f"stage{s}"]["iteration_ms"] for s in (1, 2)}
    for r in rows:
        t = r["stage1"]["splits"].get("test", {}).get("psnr")
        t2 = r["stage2"]["splits"].get("test", {}).get("psnr")
        print(f"  {r['precision']:>9s} ({r['math']}) seed {r['seed']}: test PSNR stage 1 "
              f"{t:.2f} dB ({r['vs_first']['stage1'].get('test', 0):+.2f}), stage 2 {t2:.2f} "
              f"({r['vs_first']['stage2'].get('test', 0):+.2f}); iteration "
              f"{r['stage1']['iteration_ms']:.1f} / {r['stage2']['iteration_ms']:.1f} ms")
    out = write_json(args.json, {
        "benchmark": "precision", "command": command("precision.py", argv),
        "environment": env, "schedule": sched, "data": str(data), "precisions": precisions,
        "seeds": seeds, "runs": rows})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
