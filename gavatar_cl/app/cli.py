"""The ``gavatar`` command: its subcommands' options, and each one's run on top of the jobs
(:mod:`~.train`, :mod:`~.evaluate`, :mod:`~.animate`, :mod:`~.export`, :mod:`~.demo`).

Exit status: 0 done; 1 the run or data cannot be loaded, or writing failed; 2 bad input
(a bad option, an unknown motion, a bad pose file, a frame outside the motion).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import pyopencl as cl
import torch

import gavatar_cl
from gavatar_cl.app import view
from gavatar_cl.app.animate import animate_run
from gavatar_cl.app.demo import run_demo
from gavatar_cl.app.evaluate import main_eval
from gavatar_cl.app.export import export_run
from gavatar_cl.app.train import budget_configs, train_stages
from gavatar_cl.app.train_many import ManyError, summary_table, train_many
from gavatar_cl.avatar.fused import PRECISIONS
from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.body.smpl import SMPLFileError
from gavatar_cl.body.spec import BODIES, GENDERS, BodySpec, BodySpecError
from gavatar_cl.cl import get_runtime, icd
from gavatar_cl.data import io
from gavatar_cl.data.dataset import TRUE_POSE_FILE, DatasetError
from gavatar_cl.data.importers import (
    SubjectImportError,
    import_instant_avatar,
    import_people_snapshot,
    import_video,
)
from gavatar_cl.data.masks import MASK_MODES, parse_background
from gavatar_cl.data.motions import MOTION_NAMES, NOVEL_MOTIONS, MotionError
from gavatar_cl.data.synth import TRAIN_MOTIONS, SynthConfig, SynthError, generate
from gavatar_cl.export.ply import PlyError
from gavatar_cl.runs import RunError
from gavatar_cl.train import distributed
from gavatar_cl.train.motion import DEFAULT_REFINE_ITERS
from gavatar_cl.train.stage1 import TrainConfig
from gavatar_cl.train.stage2 import Stage2Config


def _info(_args) -> int:
    print(f"gavatar_cl {gavatar_cl.__version__}, torch {torch.__version__}, "
          f"backend in force: {gavatar_cl.get_backend()}")
    print(icd.LAST.describe())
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
    try:
        hard = {k: getattr(args, k) for k in ("pose_error", "garment", "backdrop",
                                               "mask_error", "fine_texture", "train_motion")
                if getattr(args, k) is not None}  # flags given override the preset
        cfg = SynthConfig.preset(args.preset, size=args.size, n_train=args.train,
                                 n_test=args.test, n_novel_pose=args.novel_pose,
                                 n_novel_view=args.novel_view,
                                 motions=tuple(m for m in args.motions.split(",") if m),
                                 seed=args.seed, supersample=args.supersample,
                                 phenotype=args.phenotype, **hard)
        out = generate(args.out, cfg, progress=not args.quiet)
    except (ValueError, SynthError) as exc:
        print(f"gavatar synth: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"subject written to {out}")
    return 0


def _add_synth(sub) -> None:
    p = sub.add_parser("synth", help="generate the synthetic default subject (Anny)",
                       description="Render a synthetic monocular video of a clothed-looking "
                       "Anny with ground truth: train/test (turning in an A-pose, or exercising "
                       "while turning with --train-motion exercise), "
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
    g = p.add_argument_group("the hard subject (what real footage has; see the README)")
    g.add_argument("--preset", choices=("none", "hard"), default="none",
                   help="hard: all of the options below on (pose error 4 degrees, a skirt, "
                   "the procedural backdrop, mask error 3 px at 512 px scaled with --size, "
                   "fine texture, the exercise training motion); the options given override "
                   "it")
    g.add_argument("--pose-error", type=float, default=None, metavar="DEG",
                   help="store estimated poses for train/test: RMS rotation error per joint "
                   "in degrees (smooth over time plus jitter), with translation and body-shape "
                   "errors; the truth goes to body_parms_true.npz (default 0: the truth)")
    g.add_argument("--garment", choices=("none", "skirt"), default=None,
                   help="loose clothing: a skirt (its own mesh, deformed by the pose), a "
                   "ponytail and wrinkles at elbows and knees (default none)")
    g.add_argument("--backdrop", default=None, metavar="none|procedural|PATH.png",
                   help="render over a backdrop instead of white: a procedural room or a PNG "
                   "image (default none)")
    g.add_argument("--mask-error", type=float, default=None, metavar="PX",
                   help="store a segmenter's masks: boundary errors up to PX pixels "
                   "(dilation, erosion) and holes; the true coverage goes to masks_true/ "
                   "(default 0)")
    g.add_argument("--fine-texture", action=argparse.BooleanOptionalAction, default=None,
                   help="texture detail a few texels wide (pinstripes, small checks, "
                   "printed marks)")
    g.add_argument("--train-motion", choices=TRAIN_MOTIONS, default=None,
                   help="the train/test sequence: turn (an A-pose turn, knees and elbows "
                   "barely bent) or exercise (the turn while striding, squatting, raising "
                   "arms and legs: the pose-dependent clothing shows; default turn)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _model_config(args) -> AvatarConfig:
    mr = {"auto": None, "on": True, "off": False}[args.motion_refinement]
    if args.no_motion_refinement:
        mr = False
    return AvatarConfig(query_res=args.query_res, feat_channels=args.feat_channels,
                        feat_res=args.feat_res, mlp_width=args.mlp_width,
                        mlp_depth=args.mlp_depth, mlp_skip=args.mlp_skip,
                        motion_refinement=mr, anisotropic=args.anisotropic,
                        learn_opacity=args.learn_opacity, encoder_width=args.encoder_width,
                        scale_min_texels=args.scale_min, motion_knots=args.motion_knots,
                        network_precision=args.network_precision)


def _print_summary(r: dict) -> None:
    for note in r.get("notes", ()):
        print(note)
    t = r["time_per_iteration"]
    print(f"stage {r['stage']}: {r['iterations']} iterations, {r['num_gaussians']} Gaussians, "
          f"last loss {r['loss']:.5f}, train PSNR {r['psnr']:.2f} dB, {r['seconds']:.0f} s; "
          f"per iteration: " + ", ".join(f"{k} {v * 1000:.1f} ms" for k, v in t.items()))


def _stage_configs(args):
    """(TrainConfig, Stage2Config) of ``gavatar train``'s options."""
    pose_file = TRUE_POSE_FILE if args.poses == "true" else args.pose_file
    tc = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, backend=args.backend,
                     image_size=args.image_size, ckpt_every=args.ckpt_every, seed=args.seed,
                     scale_warmup_iters=args.scale_warmup, lpips_weights=args.lpips_weights,
                     mask=args.mask, background=args.bg, pose_file=pose_file,
                     w_offset=args.w_offset, w_pose_prior=args.pose_prior,
                     refine_start=args.refine_start, refine_depth=args.refine_depth,
                     refine_mean_zero=args.refine_mean_zero,
                     refine_mean_zero_rotations=args.refine_mean_zero_rotations,
                     refine_lr_decay=args.refine_lr_decay, refine_steps=args.refine_steps,
                     refit_epoch=args.refit_epoch, refit_iters=args.refit_iters)
    c2 = Stage2Config(epochs=args.stage2_epochs, ckpt_every=args.ckpt_every, seed=args.seed,
                      lpips_weights=args.lpips_weights, w_pose_feature=args.w_pose_feature)
    return tc, c2


def _train(args) -> int:
    if args.poses == "true" and args.pose_file is not None:
        print("gavatar train: --poses true reads the subject's true poses "
              f"({TRUE_POSE_FILE}); leave out --pose-file", file=sys.stderr)
        return 2
    if args.stage == "2" and args.data:
        print("gavatar train: --stage 2 continues a run's stage 1 (its data is in "
              "RUN/config.json); leave out --data", file=sys.stderr)
        return 2
    tc, c2 = _stage_configs(args)
    stages = {"1": [1], "2": [2], "all": [1, 2]}[args.stage]
    try:
        # under torchrun (WORLD_SIZE > 1): join the job, this rank's OpenCL device
        dist = distributed.init_from_env(args.dist_timeout)
    except ValueError as exc:
        print(f"gavatar train: {exc}", file=sys.stderr)
        return 2
    except RunError as exc:
        print(f"gavatar train: {exc}", file=sys.stderr, flush=True)
        return 1
    try:
        if args.time_budget is not None:
            if args.resume or args.stage == "2":
                print("gavatar train: --time-budget plans a new run; leave out --resume "
                      "and --stage 2", file=sys.stderr)
                return 2
            tc, mc, c2, plan = budget_configs(args.data, args.time_budget, tc,
                                              _model_config(args), c2)
            for why in plan.reasons:
                print(f"budget: {why}")
            print(f"budget: --image-size {plan.image_size} --query-res {plan.query_res} "
                  f"--epochs {plan.epochs} --stage2-epochs {plan.stage2_epochs}")
            io.write_json(Path(args.out) / "budget.json", plan.to_json())
            if args.plan_only:
                return 0
        else:
            mc = _model_config(args)
        body = None
        if args.body is not None or args.smpl is not None or args.uv is not None:
            body = BodySpec(args.body, args.smpl, args.gender, args.uv)  # None: the data's
        for r in train_stages(args.out, args.data, stages, tc, mc, c2,
                              resume=args.resume, progress=not args.quiet, body=body):
            if dist.is_main:
                _print_summary(r)
        if args.eval and dist.is_main:
            main_eval(args.out, lpips_weights=args.lpips_weights)
    except (RunError, DatasetError, BodySpecError, SMPLFileError, FileNotFoundError) as exc:
        print(f"gavatar train: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        distributed.shutdown()
    return 0


def _add_model_args(p) -> None:
    d = AvatarConfig()  # the defaults live there, once
    g = p.add_argument_group("model")
    g.add_argument("--query-res", type=int, default=d.query_res, help="UV query resolution")
    g.add_argument("--feat-channels", type=int, default=d.feat_channels)
    g.add_argument("--feat-res", type=int, default=d.feat_res,
                   help="feature tensor and position map side")
    g.add_argument("--mlp-width", type=int, default=d.mlp_width)
    g.add_argument("--mlp-depth", type=int, default=d.mlp_depth)
    g.add_argument("--mlp-skip", type=int, default=d.mlp_skip)
    g.add_argument("--encoder-width", type=int, default=d.encoder_width,
                   help="stage 2's UNet channels at full resolution")
    g.add_argument("--anisotropic", action="store_true",
                   help="three scales and a rotation per Gaussian (paper: isotropic)")
    g.add_argument("--learn-opacity", action="store_true", help="paper: opacity 1")
    g.add_argument("--scale-min", type=float, default=d.scale_min_texels,
                   help="smallest scale in texel spacings (0: the paper's; see README)")
    g.add_argument("--motion-refinement", default="auto", choices=["auto", "on", "off"],
                   help="refine per-frame poses in stage 1 (auto: on unless the data's "
                   "poses are ground truth)")
    g.add_argument("--no-motion-refinement", action="store_true",
                   help="same as --motion-refinement off")
    g.add_argument("--motion-knots", type=int, default=d.motion_knots, metavar="N",
                   help="motion refinement also fits a correction shared by neighbouring "
                   "frames, piecewise linear with a knot every N training frames (an "
                   "estimator's error drifts slowly; default 0: per-frame only, the paper's)")
    g.add_argument("--network-precision", choices=PRECISIONS, default=d.network_precision,
                   help="the decoder's and pose encoder's products: bfloat16 math (float32 "
                   "tensors, bf16-rounded product inputs, float32 sums; faster on CPUs "
                   "with AMX), float32, or auto (bfloat16 where the CPU has AMX-BF16; "
                   "default)")


def _add_schedule_args(p, epochs: int, epochs2: int) -> None:
    g = p.add_argument_group("schedule")
    g.add_argument("--epochs", type=int, default=epochs, help="stage-1 epochs")
    g.add_argument("--stage2-epochs", type=int, default=epochs2)
    g.add_argument("--batch-size", type=int, default=1, choices=[1, 2],
                   help="frames per iteration (per rank under torchrun)")
    g.add_argument("--backend", default="opencl", choices=["opencl", "torch"])
    g.add_argument("--image-size", type=int, default=None,
                   help="square render size (default: the data's)")
    g.add_argument("--scale-warmup", type=int, default=None,
                   help="iterations with the scale fixed (default: the paper's, scaled)")
    g.add_argument("--lpips-weights", default=None,
                   help="local LPIPS (AlexNet) weights: adds the LPIPS loss and metric "
                   "(without it LPIPS is off; nothing is downloaded)")
    d1, d2 = TrainConfig(), Stage2Config()
    g.add_argument("--w-offset", type=float, default=d1.w_offset,
                   help=f"weight of the offset regulariser (default {d1.w_offset}, decayed "
                   "x0.85 every 20 of 200 epochs; stage 2 goes on with stage 1's last value; "
                   "0 turns it off in both stages)")
    g.add_argument("--w-pose-feature", type=float, default=d2.w_pose_feature,
                   help=f"weight of stage 2's pose-feature L2 (default {d2.w_pose_feature}; "
                   "0 turns it off)")
    g.add_argument("--pose-prior", type=float, default=d1.w_pose_prior, metavar="W",
                   help="motion refinement: weight of the squared distance of the refined "
                   "poses (radians) and translations (metres) from the estimate's "
                   f"(default {d1.w_pose_prior:g}: none, the paper's)")
    g.add_argument("--refine-start", type=int, default=d1.refine_start, metavar="EPOCH",
                   help="motion refinement starts at this stage-1 epoch, its learning-rate "
                   "steps scaled to the epochs left (default 0: at once, the paper's)")
    g.add_argument("--refine-depth", action=argparse.BooleanOptionalAction,
                   default=d1.refine_depth,
                   help="motion refinement moves the body along the camera's axis too "
                   "(default: yes, the paper's); --no-refine-depth only across it: depth "
                   "trades against body size, so with an estimated body shape it absorbs "
                   "the shape's error")
    g.add_argument("--refine-mean-zero", action=argparse.BooleanOptionalAction,
                   default=d1.refine_mean_zero,
                   help="motion refinement's corrections keep a zero mean over the training "
                   "frames: a correction shared by every frame is what a change of the avatar "
                   "would do, so the images cannot pin it (default: no, the paper's)")
    g.add_argument("--refine-mean-zero-rotations", action=argparse.BooleanOptionalAction,
                   default=d1.refine_mean_zero_rotations,
                   help="with --refine-mean-zero, the joint rotations' corrections are "
                   "centred too (default: yes); --no-refine-mean-zero-rotations centres the "
                   "translations only, leaving an estimator's mean rotation error to the "
                   "images")
    g.add_argument("--refine-lr-decay", action=argparse.BooleanOptionalAction,
                   default=d1.refine_lr_decay,
                   help="motion refinement's learning rate falls x0.1 twice (default: yes, "
                   "the paper's); --no-refine-lr-decay keeps it: a frame's pose steps once "
                   "an epoch, so a short schedule's decayed rate leaves the error in place")
    g.add_argument("--refine-steps", type=_positive_int, default=d1.refine_steps, metavar="N",
                   help="motion refinement's steps per iteration: N-1 of the batch's poses "
                   "alone (the avatar frozen, the network not run again) before the joint "
                   "one (default 1, the paper's)")
    g.add_argument("--refit-epoch", type=int, default=d1.refit_epoch, metavar="E",
                   help="motion refinement: at the start of stage-1 epoch E every training "
                   "frame's pose is fitted to its image with the avatar frozen, then "
                   "training goes on from there (default 0: never)")
    g.add_argument("--refit-iters", type=_positive_int, default=d1.refit_iters, metavar="N",
                   help="the fit's steps a frame (default %(default)s)")
    g.add_argument("--ckpt-every", type=int, default=200, help="checkpoint every N iterations")
    g.add_argument("--seed", type=int, default=0)


def _background(text: str):
    try:
        return parse_background(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_body_args(p) -> None:
    g = p.add_argument_group("body model (remembered by the run)")
    g.add_argument("--body", default=None, choices=BODIES,
                   help="the body model the poses are for (default: the data's: Anny for "
                   "the synthetic subject; SMPL for 72-d, SMPL-X for 165-d poses)")
    g.add_argument("--smpl", default=None, metavar="PATH",
                   help="SMPL/SMPL-X model file (.pkl/.npz) or the folder holding "
                   "SMPL_{NEUTRAL,MALE,FEMALE}.pkl / SMPLX_*.npz (default: $GAVATAR_SMPL_DIR)")
    g.add_argument("--gender", default="neutral", choices=GENDERS,
                   help="which model file of a folder")
    g.add_argument("--uv", default=None, metavar="FILE",
                   help="the UV layout: the .obj with texture coordinates SMPL's site "
                   "distributes (SMPL needs it; SMPL-X .npz files carry their own)")
    g.add_argument("--poses", default="estimated", choices=["estimated", "true"],
                   help="the training poses: the subject's stored ones (default; estimated "
                   f"for real footage), or its true ones ({TRUE_POSE_FILE}: a synthetic "
                   "subject with estimated poses; the ablation's ceiling, motion refinement "
                   "then off unless asked for)")
    g.add_argument("--pose-file", default=None, metavar="NAME",
                   help="the training split's pose file (default smpl_parms.pth; e.g. "
                   "smpl_parms_pred.pth, the original's stage-1 refined poses)")


def _add_mask_args(p) -> None:
    g = p.add_argument_group("masks")
    g.add_argument("--mask", default="auto", choices=["auto", *MASK_MODES],
                   help="composite every frame onto the background with its mask before "
                   "the loss and the metrics: binary (at 128, GaussianAvatar's; default "
                   "for real data), soft (coverage, for anti-aliased masks), none (auto: "
                   "none for the synthetic subject on its own background colour)")
    g.add_argument("--bg", type=_background, default=(255, 255, 255),
                   help="background colour: white (default), black or R,G,B (0..255); "
                   "the renders use it too")


def _add_train(sub) -> None:
    p = sub.add_parser("train", help="train the avatar (stage 1, stage 2 or both)",
                       description="Train GaussianAvatar: stage 1 (feature tensor, decoder, "
                       "motion refinement), the between-stage export of the train and test "
                       "splits, and stage 2 (the pose encoder).")
    p.add_argument("--data", help="subject folder (not needed with --resume or --stage 2)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--stage", default="1", choices=["1", "2", "all"])
    _add_model_args(p)
    _add_schedule_args(p, 20, 10)
    _add_body_args(p)
    _add_mask_args(p)
    p.add_argument("--resume", action="store_true", help="continue RUN where it stopped")
    p.add_argument("--time-budget", type=_positive_float, default=None, metavar="MIN",
                   help="choose the render size, UV resolution and both stages' epochs "
                   "from what the subject needs (its detail, its size in the frame) and "
                   "the measured cost of an iteration here, to train in MIN minutes "
                   "(overrides --image-size, --query-res, --epochs, --stage2-epochs; the "
                   "choice and its reasons go to RUN/budget.json)")
    p.add_argument("--plan-only", action="store_true",
                   help="with --time-budget: print and store the choice, do not train")
    p.add_argument("--eval", action="store_true", help="evaluate every split afterwards")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--dist-timeout", type=float, default=distributed.DEFAULT_TIMEOUT_S,
                   help="under torchrun: seconds a rank waits for the others before it "
                   "stops with an error (--batch-size is then per rank)")


def _train_many(args) -> int:
    try:
        options = shlex.split(args.train_args)
    except ValueError as exc:
        print(f"gavatar train-many: --train-args: {exc}", file=sys.stderr)
        return 2
    if any(o in ("--data", "--out", "--resume") for o in options):
        print("gavatar train-many: --train-args: leave out --data, --out and --resume "
              "(train-many sets them per subject)", file=sys.stderr)
        return 2
    probe = argparse.ArgumentParser(prog="gavatar train-many --train-args", add_help=False)
    _add_train(probe.add_subparsers(dest="command"))
    try:  # refuse bad training options before any job starts
        probe.parse_args(["train", "--data", ".", "--out", ".", *options])
    except SystemExit:
        print(f"gavatar train-many: --train-args {args.train_args!r}: not gavatar train "
              f"options", file=sys.stderr)
        return 2
    try:
        records = train_many(args.subjects, args.out, options, procs=args.procs,
                             ranks_per_subject=args.ranks_per_subject,
                             job_timeout_s=args.job_timeout)
    except ManyError as exc:
        print(f"gavatar {exc}", file=sys.stderr)
        return 2
    print(summary_table(records))
    print(f"summary: {args.out}/summary.json")
    return 0 if all(r.get("status") == "done" for r in records) else 1


def _add_train_many(sub) -> None:
    p = sub.add_parser("train-many", help="train one avatar per subject over N processes",
                       description="Train every subject (one run folder each under --out, "
                       "named after the subject's folder), a fixed number at a time; "
                       "re-running resumes unfinished runs and skips finished ones. Ends "
                       "with a table of their metrics (and RUNS/summary.json).")
    p.add_argument("subjects", nargs="+", help="subject folders")
    p.add_argument("--out", required=True, help="folder of the run folders")
    p.add_argument("--procs", type=int, default=None,
                   help="processes in all (default: the CPU count)")
    p.add_argument("--ranks-per-subject", type=int, default=1,
                   help="ranks of each subject's training (>1: torchrun jobs; --batch-size "
                   "is then per rank)")
    p.add_argument("--train-args", default="",
                   help="gavatar train options for every subject, e.g. \"--epochs 40 "
                   "--stage all\"")
    p.add_argument("--job-timeout", type=float, default=None,
                   help="seconds after which a job is stopped and reported failed")


def _eval(args) -> int:
    try:
        main_eval(args.run, args.splits.split(",") if args.splits else None,
                  backend=args.backend, stage=args.stage, lpips_weights=args.lpips_weights,
                  smpl=args.smpl, uv=args.uv, refine_test_poses=args.refine_test_poses)
    except (RunError, ValueError, FileNotFoundError) as exc:
        print(f"gavatar eval: {exc}", file=sys.stderr)
        return 1
    return 0


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _add_eval(sub) -> None:
    pe = sub.add_parser("eval", help="evaluate a trained run (PSNR, SSIM, image grids)")
    pe.add_argument("run")
    pe.add_argument("--splits", default=None,
                    help="comma-separated (default: test, novel_pose, novel_view present)")
    pe.add_argument("--stage", type=int, default=None, choices=[1, 2],
                    help="default: the latest trained")
    pe.add_argument("--backend", default=None, choices=["opencl", "torch"])
    pe.add_argument("--lpips-weights", default=None, help="local LPIPS weights: adds LPIPS")
    pe.add_argument("--refine-test-poses", type=_positive_int, nargs="?", default=None,
                    const=DEFAULT_REFINE_ITERS, metavar="ITERS",
                    help="refine the test split's estimated poses with the avatar frozen "
                    f"before scoring it (ITERS per frame, default {DEFAULT_REFINE_ITERS}), as "
                    "the literature does for People-Snapshot; off by default. Novel poses "
                    "and views always render with the true poses when the subject has them")
    add_body_file_args(pe)


def add_animate_parsers(sub) -> None:
    """Add the ``animate`` and ``export`` subcommands to an argparse subparsers object."""
    names = ", ".join(MOTION_NAMES)
    p = sub.add_parser("animate", help="render a trained avatar through a motion (video)",
                       description="Render a trained run's avatar through a motion with the "
                       "subject's camera: PNG frames, an MP4 (or GIF) and a JSON summary "
                       "with the render FPS, under RUN/animate/.")
    p.add_argument("run", help="run folder")
    p.add_argument("--motion", required=True,
                   help=f"a motion ({names}) or a pose file (.npz / .pth with body_pose "
                   f"and trans; SMPL, SMPL+H, SMPL-X, AMASS or Anny motions are retargeted "
                   f"onto the avatar's body)")
    p.add_argument("--out", default=None,
                   help="video path (default RUN/animate/<motion>.mp4 or .gif)")
    p.add_argument("--size", type=int, default=None,
                   help="square render size (default: the run's training size)")
    p.add_argument("--fps", type=float, default=25.0, help="video frame rate")
    p.add_argument("--gif", action="store_true", help="write a GIF instead of an MP4")
    p.add_argument("--turntable", action="store_true",
                   help="orbit the camera once round the subject over the animation")
    p.add_argument("--frames", type=int, default=None,
                   help="frames per motion (default 48; a static pose: 1, or 48 with "
                   "--turntable), or the first N frames of a pose file")
    p.add_argument("--backend", default=None, choices=["opencl", "torch"],
                   help="default: the run's")
    p.add_argument("--stage", type=int, default=None, choices=[1, 2],
                   help="trained stage to render (default: the latest)")
    p.add_argument("--no-frames", action="store_true", help="do not write the PNG frames")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_body_file_args(p)

    e = sub.add_parser("export", help="write the avatar's Gaussians to a 3DGS PLY",
                       description="Write a trained avatar's Gaussians, canonical or posed in "
                       "one frame of a motion, to the PLY format of 3D Gaussian Splatting "
                       "(graphdeco) that splat viewers open.")
    e.add_argument("run", help="run folder")
    e.add_argument("--out", required=True, help="PLY file to write")
    e.add_argument("--motion", default="canonical",
                   help=f"canonical (default), a motion ({names}) or a pose file")
    e.add_argument("--frame", type=int, default=0, help="frame of the motion")
    e.add_argument("--frames", type=int, default=None,
                   help="length of a named motion the frame is taken from (default 48)")
    e.add_argument("--sh-degree", type=int, default=3, choices=[0, 3],
                   help="3: zero higher bands, as graphdeco's loader and SIBR expect "
                   "(default); 0: f_dc only (smaller, for web viewers)")
    e.add_argument("--backend", default=None, choices=["opencl", "torch"])
    e.add_argument("--stage", type=int, default=None, choices=[1, 2])
    add_body_file_args(e)


def add_body_file_args(p) -> None:
    """``--smpl`` / ``--uv`` for a run whose body-model files moved since training."""
    p.add_argument("--smpl", default=None,
                   help="the SMPL/SMPL-X model file (or folder), if it moved since training "
                   "(the run remembers it otherwise)")
    p.add_argument("--uv", default=None, help="the UV layout .obj, if it moved since training")


def run_animate(args: argparse.Namespace) -> int:
    """Run ``gavatar animate``; prints the outputs and the render FPS."""
    # --out x.gif means a GIF even without --gif.
    gif = args.gif or (args.out is not None and str(args.out).lower().endswith(".gif"))
    fmt = "gif" if gif else "mp4"
    try:
        r = animate_run(args.run, args.motion, args.out, size=args.size, fps=args.fps,
                        fmt=fmt, turntable=args.turntable,
                        n_frames=args.frames, backend=args.backend, stage=args.stage,
                        write_frames=not args.no_frames, progress=not args.quiet,
                        smpl=args.smpl, uv=args.uv)
    except MotionError as exc:
        print(f"gavatar animate: {exc}", file=sys.stderr)
        return 2
    except (RunError, DatasetError, OSError) as exc:
        print(f"gavatar animate: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # a bad option (size, fps, --out suffix)
        print(f"gavatar animate: {exc}", file=sys.stderr)
        return 2
    warm = f", {r['fps_warm']:.2f} without the first frame" if r["fps_warm"] else ""
    print(f"{r['frames']} frames at {r['size'][0]}x{r['size'][1]} (stage {r['stage']}, "
          f"{r['backend']} on {r['device']}): render {r['fps']:.2f} FPS{warm}")
    print(f"video: {r['video']}")
    if r["frames_dir"]:
        print(f"frames: {r['frames_dir']}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    """Run ``gavatar export``."""
    try:
        r = export_run(args.run, args.out, args.motion, args.frame, n_frames=args.frames,
                       sh_degree=args.sh_degree, backend=args.backend, stage=args.stage,
                       smpl=args.smpl, uv=args.uv)
    except MotionError as exc:
        print(f"gavatar export: {exc}", file=sys.stderr)
        return 2
    except (RunError, DatasetError, OSError) as exc:
        print(f"gavatar export: {exc}", file=sys.stderr)
        return 1
    except (PlyError, ValueError) as exc:
        print(f"gavatar export: {exc}", file=sys.stderr)
        return 2
    what = "canonical" if r["frame"] is None else f"{r['motion']} frame {r['frame']}"
    print(f"wrote {r['gaussians']} Gaussians ({what}, stage {r['stage']}) to {r['path']}")
    return 0


def add_demo_parser(sub) -> None:
    """Add the ``demo`` subcommand to an argparse subparsers object."""
    p = sub.add_parser("demo", help="the main job: synthesise, train, evaluate, animate",
                       description="Synthesise the default subject (if absent), train both "
                       "stages, evaluate each on every split, animate, export a PLY and "
                       "write WORKDIR/run/report.md. Re-running continues a stopped demo.")
    p.add_argument("--workdir", default="gavatar_demo", help="where the subject and run go")
    p.add_argument("--data", default=None, help="use this subject folder instead")
    p.add_argument("--backend", default="opencl", choices=["opencl", "torch"])
    p.add_argument("--lpips-weights", default=None, help="local LPIPS weights (optional)")
    p.add_argument("--quick", action="store_true",
                   help="a toy subject and schedule (a minute): checks the pipeline only")


def run_demo_command(args: argparse.Namespace) -> int:
    """Run ``gavatar demo``."""
    try:
        r = run_demo(args.workdir, backend=args.backend, quick=args.quick,
                     lpips_weights=args.lpips_weights, data=args.data)
    except (RunError, DatasetError, MotionError) as exc:
        print(f"gavatar demo: {exc}", flush=True)
        return 1
    m = r["metrics"]
    for s in ("1", "2"):
        print(f"stage {s}: " + ", ".join(f"{k} {v['psnr']:.2f} dB" for k, v in m[s].items()))
    print(f"total {r['steps_seconds']['total'] / 60:.1f} min")
    return 0


def add_import_parser(sub) -> None:
    """Add ``import`` (with its three sources) to an argparse subparsers object."""
    p = sub.add_parser("import", help="import People-Snapshot, InstantAvatar or your own video "
                       "as a subject folder",
                       description="Write data you have as a subject folder that gavatar "
                       "train reads (SMPL poses, marked as estimated: motion refinement is on "
                       "by default). Re-running the same command continues an interrupted "
                       "import.")
    src = p.add_subparsers(dest="source", required=True)

    def common(q, train_help: str, test_help: str) -> None:
        q.add_argument("--out", required=True, help="subject folder to write (or resume)")
        q.add_argument("--train", default=None, help=train_help)
        q.add_argument("--test", default=None, help=test_help)
        q.add_argument("--gender", default="neutral", choices=["neutral", "female", "male"],
                       help="recorded in metadata.json (which SMPL file fits the poses)")
        q.add_argument("--quiet", action="store_true", help="no progress bar")

    ps = src.add_parser("people-snapshot", help="the raw People-Snapshot release",
                        description="Import one subject folder of the People-Snapshot release "
                        "(<subject>.mp4, masks.hdf5, camera.pkl, reconstructed_poses.hdf5); "
                        "frames and masks are undistorted.")
    ps.add_argument("dir", help="the subject's folder, e.g. people_snapshot/male-3-casual")
    common(ps, "training frames start:stop:step (default 0:455:4, the GaussianAvatar paper's)",
           "test frames (default 456:675:4, the paper's)")
    ia = src.add_parser("instant-avatar", help="InstantAvatar's processed folder",
                        description="Import InstantAvatar's processed data (images/, masks/ "
                        "*.npy, cameras.npz, poses.npz).")
    ia.add_argument("dir", help="the folder holding images/, masks/, cameras.npz, poses.npz")
    common(ia, "training frames start:stop:step (default: People-Snapshot data 0:455:4, "
           "custom videos every frame)", "test frames (default: People-Snapshot data "
           "456:675:4, custom videos none)")
    v = src.add_parser("video", help="your own video with masks and estimated SMPL poses",
                       description="Import a video, a folder of per-frame masks and per-frame "
                       "SMPL parameters from a monocular estimator (global_orient, body_pose, "
                       "transl, betas).")
    v.add_argument("video", help="the clip (.mp4, ...)")
    v.add_argument("--masks", required=True, help="folder of per-frame masks (sorted by name)")
    v.add_argument("--poses", required=True, help=".npz or .pth of per-frame SMPL parameters")
    cam = v.add_mutually_exclusive_group()
    cam.add_argument("--camera", default=None, help=".npz with intrinsic [3, 3] (and "
                     "optionally extrinsic, height, width, dist)")
    cam.add_argument("--fov", type=float, default=None,
                     help="field of view across the longer side, degrees (default 60)")
    common(v, "training frames start:stop:step (default: every frame)",
           "test frames (default: none)")


def run_import(args: argparse.Namespace) -> int:
    """Run ``gavatar import``."""
    kw = dict(train=args.train, test=args.test, gender=args.gender, progress=not args.quiet)
    try:
        if args.source == "people-snapshot":
            out = import_people_snapshot(args.dir, args.out, **kw)
        elif args.source == "instant-avatar":
            out = import_instant_avatar(args.dir, args.out, **kw)
        else:
            out = import_video(args.video, args.out, masks=args.masks, poses=args.poses,
                               camera=args.camera, fov=args.fov, **kw)
    except SubjectImportError as exc:
        print(f"gavatar import: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(f"subject written to {out} (train it with: gavatar train --data {out} --body "
              f"smpl --smpl PATH --out RUN)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gavatar", description="GaussianAvatar on OpenCL")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("info", help="list OpenCL devices and the one gavatar_cl uses")
    _add_synth(sub)
    _add_train(sub)
    _add_train_many(sub)
    _add_eval(sub)
    add_animate_parsers(sub)
    add_demo_parser(sub)
    view.add_parser(sub)
    add_import_parser(sub)
    args = parser.parse_args(argv)
    if args.command == "train" and not args.resume and not args.data and args.stage != "2":
        parser.error("train: --data is required (unless --resume or --stage 2)")
    return {"info": _info, "synth": _synth, "train": _train, "train-many": _train_many,
            "eval": _eval,
            "animate": run_animate, "export": run_export,
            "demo": run_demo_command, "view": view.run_view,
            "import": run_import}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
