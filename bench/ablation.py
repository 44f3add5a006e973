"""The paper's ablations on the hard subject: what each of GaussianAvatar's components buys.

    python bench/ablation.py --subject /tmp/hard512   # the demo's budget, five rows
    python bench/ablation.py                          # the hard subject made into the cache
    python bench/ablation.py --quick                  # a tiny hard subject, a few iterations

Rows, each trained from scratch with the demo's model and schedule (gavatar_cl/app/demo.py
DEMO) on a subject whose poses are estimated (``gavatar synth --preset hard``):

- full: stage 1 with motion refinement, then stage 2 (the pose encoder);
- no_stage2: stage 1 only -- the full row's own stage 1 (the same training from the same
  seed; training it again would repeat the computation bit for bit), scored at stage 1;
- no_motion_refinement: both stages, the estimated training poses kept as they are;
- no_regularisers: both stages with the offset L2 and the pose-feature L2 at weight 0;
- true_poses: both stages on the true poses (``--poses true``; the ceiling of motion
  refinement: nothing left to refine, so it is off).

Each is scored on the test split (its estimated poses refined first with the avatar frozen,
``gavatar eval --refine-test-poses``; the true-pose row renders the true test poses) and on
the novel-pose split rendered with the true poses: PSNR / SSIM (+ LPIPS with local
weights) over the whole frame and over the subject's bounding box (from the true masks),
against training time. As evidence for each row, the training poses' error against the
truth before and after stage 1 (how much motion refinement corrected) is stored too.
Reruns resume: a finished row is read back, an unfinished one continues from its
checkpoint; a row trained with other options is trained again.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from pathlib import Path

import matplotlib
import torch
from avatars import CACHE
from common import BenchParser, command, environment, print_environment, write_json
from tables import ABLATION

from gavatar_cl.app.cli import main as gavatar
from gavatar_cl.app.demo import DEMO, MODEL_KEYS, QUICK
from gavatar_cl.app.evaluate import evaluate_run
from gavatar_cl.app.train import train_stages
from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.body import kinematics
from gavatar_cl.data import io, load_subject
from gavatar_cl.data.dataset import TRUE_POSE_FILE, load_true_poses
from gavatar_cl.runs import history_path, load_run, read_config
from gavatar_cl.train.stage1 import TrainConfig
from gavatar_cl.train.stage2 import Stage2Config

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the file-only backend)

#: The paper's claim for each component (GaussianAvatar, Hu et al., CVPR 2024), in its
#: own terms; our reference notes carry no ablation figures, so none is quoted.
CLAIMS = {
    "full": "the method: pose-dependent appearance + joint motion and appearance "
            "optimisation",
    "no_stage2": "the dynamic appearance network (pose encoder) models pose-dependent "
                 "appearance such as cloth wrinkles; without it that detail is lost",
    "no_motion_refinement": "joint optimisation of motion and appearance tackles inaccurate "
                            "monocular pose estimates; without it the avatar blurs",
    "no_regularisers": "the offset and pose-feature L2 keep the Gaussians near the body and "
                       "the pose features small, for generalisation to novel poses",
    "true_poses": "(not in the paper) the ceiling: what exact poses would give",
}
LABELS = {"full": "full method", "no_stage2": "without stage 2",
          "no_motion_refinement": "without motion refinement",
          "no_regularisers": "without the regularisers", "true_poses": "with true poses"}
ROWS = tuple(LABELS)
#: (rows trained, each: its options); no_stage2 is the full row's stage 1.
TRAINED = {"full": {}, "no_motion_refinement": {"motion_refinement": False},
           "no_regularisers": {"w_offset": 0.0, "w_pose_feature": 0.0},
           "true_poses": {"poses": "true"}}
#: The tiny hard subject of --quick and the hard subject made when no --subject is given.
QUICK_SYNTH = ["--size", "64", "--train", "4", "--test", "2", "--novel-pose", "2",
               "--novel-view", "0", "--supersample", "1"]
FULL_SYNTH: list[str] = []
#: --quick: QUICK's toy model for fewer epochs (the tests run it; it checks the pipeline).
QUICK_BUDGET = {**QUICK, "epochs": 2, "stage2_epochs": 1}


def hard_subject(quick: bool, cache: Path = CACHE) -> Path:
    """The hard synthetic subject (``gavatar synth --preset hard``), generated into the
    cache once under a name keyed by its options (re-running resumes a partial one; one
    made by another version of the generator is made again)."""
    opts = QUICK_SYNTH if quick else FULL_SYNTH
    key = hashlib.sha1(" ".join(opts).encode()).hexdigest()[:8]
    out = cache / f"ablation_hard_{'quick_' if quick else ''}{key}"
    argv = ["synth", "--out", str(out), "--preset", "hard", "--quiet", *opts]
    if gavatar(argv) == 0:
        return out
    if out.exists():  # made by another version of the generator: make it again
        shutil.rmtree(out)
        if gavatar(argv) == 0:
            return out
    raise SystemExit(f"bench/ablation.py: gavatar {' '.join(argv)} failed")


def budget(args) -> dict:
    """The schedule and model of every row: the demo's (QUICK's toy with --quick), with
    the command line's overrides."""
    s = dict(QUICK_BUDGET if args.quick else DEMO)
    for k in ("image_size", "epochs", "stage2_epochs"):
        if getattr(args, k) is not None:
            s[k] = getattr(args, k)
    for item in args.set:
        k, sep, v = item.partition("=")
        if not sep or k not in s or not v.isdigit():
            raise SystemExit(f"bench/ablation.py: --set {item!r}: expected KEY=N with KEY one "
                             f"of {', '.join(s)}")
        s[k] = int(v)
    return s


#: The motion-refinement options (TrainConfig's, and AvatarConfig's motion_knots) given to
#: every row that refines (--pose-prior, --refine-start, --no-refine-depth, --motion-knots).
REFINE_KEYS = ("lr_pose", "w_pose_prior", "refine_start", "refine_depth", "refine_mean_zero",
               "refine_mean_zero_rotations",
               "refine_lr_decay", "refine_steps", "refit_epoch", "refit_iters")


def refine_options(args) -> dict:
    """The motion-refinement options of the command line (the rows that refine use them)."""
    return {"lr_pose": args.lr_pose, "w_pose_prior": args.pose_prior,
            "refine_start": args.refine_start, "refine_depth": not args.no_refine_depth,
            "refine_mean_zero": args.refine_mean_zero,
            "refine_mean_zero_rotations": not args.no_refine_mean_zero_rotations,
            "refine_lr_decay": not args.no_refine_lr_decay, "refine_steps": args.refine_steps,
            "refit_epoch": args.refit_epoch, "refit_iters": args.refit_iters,
            "motion_knots": args.motion_knots}


def configs(row: str, sched: dict, args):
    """(TrainConfig, AvatarConfig, Stage2Config) of a trained row."""
    o = TRAINED[row]
    ro = refine_options(args) if o.get("motion_refinement") is None and \
        o.get("poses") != "true" else {}
    tc = TrainConfig(epochs=sched["epochs"], image_size=sched["image_size"],
                     backend=args.backend, lpips_weights=args.lpips_weights, ckpt_every=100,
                     w_offset=o.get("w_offset", TrainConfig.w_offset),
                     pose_file=TRUE_POSE_FILE if o.get("poses") == "true" else None,
                     **{k: ro[k] for k in REFINE_KEYS if k in ro})
    mc = AvatarConfig(**{k: sched[k] for k in MODEL_KEYS},
                      motion_refinement=o.get("motion_refinement"),
                      motion_knots=ro.get("motion_knots", 0))
    c2 = Stage2Config(epochs=sched["stage2_epochs"], lpips_weights=args.lpips_weights,
                      ckpt_every=100,
                      w_pose_feature=o.get("w_pose_feature", Stage2Config.w_pose_feature))
    return tc, mc, c2


def _same_options(run: Path, tc: TrainConfig, mc: AvatarConfig) -> bool:
    try:
        cfg = read_config(run)
    except Exception:  # noqa: BLE001  (no run, or a broken one: train it again)
        return False
    want = {"epochs": tc.epochs, "image_size": tc.image_size, "w_offset": tc.w_offset,
            "pose_file": tc.pose_file, **{k: getattr(tc, k) for k in REFINE_KEYS}}
    # an option the run's version did not have stands at its default
    have = {k: cfg["train"].get(k, getattr(TrainConfig, k)) for k in want}
    model_ok = all(cfg["model"].get(k, getattr(AvatarConfig(), k)) == getattr(mc, k)
                   for k in MODEL_KEYS) and \
        cfg["model"].get("motion_knots", 0) == mc.motion_knots
    mr_ok = mc.motion_refinement is None or cfg["model"].get("motion_refinement") == \
        mc.motion_refinement
    return have == want and model_ok and mr_ok


def train_row(row: str, subject: Path, work: Path, sched: dict, args) -> Path:
    """Train (or resume, or read back) a row's run; returns its folder."""
    run = work / row
    tc, mc, c2 = configs(row, sched, args)
    resume = _same_options(run, tc, mc)
    if not resume and run.exists():
        shutil.rmtree(run)
    t0 = time.perf_counter()
    train_stages(run, subject, [1, 2], tc, mc, c2, resume=resume, progress=not args.quiet)
    print(f"[ablation] {row}: trained ({time.perf_counter() - t0:.0f} s this session)",
          flush=True)
    return run


def stage_seconds(run: Path, stage: int) -> float:
    """The training time of a stage: the sum of its iterations' wall times (what a run
    resumed over several sessions spent in all)."""
    return float(sum(h["time"]["total"] for h in io.read_json(history_path(run, stage))
                     ["iterations"]))


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean angle (degrees) between axis-angle rotations a and b [..., 3]."""
    ra, rb = kinematics.axis_angle_to_matrix(a), kinematics.axis_angle_to_matrix(b)
    tr = (ra.transpose(-1, -2) @ rb).diagonal(dim1=-2, dim2=-1).sum(-1)
    return float(torch.rad2deg(torch.acos(((tr - 1) / 2).clamp(-1, 1))).mean())


@torch.no_grad()
def _vertex_error_cm(model, pose, trans, true_pose, true_trans, chunk: int = 16) -> float:
    """Mean distance (cm) of the posed body's vertices from the truth's (the run's body
    for both: the pose error as it shows on the surface, where a twist about a bone that
    the images cannot see counts little)."""
    total, count = 0.0, 0
    for s in range(0, len(pose), chunk):
        sl = slice(s, s + chunk)
        a = model.body.pose(kinematics.axis_angle_to_matrix(pose[sl]), backend="torch")
        b = model.body.pose(kinematics.axis_angle_to_matrix(true_pose[sl]), backend="torch")
        d = (a.vertices + trans[sl, None]) - (b.vertices + true_trans[sl, None])
        total += float(d.norm(dim=-1).sum())
        count += d.shape[0] * d.shape[1]
    return 100 * total / count


def pose_error(run: Path) -> dict | None:
    """The training poses against the truth: mean rotation error (degrees) over the joints
    the estimate got wrong (those whose stored rotation differs from the truth in some
    frame) and root translation error (cm), of the stored poses and of stage 1's refined
    ones (motion refinement's effect on the poses themselves)."""
    model, cfg, subject = load_run(run, stage=1)
    if not (subject.root / "train" / TRUE_POSE_FILE).is_file():
        return None
    true = load_true_poses(subject.root, "train")
    tt = torch.as_tensor(true["trans"]).float()
    tp = torch.as_tensor(true["body_pose"]).reshape(len(tt), -1, 3).float()
    tr = subject["train"]
    sp = torch.as_tensor(tr.body_pose).reshape(len(tr), -1, 3).float()
    st = torch.as_tensor(tr.trans).float()
    with torch.no_grad():
        rp, rt = model.frame_pose(torch.arange(len(tr)))
    wrong = (sp - tp).abs().amax(dim=(0, 2)) > 1e-6  # [J]
    if not wrong.any():  # trained on the truth: every joint
        wrong = torch.ones_like(wrong)
    out = {"joints": int(wrong.sum()),
           "stored_deg": _angle_deg(sp[:, wrong], tp[:, wrong]),
           "refined_deg": _angle_deg(rp[:, wrong], tp[:, wrong]),
           "stored_trans_cm": float(100 * (st - tt).norm(dim=-1).mean()),
           "refined_trans_cm": float(100 * (rt - tt).norm(dim=-1).mean()),
           # the mean error (world axes): a drift shared by every frame, e.g. in depth
           "refined_trans_bias_cm": [round(float(v), 2) for v in 100 * (rt - tt).mean(0)]}
    out["stored_vertex_cm"] = _vertex_error_cm(model, sp, st, tp, tt)
    out["refined_vertex_cm"] = _vertex_error_cm(model, rp, rt, tp, tt)
    if not wrong.all():  # joints the estimate has right: how far refinement moved them
        out["other_joints"] = int((~wrong).sum())
        out["other_refined_deg"] = _angle_deg(rp[:, ~wrong], tp[:, ~wrong])
    return out


def score(run: Path, stage: int, args) -> dict:
    """Test (poses refined; and as stored, for the refinement's effect) and novel-pose
    (true poses) metrics of a run at ``stage``, cached in the run folder under the options
    that made them (a split missing from the cache is scored and added)."""
    key = {"stage": stage, "refine": args.refine_iters, "frames": args.eval_frames,
           "lpips": args.lpips_weights, "format": 2}
    cache = run / f"ablation_score_stage{stage}.json"
    out = {}
    if cache.is_file():
        got = io.read_json(cache)
        if got.get("key") == key:
            out = got["scores"]
    # test_unrefined first: the run's eval/test.json is then the refined one
    todo = [s for s in ("test_unrefined", "test", "novel_pose") if s not in out]
    if not todo:
        return _ordered(out)
    loaded = load_run(run, stage=stage)  # one load for every split
    for name in todo:
        split = "test" if name.startswith("test") else name
        if split not in loaded[2].splits:
            continue
        t0 = time.perf_counter()
        r = evaluate_run(run, split, stage=stage, backend=args.backend,
                         max_frames=args.eval_frames, lpips_weights=args.lpips_weights,
                         refine_test_poses=args.refine_iters if name == "test" else None,
                         loaded=loaded)
        out[name] = {k: r[k] for k in ("psnr", "ssim", "lpips", "box", "frames", "poses",
                                       "pose_refinement") if k in r}
        out[name]["eval_seconds"] = round(time.perf_counter() - t0, 1)
    io.write_json(cache, {"key": key, "scores": out})
    return _ordered(out)


def _ordered(scores: dict) -> dict:
    return {k: scores[k] for k in ("test", "novel_pose", "test_unrefined") if k in scores}


def targets(rows: dict) -> dict:
    """The issue's targets (reported, not asserted), on novel-pose PSNR over the subject's
    box (the whole frame's in brackets): motion refinement recovers >= half of the gap
    between estimated and true poses; stage 2 beats stage 1 by >= 1 dB."""
    def nov(r, where):
        s = rows.get(r, {}).get("scores", {}).get("novel_pose")
        return None if s is None else (s["box"]["psnr"] if where == "box" else s["psnr"])

    out = {}
    for where in ("box", "frame"):
        full, nomr, true = nov("full", where), nov("no_motion_refinement", where), \
            nov("true_poses", where)
        s1 = nov("no_stage2", where)
        rec = None
        if None not in (full, nomr, true):
            gap = true - nomr
            rec = {"full_db": full, "without_db": nomr, "true_db": true, "gap_db": gap,
                   "recovered_db": full - nomr,
                   "fraction": (full - nomr) / gap if abs(gap) > 1e-9 else None}
            rec["met"] = rec["fraction"] is not None and gap > 0 and rec["fraction"] >= 0.5
        st2 = None
        if None not in (full, s1):
            st2 = {"stage2_db": full, "stage1_db": s1, "gain_db": full - s1,
                   "met": full - s1 >= 1.0}
        out[where] = {"motion_refinement_recovers_half": rec, "stage2_gains_1db": st2}
    return out


def plot(d: dict, path: Path) -> Path:
    """Test and novel-pose PSNR (subject's box: filled; whole frame: hollow) against
    training minutes, one point per row."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, split in zip(axes, ("test", "novel_pose"), strict=True):
        for i, (name, r) in enumerate(d["rows"].items()):
            s = r.get("scores", {}).get(split)
            if s is None:
                continue
            c = f"C{i}"
            m = r["train_seconds"] / 60
            ax.scatter([m], [s["box"]["psnr"]], color=c, label=LABELS[name])
            ax.scatter([m], [s["psnr"]], facecolors="none", edgecolors=c)
            ax.annotate(LABELS[name], (m, s["box"]["psnr"]), fontsize=7,
                        xytext=(3, 3), textcoords="offset points")
        ax.set_xlabel("training time (min)")
        ax.set_ylabel("PSNR (dB)")
        ax.set_title(f"{split}: subject's box (filled), whole frame (hollow)", fontsize=9)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="lower center", ncol=len(labels) or 1)
    fig.suptitle(f"GaussianAvatar ablations on the hard subject ({d['environment']['date'][:10]}"
                 f", {d['environment']['opencl_device'].split(' (')[0]})", fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def main(argv: list[str] | None = None) -> int:
    p = BenchParser(__doc__, "ablation", "a tiny hard subject and a few iterations (tests)")
    p.add_argument("--subject", type=Path, default=None,
                   help="the hard subject's folder (default: gavatar synth --preset hard "
                   "into bench/results/cache)")
    p.add_argument("--workdir", type=Path, default=None,
                   help="where the rows' runs go (default bench/results/cache/ablation)")
    p.add_argument("--rows", default=",".join(ROWS), help="comma-separated subset of "
                   + ", ".join(ROWS))
    p.add_argument("--image-size", type=int, default=None, help="default: the demo's")
    p.add_argument("--epochs", type=int, default=None, help="stage-1 epochs (the demo's)")
    p.add_argument("--stage2-epochs", type=int, default=None, help="(the demo's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=N",
                   help="another budget value, e.g. feat_res=64 (repeatable; keys: the "
                   "demo's options)")
    p.add_argument("--refine-iters", type=int, default=None,
                   help="test-pose refinement iterations per frame (default 30; quick 3)")
    p.add_argument("--eval-frames", type=int, default=None,
                   help="score the first N frames of each split (default: all)")
    g = p.add_argument_group("motion refinement of the rows that refine (full, "
                             "no_stage2, no_regularisers; see gavatar train --help)")
    g.add_argument("--lr-pose", type=float, default=TrainConfig.lr_pose,
                   help="the poses' learning rate (default the paper's)")
    g.add_argument("--pose-prior", type=float, default=TrainConfig.w_pose_prior,
                   metavar="W", help="pull toward the estimated poses (default: none)")
    g.add_argument("--refine-start", type=int, default=TrainConfig.refine_start,
                   metavar="EPOCH", help="the stage-1 epoch refinement starts at")
    g.add_argument("--no-refine-depth", action="store_true",
                   help="hold the depth along the camera's axis")
    g.add_argument("--refine-mean-zero", action="store_true",
                   help="keep the corrections' mean over the frames zero")
    g.add_argument("--no-refine-mean-zero-rotations", action="store_true",
                   help="with --refine-mean-zero, centre the translations only")
    g.add_argument("--no-refine-lr-decay", action="store_true",
                   help="keep the poses' learning rate (default: x0.1 twice, the paper's)")
    g.add_argument("--refine-steps", type=int, default=TrainConfig.refine_steps, metavar="N",
                   help="pose steps per iteration (N-1 of the poses alone; default 1)")
    g.add_argument("--refit-epoch", type=int, default=TrainConfig.refit_epoch, metavar="E",
                   help="fit every training pose to the frozen avatar at stage-1 epoch E "
                   "(default 0: never)")
    g.add_argument("--refit-iters", type=int, default=TrainConfig.refit_iters, metavar="N",
                   help="the fit's steps a frame (default %(default)s)")
    g.add_argument("--motion-knots", type=int, default=AvatarConfig.motion_knots,
                   metavar="N", help="a temporally smooth correction, a knot every N frames")
    p.add_argument("--backend", default="opencl", choices=["opencl", "torch"])
    p.add_argument("--lpips-weights", default=None, help="local LPIPS weights: adds LPIPS")
    p.add_argument("--png", type=Path, default=None,
                   help="the plot (default bench/results/ablation.png, _quick with --quick)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    args.quiet = args.quiet or args.quick
    if args.refine_iters is None:
        args.refine_iters = 3 if args.quick else 30
    rows = [r.strip() for r in args.rows.split(",") if r.strip()]
    bad = [r for r in rows if r not in ROWS]
    if bad:
        p.error(f"--rows: unknown {bad}; choose from {', '.join(ROWS)}")
    env = environment()
    print_environment(env)
    load0 = os.getloadavg()
    print(f"load average at start: {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}", flush=True)
    subject = args.subject or hard_subject(args.quick)
    meta = load_subject(subject, splits=["train"], check_images=False).metadata
    if meta.get("poses") != "estimated":
        print(f"[ablation] warning: {subject} does not say its poses are estimated "
              f"(metadata poses: {meta.get('poses')!r}): motion refinement has little to do",
              flush=True)
    work = args.workdir or (CACHE / ("ablation_quick" if args.quick else "ablation"))
    sched = budget(args)
    print(f"[ablation] subject {subject}; budget: " + ", ".join(
        f"{k} {v}" for k, v in sched.items()), flush=True)
    png = args.png or (Path(__file__).parent / "results" /
                       f"ablation{'_quick' if args.quick else ''}.png")
    d = {"command": command("ablation.py", argv), "environment": env,
         "subject": {"path": str(subject), "poses": meta.get("poses"),
                     "generator": (meta.get("generator") or {}).get("preset")},
         "budget": sched, "motion_refinement": refine_options(args), "protocol": {
             "refine_test_iters": args.refine_iters, "eval_frames": args.eval_frames,
             "test": "estimated test poses refined with the avatar frozen (true-pose row: "
                     "the true test poses)",
             "novel_pose": "rendered with the true poses",
             "box": "the subject's bounding box in each frame from the true mask, +2 px",
             "no_stage2": "the full row's stage 1 (the same training), scored at stage 1",
             "lpips": "on (local weights)" if args.lpips_weights else
                      "off (no --lpips-weights; nothing is downloaded)"},
         "claims": CLAIMS, "load_average_start": list(load0), "rows": {}}
    demo = QUICK_BUDGET if args.quick else DEMO
    changed = {k: (demo[k], v) for k, v in sched.items() if demo[k] != v}
    d["notes"] = []
    if changed:
        d["notes"].append("Budget reduced from the demo's (" + ", ".join(
            f"{k} {a} -> {b}" for k, (a, b) in changed.items()) + ") to finish in the time "
            "the shared machine had: the rows compare with each other, not with the demo.")
    ro = refine_options(args)
    d["notes"].append(f"Motion refinement moves a training frame's pose only when the frame "
                      f"is in the batch: "
                      f"{(sched['epochs'] - ro['refine_start']) * ro['refine_steps']} "
                      f"SparseAdam steps per frame here ({ro['refine_steps']} per stage-1 "
                      f"epoch from epoch "
                      f"{ro['refine_start']}, lr {ro['lr_pose']:g}"
                      + (" falling x0.1 twice" if ro["refine_lr_decay"] else ", constant")
                      + "), "
                      "against the paper's 200"
                      + (f"; at epoch {ro['refit_epoch']} every pose is fitted to the frozen "
                         f"avatar, {ro['refit_iters']} steps a frame" if ro["refit_epoch"]
                         else "")
                      + (f"; the knots (one every {ro['motion_knots']} frames) move with "
                         f"every frame beside them" if ro["motion_knots"] else "")
                      + "; the pose-error column shows how far they went.")
    if args.eval_frames:
        d["notes"].append(f"Scored on the first {args.eval_frames} frames of each split.")
    threads = {k: os.environ[k] for k in ("OMP_NUM_THREADS", "POCL_MAX_PTHREAD_COUNT")
               if k in os.environ}
    if threads:
        d["notes"].append("Run with " + " ".join(f"{k}={v}" for k, v in threads.items())
                          + f" (torch {env['torch_threads']} thread(s)): on a machine "
                          "loaded far past its cores, one thread per process ran an "
                          "iteration several times faster than the default two.")
    trained = [r for r in TRAINED if r in rows or (r == "full" and "no_stage2" in rows)]
    for row in trained:
        run = train_row(row, subject, work, sched, args)
        s1, s2 = stage_seconds(run, 1), stage_seconds(run, 2)
        ev = pose_error(run)
        if row == "full" and "no_stage2" in rows:
            d["rows"]["no_stage2"] = {"run": str(run), "stage": 1, "train_seconds": s1,
                                      "pose_error": ev, "scores": score(run, 1, args)}
        if row in rows:
            d["rows"][row] = {"run": str(run), "stage": 2, "train_seconds": s1 + s2,
                              "stage_seconds": {"1": s1, "2": s2}, "pose_error": ev,
                              "scores": score(run, 2, args)}
        d["rows"] = {k: d["rows"][k] for k in ROWS if k in d["rows"]}
        d["targets"] = targets(d["rows"])
        d["load_average_end"] = list(os.getloadavg())
        write_json(args.json, d)  # after every row: a killed run keeps what it measured
        print(f"[ablation] {row}: scored; {args.json} written", flush=True)
    d["plot"] = str(plot(d, png))
    write_json(args.json, d)
    print(ABLATION.text(d))
    for where, t in d["targets"].items():
        print(f"targets ({where}): {json.dumps(t)}")
    print(f"wrote {args.json} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
