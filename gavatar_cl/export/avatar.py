"""A trained avatar's Gaussians, posed in one frame of a motion or canonical, as a 3DGS PLY."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from gavatar_cl.export.ply import write_ply

CANONICAL = "canonical"


@torch.no_grad()
def avatar_gaussians(model, pose: torch.Tensor | None = None, trans: torch.Tensor | None = None,
                     *, backend: str | None = None) -> dict[str, np.ndarray]:
    """The avatar's Gaussians as numpy float32 arrays: ``means`` [M, 3], ``colors`` [M, 3],
    ``scales`` [M, 1|3], ``rotations`` [M, 4] or None (identity), ``opacities`` [M, 1] or
    None (fixed 1).

    ``pose`` [1, J, 3] / ``trans`` [1, 3]: skinned into that pose (world space, as rendered);
    None: in the canonical space the offsets are learnt in (stage 2 decodes with the
    position map of the canonical pose)."""
    if pose is None:
        maps = None
        if getattr(model, "use_pose_encoder", False):
            maps = model.pose_maps(model.body.canonical_pose[None].float())
        dec = model.decode(pose_maps=maps)
        means, rots = model.canonical_points + dec.offsets[0], dec.rotations
        rots = None if rots is None else rots[0]
    else:
        if pose.shape[0] != 1:
            raise ValueError(f"export one frame at a time, got a batch of {pose.shape[0]}")
        p = model.posed(pose, trans, backend=backend)
        dec = p.decoded
        means, rots = p.means[0], None if p.rotations is None else p.rotations[0]

    def np32(t):
        return None if t is None else t.detach().float().cpu().numpy()

    return {"means": np32(means), "colors": np32(dec.colors[0]), "scales": np32(dec.scales[0]),
            "rotations": np32(rots),
            "opacities": None if dec.opacities is None else np32(dec.opacities[0])}


def export_run(run: str | os.PathLike, out: str | os.PathLike,
               motion: str | os.PathLike = CANONICAL, frame: int = 0, *,
               n_frames: int | None = None, sh_degree: int = 3, backend: str | None = None,
               stage: int | None = None, data: str | os.PathLike | None = None) -> dict:
    """Write a run's avatar in frame ``frame`` of ``motion`` (or canonical) to a PLY.

    Args:
        motion: "canonical", a motion name or a pose file
            (:func:`gavatar_cl.animate.load_motion`; ``n_frames`` as there).
        frame: the frame of the motion.
        sh_degree: 3 (45 zero ``f_rest``, what graphdeco's loader and SIBR expect) or 0.
    Returns {"path", "gaussians", "motion", "frame", "stage"}.
    Raises:
        MotionError: a bad motion or a frame outside it.
        TrainingError: the run cannot be loaded.
    """
    from gavatar_cl import backend as _backend
    from gavatar_cl.animate.motion import MotionError, load_motion
    from gavatar_cl.train import load_run

    model, cfg, subject = load_run(run, data=data, stage=stage)
    be = _backend.resolve(backend or cfg.get("backend"))
    if str(motion) == CANONICAL:
        g = avatar_gaussians(model, backend=be)
    else:
        if not isinstance(frame, int) or frame < 0:
            raise MotionError(f"frame must be an integer >= 0, got {frame!r}")
        pose, trans = load_motion(motion, model.body, n_frames,
                                  floor=subject.metadata.get("floor_height"))
        if frame >= pose.shape[0]:
            raise MotionError(f"{motion}: frame {frame} asked for, the motion has "
                              f"{pose.shape[0]} frames (0..{pose.shape[0] - 1})")
        g = avatar_gaussians(model, pose[frame:frame + 1], trans[frame:frame + 1], backend=be)
    n = write_ply(out, g["means"], g["colors"], g["scales"], g["rotations"], g["opacities"],
                  sh_degree=sh_degree)
    return {"path": str(Path(out)), "gaussians": n, "motion": str(motion),
            "frame": None if str(motion) == CANONICAL else frame, "stage": cfg["stage"]}
