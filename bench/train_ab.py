"""Training iterations of two or more checkouts (or settings) side by side, interleaved.

    python bench/train_ab.py --variant base=/path/to/other/checkout --variant after=.
    python bench/train_ab.py --variant spin=.,OMP_WAIT_POLICY=ACTIVE --variant after=.
    python bench/train_ab.py --variant torch_ssim=.,ssim=torch --variant after=.
    python bench/train_ab.py --quick     # the toy model, one round (run by the tests)

Each variant is ``NAME=CHECKOUT[,KEY=VALUE...]``: the checkout's ``gavatar_cl`` is imported
(``PYTHONPATH``) in a fresh process; an upper-case KEY is an environment variable of that
process; ``ssim=torch`` puts training's photometric terms (D-SSIM, L1, the PSNR's error) on
the torch backend (the loss phase as it was before the fused kernels); ``model.OPTION=VALUE``
sets a model option (an AvatarConfig field, e.g. ``model.conv_kernel=3``). Every process
trains a fresh run of its checkout's own DEMO model (gavatar_cl/app/demo.py, so each side is
the demo it ships; the options used are stored per variant) on bench/train_time.py's
generated 256 px subject: one epoch of stage 1, then stage 2 for ``--iters`` iterations.
Rounds alternate the variants, so the machine's slow spells hit all alike; per phase, the
median over every round's iterations after ``--warmup``, from the training loop's own record
(``history_stage{1,2}.json``), and each variant's ratio to the first. The load average is
printed and stored with each round.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import common
from avatars import small_subject
from common import BenchParser, command, environment, median, print_environment, write_json

PHASES = ("network", "skinning", "rasterize", "loss", "backward", "optimizer", "total")

#: What each process runs (only the API both sides of a comparison have).
WORKER = r"""
import json, sys
spec = json.loads(sys.argv[1])
import gavatar_cl  # first: the checkout's own import-time settings apply
import dataclasses
from gavatar_cl.app import demo
from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.train import stage1
from gavatar_cl.train.stage2 import Stage2Config, train_stage2
if spec["ssim"] == "torch":
    from gavatar_cl.train import losses
    _torch = losses.stages("torch")
    losses.stages = lambda backend=None: _torch  # image_terms uses it for the loss only
import torch
out = spec["out"]
fields = {f.name for f in dataclasses.fields(AvatarConfig)}
sched = demo.QUICK if spec["quick"] else demo.DEMO
model = {k: v for k, v in sched.items() if k in fields}
bad = set(spec["model"]) - fields
if bad:
    raise SystemExit(f"model options {sorted(bad)}: not AvatarConfig fields of this checkout")
model.update(spec["model"])
stage1.train_stage1(spec["data"], out, stage1.TrainConfig(epochs=1, image_size=spec["size"],
                    ckpt_every=0), AvatarConfig(**model), progress=False)
train_stage2(out, Stage2Config(epochs=1, ckpt_every=0), progress=False,
             stop_after=spec["iters2"])
hist = {s: json.load(open(f"{out}/history_stage{s}.json"))["iterations"] for s in (1, 2)}
print(json.dumps({"threads": torch.get_num_threads(), "model": model,
                  "omp_wait_policy": __import__("os").environ.get("OMP_WAIT_POLICY"),
                  "history": {s: [h["time"] for h in v] for s, v in hist.items()}}))
"""


def parse_variant(text: str) -> dict:
    name, _, rest = text.partition("=")
    path, *opts = rest.split(",")
    if not name or not path:
        raise SystemExit(f"--variant {text!r}: expected NAME=CHECKOUT[,KEY=VALUE...]")
    root = Path(path).resolve()
    if not (root / "gavatar_cl" / "__init__.py").is_file():
        raise SystemExit(f"--variant {text!r}: {root} holds no gavatar_cl package")
    env, ssim, model = {}, "backend", {}
    for o in opts:
        k, sep, v = o.partition("=")
        if not sep:
            raise SystemExit(f"--variant {text!r}: option {o!r} is not KEY=VALUE")
        if k == "ssim":
            ssim = v
        elif k.startswith("model."):
            try:
                model[k[6:]] = json.loads(v)
            except json.JSONDecodeError:
                raise SystemExit(f"--variant {text!r}: {k}={v!r} is not a JSON value") from None
        elif k.isupper():
            env[k] = v
        else:
            raise SystemExit(f"--variant {text!r}: unknown option {k!r}")
    return {"name": name, "checkout": str(root), "env": env, "ssim": ssim, "model": model}


def run_once(v: dict, spec: dict) -> dict:
    env = dict(os.environ)
    if not common.OMP_WAIT_POLICY_GIVEN:  # set by common.py: each checkout decides its own
        env.pop("OMP_WAIT_POLICY", None)
    env.update(v["env"], PYTHONPATH=v["checkout"])
    with tempfile.TemporaryDirectory(prefix="train_ab_") as tmp:
        s = {**spec, "out": str(Path(tmp) / "run"), "ssim": v["ssim"], "model": v["model"]}
        p = subprocess.run([sys.executable, "-c", WORKER, json.dumps(s)], env=env,
                           cwd=v["checkout"], capture_output=True, text=True, timeout=1800)
    if p.returncode != 0:
        raise RuntimeError(f"variant {v['name']} failed ({p.returncode}): {p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = BenchParser(__doc__, "train_ab", "the toy model, one round")
    p.add_argument("--variant", action="append", default=None,
                   help="NAME=CHECKOUT[,KEY=VALUE...] (repeat; the first is the baseline)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--iters", type=int, default=12, help="stage-2 iterations per process")
    p.add_argument("--warmup", type=int, default=2, help="iterations left out per stage")
    args = p.parse_args(argv)
    variants = [parse_variant(t) for t in (args.variant or ["this=."])]
    if len({v["name"] for v in variants}) != len(variants):
        raise SystemExit("--variant: the names must differ")
    if args.quick:
        args.rounds, args.iters = 1, 3
        args.warmup = 1
    env = environment()
    print_environment(env)
    size, n_train, n_test = (64, 4, 2) if args.quick else (256, 20, 6)
    spec = {"data": str(small_subject(size, n_train, n_test)), "size": size,
            "quick": bool(args.quick), "iters2": args.warmup + args.iters}
    samples = {v["name"]: {1: [], 2: []} for v in variants}
    info, loads = {}, []
    for r in range(args.rounds):
        for v in variants:
            la = os.getloadavg()
            print(f"  round {r + 1}/{args.rounds}: {v['name']} (load {la[0]:.2f}) ...",
                  flush=True)
            res = run_once(v, spec)
            loads.append({"round": r + 1, "variant": v["name"], "loadavg": la})
            info[v["name"]] = {"threads": res["threads"], "model": res["model"],
                               "omp_wait_policy": res["omp_wait_policy"]}
            for s in (1, 2):
                samples[v["name"]][s].extend(res["history"][str(s)][args.warmup:])
    rows = []
    for v in variants:
        row = {"name": v["name"], "checkout": v["checkout"], "env": v["env"],
               "ssim": v["ssim"], **info[v["name"]]}
        for s in (1, 2):
            h = samples[v["name"]][s]
            row[f"stage{s}_ms"] = {k: 1e3 * median(x.get(k, 0.0) for x in h) for k in PHASES}
            row[f"stage{s}_samples"] = len(h)
            # the fastest iteration: least touched by other processes on a loaded machine
            row[f"stage{s}_min_total_ms"] = 1e3 * min(x["total"] for x in h)
        rows.append(row)
    base = rows[0]
    for s in (1, 2):
        print(f"stage {s} (ms per iteration, medians; ratio: total / {base['name']}'s)")
        print(f"  {'variant':14s} " + " ".join(f"{k:>9s}" for k in PHASES)
              + "    ratio  min total")
        for row in rows:
            ms = row[f"stage{s}_ms"]
            row[f"stage{s}_ratio"] = ms["total"] / base[f"stage{s}_ms"]["total"]
            print(f"  {row['name']:14s} " + " ".join(f"{ms[k]:9.1f}" for k in PHASES)
                  + f"  {row[f'stage{s}_ratio']:6.2f}x {row[f'stage{s}_min_total_ms']:10.1f}")
    print("load average (1 min) at each process's start: "
          + ", ".join(f"{x['loadavg'][0]:.2f}" for x in loads))
    out = write_json(args.json, {
        "benchmark": "train_ab", "command": command("train_ab.py", argv),
        "environment": env, "subject": spec["data"], "image_size": size,
        "rounds": args.rounds, "warmup": args.warmup, "stage2_iterations": args.iters,
        "variants": rows, "loadavg": loads})
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
