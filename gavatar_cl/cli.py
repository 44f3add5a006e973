"""The ``gavatar`` command."""

from __future__ import annotations

import argparse
import sys


def _info(_args) -> int:
    import pyopencl as cl
    import torch

    import gavatar_cl
    from gavatar_cl.cl import get_runtime

    print(f"gavatar_cl {gavatar_cl.__version__}, torch {torch.__version__}, "
          f"backend in force: {gavatar_cl.get_backend()}")
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        platforms = []
    for p in platforms:
        for i, d in enumerate(p.get_devices()):
            print(f"  [{p.name.strip()}:{i}] {d.name.strip()} ({cl.device_type.to_string(d.type)})")
    try:
        rt = get_runtime()
    except RuntimeError as exc:
        print(f"OpenCL: {exc}")
        return 1
    print(f"OpenCL device used: {rt.name} (choose another with PYOPENCL_CTX)")
    return 0


def _phenotype(text: str) -> tuple[tuple[str, float], ...]:
    out = []
    for item in filter(None, text.split(",")):
        key, sep, val = item.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {item!r}")
        try:
            out.append((key.strip(), float(val)))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{key}: not a number: {val!r}") from None
    return tuple(sorted(out))


def _synth(args) -> int:
    from gavatar_cl.data.synth import SynthConfig, SynthError, generate

    try:
        cfg = SynthConfig(size=args.size, n_train=args.train, n_test=args.test,
                          n_novel_pose=args.novel_pose, n_novel_view=args.novel_view,
                          motions=tuple(m for m in args.motions.split(",") if m),
                          seed=args.seed, supersample=args.supersample,
                          phenotype=args.phenotype)
        out = generate(args.out, cfg, progress=not args.quiet)
    except (ValueError, SynthError) as exc:
        print(f"gavatar synth: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"subject written to {out}")
    return 0


def _add_synth(sub) -> None:
    from gavatar_cl.data.motions import NOVEL_MOTIONS

    p = sub.add_parser("synth", help="generate the synthetic default subject (Anny)",
                       description="Render a synthetic monocular video of a clothed-looking "
                       "Anny with ground truth: train/test (turning in an A-pose), "
                       "novel_pose and novel_view splits. Re-running resumes.")
    p.add_argument("--out", required=True, help="subject folder to write (or resume)")
    p.add_argument("--size", type=int, default=512, help="image width and height")
    p.add_argument("--train", type=int, default=100, help="training frames")
    p.add_argument("--test", type=int, default=30, help="test frames (later in the sequence)")
    p.add_argument("--novel-pose", type=int, default=60, help="novel-pose frames")
    p.add_argument("--novel-view", type=int, default=24, help="novel-view frames")
    p.add_argument("--motions", default=",".join(NOVEL_MOTIONS),
                   help=f"novel-pose motions, comma-separated (default: "
                   f"{','.join(NOVEL_MOTIONS)})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--supersample", type=int, default=3,
                   help="anti-aliasing samples per pixel along each axis")
    p.add_argument("--phenotype", type=_phenotype, default=(),
                   help="Anny phenotype, e.g. gender=0.2,height=0.7 (values in [0, 1])")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _train(args) -> int:
    from gavatar_cl.avatar.model import AvatarConfig
    from gavatar_cl.data.dataset import DatasetError
    from gavatar_cl.train.stage1 import TrainConfig, TrainingError, train_stage1

    if args.stage != "1":
        print("gavatar train: only stage 1 is implemented (stage 2, the pose encoder, is "
              "not built yet)", file=sys.stderr)
        return 2
    tc = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, backend=args.backend,
                     image_size=args.image_size, ckpt_every=args.ckpt_every, seed=args.seed,
                     scale_warmup_iters=args.scale_warmup)
    mc = AvatarConfig(query_res=args.query_res, feat_channels=args.feat_channels,
                      feat_res=args.feat_res, mlp_width=args.mlp_width,
                      mlp_depth=args.mlp_depth, mlp_skip=args.mlp_skip,
                      motion_refinement=not args.no_motion_refinement)
    try:
        r = train_stage1(args.data, args.out, tc, mc, resume=args.resume,
                         progress=not args.quiet)
    except (TrainingError, DatasetError) as exc:
        print(f"gavatar train: {exc}", file=sys.stderr)
        return 1
    t = r["time_per_iteration"]
    print(f"stage 1: {r['iterations']} iterations, {r['num_gaussians']} Gaussians, last loss "
          f"{r['loss']:.5f}, train PSNR {r['psnr']:.2f} dB, {r['seconds']:.0f} s; per "
          f"iteration: " + ", ".join(f"{k} {v * 1000:.1f} ms" for k, v in t.items()))
    if args.eval:
        from gavatar_cl.eval.metrics import main_eval

        main_eval(args.out, ["test", "novel_pose", "novel_view"])
    return 0


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train the avatar (stage 1)",
                       description="Train GaussianAvatar's stage 1 (feature tensor, decoder, "
                       "motion refinement) on a subject folder. Stage 2 is not built yet.")
    p.add_argument("--data", help="subject folder (not needed with --resume)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--stage", default="1", choices=["1", "2", "all"])
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--batch-size", type=int, default=1, choices=[1, 2])
    p.add_argument("--backend", default="opencl", choices=["opencl", "torch"])
    p.add_argument("--image-size", type=int, default=None,
                   help="square render size (default: the data's)")
    p.add_argument("--query-res", type=int, default=128, help="UV query resolution")
    p.add_argument("--feat-channels", type=int, default=64)
    p.add_argument("--feat-res", type=int, default=128)
    p.add_argument("--mlp-width", type=int, default=128)
    p.add_argument("--mlp-depth", type=int, default=8)
    p.add_argument("--mlp-skip", type=int, default=5)
    p.add_argument("--scale-warmup", type=int, default=None,
                   help="iterations with the scale fixed (default: the paper's, scaled)")
    p.add_argument("--no-motion-refinement", action="store_true",
                   help="keep the data's poses fixed")
    p.add_argument("--ckpt-every", type=int, default=200, help="checkpoint every N iterations")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue RUN's checkpoint")
    p.add_argument("--eval", action="store_true",
                   help="evaluate on test, novel_pose and novel_view afterwards")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _eval(args) -> int:
    from gavatar_cl.eval.metrics import main_eval
    from gavatar_cl.train.stage1 import TrainingError

    try:
        main_eval(args.run, args.splits.split(","), backend=args.backend)
    except TrainingError as exc:
        print(f"gavatar eval: {exc}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gavatar", description="GaussianAvatar on OpenCL")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="list OpenCL devices and the one gavatar_cl uses")
    _add_synth(sub)
    _add_train(sub)
    pe = sub.add_parser("eval", help="evaluate a trained run (PSNR, SSIM, image grids)")
    pe.add_argument("run")
    pe.add_argument("--splits", default="test,novel_pose,novel_view")
    pe.add_argument("--backend", default=None, choices=["opencl", "torch"])
    args = parser.parse_args(argv)
    if args.command == "train" and not args.resume and not args.data:
        parser.error("train: --data is required (unless --resume)")
    return {"info": _info, "synth": _synth, "train": _train, "eval": _eval}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
