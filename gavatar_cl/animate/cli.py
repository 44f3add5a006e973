"""``gavatar animate`` and ``gavatar export``: :func:`add_parsers` adds both to the
``gavatar`` command's subparsers; :func:`run_animate` / :func:`run_export` run them.

Exit status: 0 done; 1 the run or data cannot be loaded, or writing failed; 2 bad input
(an unknown motion, a bad pose file, a frame outside the motion, a bad option).
"""

from __future__ import annotations

import argparse
import sys

from gavatar_cl.animate.motion import MOTION_NAMES


def add_parsers(sub) -> None:
    """Add the ``animate`` and ``export`` subcommands to an argparse subparsers object."""
    names = ", ".join(MOTION_NAMES)
    p = sub.add_parser("animate", help="render a trained avatar through a motion (video)",
                       description="Render a trained run's avatar through a motion with the "
                       "subject's camera: PNG frames, an MP4 (or GIF) and a JSON summary "
                       "with the render FPS, under RUN/animate/.")
    p.add_argument("run", help="run folder")
    p.add_argument("--motion", required=True,
                   help=f"a motion ({names}) or a pose file (.npz / .pth with body_pose "
                   f"and trans)")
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


def _errors():
    from gavatar_cl.data.dataset import DatasetError
    from gavatar_cl.train import TrainingError

    return TrainingError, DatasetError


def run_animate(args: argparse.Namespace) -> int:
    """Run ``gavatar animate``; prints the outputs and the render FPS."""
    from gavatar_cl.animate.motion import MotionError
    from gavatar_cl.animate.render import animate_run

    training_error, dataset_error = _errors()
    # --out x.gif means a GIF even without --gif.
    gif = args.gif or (args.out is not None and str(args.out).lower().endswith(".gif"))
    fmt = "gif" if gif else "mp4"
    try:
        r = animate_run(args.run, args.motion, args.out, size=args.size, fps=args.fps,
                        fmt=fmt, turntable=args.turntable,
                        n_frames=args.frames, backend=args.backend, stage=args.stage,
                        write_frames=not args.no_frames, progress=not args.quiet)
    except MotionError as exc:
        print(f"gavatar animate: {exc}", file=sys.stderr)
        return 2
    except (training_error, dataset_error, OSError) as exc:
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
    from gavatar_cl.animate.motion import MotionError
    from gavatar_cl.export.avatar import export_run
    from gavatar_cl.export.ply import PlyError

    training_error, dataset_error = _errors()
    try:
        r = export_run(args.run, args.out, args.motion, args.frame, n_frames=args.frames,
                       sh_degree=args.sh_degree, backend=args.backend, stage=args.stage)
    except MotionError as exc:
        print(f"gavatar export: {exc}", file=sys.stderr)
        return 2
    except (training_error, dataset_error, OSError) as exc:
        print(f"gavatar export: {exc}", file=sys.stderr)
        return 1
    except (PlyError, ValueError) as exc:
        print(f"gavatar export: {exc}", file=sys.stderr)
        return 2
    what = "canonical" if r["frame"] is None else f"{r['motion']} frame {r['frame']}"
    print(f"wrote {r['gaussians']} Gaussians ({what}, stage {r['stage']}) to {r['path']}")
    return 0
