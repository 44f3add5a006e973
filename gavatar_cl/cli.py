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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gavatar", description="GaussianAvatar on OpenCL")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="list OpenCL devices and the one gavatar_cl uses")
    _add_synth(sub)
    args = parser.parse_args(argv)
    return {"info": _info, "synth": _synth}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
