"""A tiny synthetic subject and stage-1 run shared by test_animate.py and test_ply.py.

Made once per test session (memoised here, in pytest's session temporary folder), since
generating the subject and training take most of those tests' time.
"""

from __future__ import annotations

from pathlib import Path

from gavatar_cl.avatar import AvatarConfig
from gavatar_cl.data.synth import SynthConfig, generate
from gavatar_cl.train import TrainConfig, train_stage1

# tests/test_avatar.py's small decoder and UV map (~2.5k Gaussians, ~0.1 s an iteration).
MODEL = dict(query_res=64, feat_channels=16, feat_res=32, mlp_width=32, mlp_depth=3,
             mlp_skip=2)
_CACHE: dict[str, tuple[Path, Path]] = {}


def tiny_run(tmp_path_factory) -> tuple[Path, Path]:
    """(subject folder, stage-1 run folder): 64 px, 6 training frames, 24 iterations --
    enough for the decoder to give a recognisable avatar, not a good one."""
    if "run" not in _CACHE:
        subject = tmp_path_factory.mktemp("anim_subject")
        generate(subject, SynthConfig(size=64, n_train=6, n_test=2, n_novel_pose=0,
                                      n_novel_view=0, supersample=1), progress=False)
        run = tmp_path_factory.mktemp("anim_run")
        train_stage1(subject, run, TrainConfig(epochs=4, backend="opencl",
                                               scale_warmup_iters=0, ckpt_every=0),
                     AvatarConfig(**MODEL), progress=False)
        _CACHE["run"] = (subject, run)
    return _CACHE["run"]
