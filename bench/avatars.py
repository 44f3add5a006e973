"""Trained-avatar scenes for the benchmarks (bench/fps.py's avatar animation,
bench/viewer.py, bench/train_time.py, bench/pareto.py): a cached synthetic subject, a short
run with the demo's model options (built once and cached: :func:`bench_run`), a run's
animation set-up. The training, run-folder and animation
API the benchmarks use is imported here."""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path
from types import SimpleNamespace

import common

from gavatar_cl.animate.camera import subject_camera
from gavatar_cl.app.demo import DEMO, MODEL_KEYS, QUICK
from gavatar_cl.avatar.model import AvatarConfig
from gavatar_cl.data.dataset import background_colour
from gavatar_cl.data.motions import load_motion
from gavatar_cl.data.synth import SynthConfig, SynthError, generate
from gavatar_cl.runs import load_run
from gavatar_cl.train.stage1 import TrainConfig, train_stage1
from gavatar_cl.train.stage2 import Stage2Config, train_stage2

CACHE = common.RESULTS / "cache"  # gitignored


def demo_model_config(quick: bool = False):
    """The DEMO model options of gavatar_cl/app/demo.py (QUICK's toy with ``quick``)."""
    s = QUICK if quick else DEMO
    return AvatarConfig(**{k: s[k] for k in MODEL_KEYS})


def cached_subject(cfg, cache: Path = CACHE, prefix: str = "subject") -> Path:
    """The synthetic subject of ``cfg`` (a gavatar_cl.data.synth.SynthConfig), generated
    once into ``cache`` under a name keyed by its options, and reused."""
    key = hashlib.sha1(json.dumps(cfg.to_json(), sort_keys=True).encode()).hexdigest()[:10]
    out = cache / f"{prefix}_{cfg.size}px_{cfg.n_train}f_{key}"
    try:
        generate(out, cfg, progress=False)
    except SynthError:  # made by another version of the generator: make it again
        shutil.rmtree(out)
        generate(out, cfg, progress=False)
    return out


def small_subject(size: int, n_train: int, n_test: int, cache: Path = CACHE) -> Path:
    """A small synthetic default subject, cached: one sample per pixel, no novel splits."""
    return cached_subject(SynthConfig(size=size, n_train=n_train, n_test=n_test,
                                      n_novel_pose=0, n_novel_view=0, supersample=1,
                                      texture_size=min(1024, 2 * size)), cache)


def short_run(out: Path, data: Path, *, image_size: int, quick: bool = False,
              backend: str = "opencl", stage1_epochs: int = 1, stage2_epochs: int = 1) -> dict:
    """Train a short run (DEMO model options, a few epochs of stage 1 then of stage 2) into
    the fresh folder ``out``; returns both stages' summaries. Its quality is poor: it is for
    timing (speed does not depend on how well the avatar is trained)."""
    if out.exists():
        shutil.rmtree(out)
    s1 = train_stage1(data, out, TrainConfig(epochs=stage1_epochs, image_size=image_size,
                                             backend=backend, ckpt_every=0),
                      demo_model_config(quick), progress=False)
    s2 = train_stage2(out, Stage2Config(epochs=stage2_epochs, ckpt_every=0), progress=False)
    return {"stage1": s1, "stage2": s2}


def bench_run(run: str | Path | None, quick: bool = False) -> tuple[str, dict]:
    """(run folder, where it came from) for a benchmark that times a trained avatar:
    ``run`` when given, else a short run (:func:`short_run`, DEMO model options; QUICK's toy
    with ``quick``) on a small generated subject, built once into the cache and reused by
    every benchmark (frame rates do not depend on how well it is trained)."""
    if run:
        return str(run), {"source": "given run", "run": str(Path(run).resolve())}
    t0 = time.perf_counter()
    size, n_train = (64, 4) if quick else (128, 8)
    data = small_subject(size, n_train, 2)
    out = CACHE / f"short_run_{data.name}{'_quick' if quick else ''}"
    info = out / "bench_short_run.json"  # what built it, written last: the run is whole
    if (out / "stage2.pt").is_file() and info.is_file():
        source = "cached short run"
        iterations = json.loads(info.read_text())["iterations"]
    else:
        source = "built a short run"
        iterations = {k: v["iterations"] for k, v in
                      short_run(out, data, image_size=size, quick=quick).items()}
        common.write_json(info, {"iterations": iterations})
    model = "QUICK (toy)" if quick else "DEMO"
    return str(out), {
        "source": source, "run": str(out), "subject": str(data), "model": model,
        "iterations": iterations, "seconds": time.perf_counter() - t0,
        "note": (f"a short run on a generated {size}x{size} subject ({n_train} training "
                 f"frames): stage 1 and stage 2 for {n_train} iterations each, with the "
                 f"{model} model options of gavatar_cl/app/demo.py. Its avatar is barely "
                 "trained; FPS does not depend on training quality (same Gaussian count, same "
                 "networks; the blending work follows the splats' footprint: "
                 "scale_median_texels and num_intersections_last per row let one compare "
                 "with a trained run).")}


def animation_setup(run: str | Path, stage: int) -> SimpleNamespace:
    """A trained run's avatar at ``stage``, ready to animate: ``model``, ``cfg`` (the run's
    configuration), ``subject``, ``bg`` (its background, 0..1) and
    ``frames(motion, n, size)`` -> (pose, trans, K, E): the motion's first ``n`` poses on
    the subject's floor and the subject's camera at ``size`` x ``size``."""
    model, cfg, subject = load_run(run, stage=stage)

    def frames(motion: str, n: int, size: int):
        pose, trans = load_motion(motion, model.body, n,
                                  floor=subject.metadata.get("floor_height"))
        return (pose, trans, *subject_camera(subject, size))

    bg = tuple(c / 255 for c in background_colour(subject.metadata))
    return SimpleNamespace(model=model, cfg=cfg, subject=subject, bg=bg, frames=frames)
