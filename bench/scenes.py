"""Benchmark scenes: an avatar-like surface and a general 3DGS-like cloud."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gavatar_cl.camera import fov_K, look_at, settings_from_K  # noqa: E402

# (centre, radii) of ellipsoids approximating a 1.7 m person in an A-pose, metres, y up
_BODY = [
    ((0.0, 1.62, 0.0), (0.10, 0.12, 0.11)),   # head
    ((0.0, 1.20, 0.0), (0.18, 0.30, 0.11)),   # torso
    ((0.0, 0.88, 0.0), (0.17, 0.10, 0.10)),   # hips
    ((-0.30, 1.18, 0.0), (0.05, 0.25, 0.05)),  # arms
    ((0.30, 1.18, 0.0), (0.05, 0.25, 0.05)),
    ((-0.10, 0.42, 0.0), (0.07, 0.40, 0.07)),  # legs
    ((0.10, 0.42, 0.0), (0.07, 0.40, 0.07)),
]


def _ellipsoid_surface(n: int, g: torch.Generator):
    # Knud Thomsen's approximation of an ellipsoid's surface area
    p = 1.6
    areas = torch.tensor(
        [4 * math.pi * (((a * b) ** p + (a * c) ** p + (b * c) ** p) / 3) ** (1 / p)
         for _, (a, b, c) in _BODY], dtype=torch.float64)
    part = torch.multinomial(areas / areas.sum(), n, replacement=True, generator=g)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    centre = torch.tensor([c for c, _ in _BODY], dtype=torch.float64)[part]
    radii = torch.tensor([r for _, r in _BODY], dtype=torch.float64)[part]
    return centre + d * radii


def avatar_scene(n: int = 100_000, size: int = 512, seed: int = 0):
    """n isotropic, opacity-1, RGB Gaussians on a 1.7 m body, seen from 2.6 m; size^2 image."""
    g = torch.Generator().manual_seed(seed)
    means = _ellipsoid_surface(n, g)
    spacing = math.sqrt(3.4 / n)  # body area ~3.4 m^2 for this ellipsoid set
    scales = torch.full((n, 1), 0.75 * spacing, dtype=torch.float64)
    colors = 0.5 + 0.4 * torch.sin(means * torch.tensor([23.0, 41.0, 31.0], dtype=torch.float64))
    settings = settings_from_K(look_at((0.0, 1.0, 2.6), (0.0, 1.0, 0.0)),
                               fov_K(size, size, 42.0), size, size, bg=(1.0, 1.0, 1.0),
                               fixed_opacity=1.0)
    return {"means3D": means.float(), "scales": scales.float(), "rotations": None,
            "opacities": None, "colors_precomp": colors.float(), "shs": None,
            "cov3D_precomp": None,
            "settings": settings}


def general_scene(n: int = 100_000, size: int = 512, seed: int = 0):
    """n anisotropic SH-3 Gaussians with random opacities filling the view."""
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=g) - 0.5) * torch.tensor([3.0, 3.0, 3.0])
    scales = torch.exp(torch.randn(n, 3, generator=g) * 0.5 - 4.0)
    quats = torch.randn(n, 4, generator=g)
    quats = quats / quats.norm(dim=1, keepdim=True)
    opac = torch.rand(n, 1, generator=g)
    shs = torch.randn(n, 16, 3, generator=g) * 0.3
    settings = settings_from_K(look_at((0.0, 0.0, -4.0), (0.0, 0.0, 0.0)),
                               fov_K(size, size, 50.0), size, size, bg=(0.0, 0.0, 0.0),
                               sh_degree=3)
    return {"means3D": means, "scales": scales, "rotations": quats, "opacities": opac,
            "colors_precomp": None, "shs": shs, "cov3D_precomp": None, "settings": settings}


# --- Trained-avatar scenes (bench/fps.py's avatar animation, bench/train_time.py) ---------

CACHE = Path(__file__).resolve().parent / "results" / "cache"  # gitignored


def demo_model_config(quick: bool = False):
    """The DEMO model options of gavatar_cl/demo.py (QUICK's toy with ``quick``)."""
    from gavatar_cl.app.demo import DEMO, QUICK
    from gavatar_cl.avatar.model import AvatarConfig

    s = QUICK if quick else DEMO
    return AvatarConfig(**{k: s[k] for k in ("query_res", "feat_channels", "feat_res",
                                             "mlp_width", "mlp_depth", "mlp_skip",
                                             "encoder_width")})


def cached_subject(cfg, cache: Path = CACHE, prefix: str = "subject") -> Path:
    """The synthetic subject of ``cfg`` (a gavatar_cl.data.synth.SynthConfig), generated
    once into ``cache`` under a name keyed by its options, and reused."""
    import hashlib
    import json
    import shutil

    from gavatar_cl.data.synth import SynthError, generate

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
    from gavatar_cl.data.synth import SynthConfig

    return cached_subject(SynthConfig(size=size, n_train=n_train, n_test=n_test,
                                      n_novel_pose=0, n_novel_view=0, supersample=1,
                                      texture_size=min(1024, 2 * size)), cache)


def short_run(out: Path, data: Path, *, image_size: int, quick: bool = False,
              backend: str = "opencl", stage1_epochs: int = 1, stage2_epochs: int = 1) -> dict:
    """Train a short run (DEMO model options, a few epochs of stage 1 then of stage 2) into
    the fresh folder ``out``; returns both stages' summaries. Its quality is poor: it is for
    timing (speed does not depend on how well the avatar is trained)."""
    import shutil

    from gavatar_cl.train.stage1 import TrainConfig, train_stage1
    from gavatar_cl.train.stage2 import Stage2Config, train_stage2

    if out.exists():
        shutil.rmtree(out)
    s1 = train_stage1(data, out, TrainConfig(epochs=stage1_epochs, image_size=image_size,
                                             backend=backend, ckpt_every=0),
                      demo_model_config(quick), progress=False)
    s2 = train_stage2(out, Stage2Config(epochs=stage2_epochs, ckpt_every=0), progress=False)
    return {"stage1": s1, "stage2": s2}
