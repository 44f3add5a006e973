"""Motions to drive a trained avatar: the procedural novel-pose motions, static poses, or a
pose file in the subject layout (``body_parms.npz`` / ``smpl_parms.pth``).

Every loader returns ``(pose [N, J, 3] float32 axis-angle, trans [N, 3] float32)`` for the
avatar's body model, or raises :class:`MotionError` naming what is wrong.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from gavatar_cl.body.model import BodyModel
from gavatar_cl.data import motions
from gavatar_cl.data.dataset import read_pose_file

#: Frames of one procedural motion when none is asked for: ~2 s at 25 fps, enough to read
#: the motion; ``novel_pose`` plays the four motions, so it gets four times as many.
DEFAULT_MOTION_FRAMES = 48
#: Frames of a static pose: one picture, or one full orbit with ``turntable``.
DEFAULT_STATIC_FRAMES = 1
DEFAULT_TURNTABLE_FRAMES = 48
#: Static poses: the A-pose of the training sequence (facing the camera) and the body's
#: rest pose (all joint rotations zero).
STATIC_POSES = ("apose", "rest")
#: Every name :func:`load_motion` takes besides a file.
MOTION_NAMES = (*motions.NOVEL_MOTIONS, "novel_pose", *STATIC_POSES)
POSE_SUFFIXES = (".npz", ".pth", ".pt")


class MotionError(ValueError):
    """A motion that cannot drive this avatar (unknown name, bad or mismatched pose file)."""


def is_motion_name(spec: str | os.PathLike) -> bool:
    """True for a built-in motion name (as opposed to a pose file)."""
    return isinstance(spec, str) and spec in MOTION_NAMES


def motion_label(spec: str | os.PathLike) -> str:
    """The name outputs are filed under: the motion's name, or the pose file's stem."""
    return spec if is_motion_name(spec) else Path(spec).stem


def load_motion(spec: str | os.PathLike, body: BodyModel, n_frames: int | None = None, *,
                floor: float | None = None, static_frames: int | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(pose [N, J, 3] float32, trans [N, 3] float32) of a motion for ``body``.

    Args:
        spec: a motion name -- ``walk``, ``arm_raise``, ``squat``, ``kick`` (as in the
            novel-pose split: turned 25 degrees so forward motion shows), ``novel_pose``
            (the four in turn), ``apose`` or ``rest`` (a static pose) -- or the path of a
            pose file: ``.npz`` or ``.pth``/``.pt`` (a ``torch.save`` dict) with
            ``body_pose`` [N, 3 J] or [N, J, 3] and ``trans`` [N, 3].
        body: the avatar's body model (a procedural motion needs a Z-up, Anny-like rig).
        n_frames: frames to make (named motions: per motion, ``novel_pose`` splits them
            over its four; default 48 each), or the first ``n_frames`` of a file (default:
            all of them).
        floor: height of the floor along the up axis; procedural motions are grounded on
            it (lowest vertex on the floor each frame). Default:
            :func:`gavatar_cl.data.motions.rest_floor`.
        static_frames: frames of a static pose when ``n_frames`` is None (default 1).
    Raises:
        MotionError: unknown name, unreadable file, missing key, wrong shape or joint
            count, NaN/Inf, or a body the procedural motions are not written for.
    """
    if n_frames is not None and (not isinstance(n_frames, int) or n_frames < 1):
        raise MotionError(f"the number of frames must be a positive integer, got {n_frames!r}")
    if is_motion_name(spec):
        return _named(str(spec), body, n_frames, floor, static_frames)
    path = Path(spec)
    if path.suffix.lower() not in POSE_SUFFIXES:
        raise MotionError(f"{spec}: neither a motion ({', '.join(MOTION_NAMES)}) nor a pose "
                          f"file ({', '.join(POSE_SUFFIXES)})")
    return load_pose_file(path, body, n_frames)


def _named(name: str, body: BodyModel, n_frames, floor, static_frames):
    try:
        rig = motions.Rig(body)
        if name in STATIC_POSES:
            n = n_frames or static_frames or DEFAULT_STATIC_FRAMES
            pose = motions.a_pose(rig, n) if name == "apose" else rig.zeros(n)
        elif name == "novel_pose":
            per = n_frames or DEFAULT_MOTION_FRAMES
            pose = motions.novel_poses(rig, per * len(motions.NOVEL_MOTIONS))
        else:
            pose = motions.novel_poses(rig, n_frames or DEFAULT_MOTION_FRAMES, (name,))
    except ValueError as exc:  # e.g. a Y-up SMPL body, or a joint the rig needs is missing
        raise MotionError(f"motion {name!r} cannot drive the {body.name} body: {exc}; give a "
                          f"pose file instead") from None
    # float32 like the stored truth of the synthetic splits; ground in the body's dtype.
    pose32 = torch.as_tensor(pose, dtype=torch.float32)
    trans, _ = motions.ground(body, pose32.to(body.dtype),
                              motions.rest_floor(body) if floor is None else float(floor))
    return pose32.contiguous(), trans.float().contiguous()


def _read(path: Path) -> dict:
    if not path.is_file():
        raise MotionError(f"{path}: no such pose file")
    try:
        return read_pose_file(path)
    except ValueError as exc:
        raise MotionError(str(exc)) from None


def load_pose_file(path: str | os.PathLike, body: BodyModel, n_frames: int | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(pose [N, J, 3], trans [N, 3]) float32 from a pose file (see :func:`load_motion`)."""
    path = Path(path)
    d = _read(path)
    missing = [k for k in ("body_pose", "trans") if k not in d]
    if missing:
        raise MotionError(f"{path}: missing {', '.join(f'`{k}`' for k in missing)} (found "
                          f"keys: {', '.join(sorted(d)) or 'none'}); a pose file holds "
                          f"`body_pose` [N, 3 J] or [N, J, 3] and `trans` [N, 3]")
    j = body.num_joints
    raw_pose = d["body_pose"]
    shape = list(raw_pose.shape)
    if not np.issubdtype(raw_pose.dtype, np.number):
        raise MotionError(f"{path}: `body_pose` must be numeric, got dtype {raw_pose.dtype}")
    if raw_pose.ndim == 2 and raw_pose.shape[1] % 3 == 0:
        pose = raw_pose.reshape(raw_pose.shape[0], -1, 3)
    elif raw_pose.ndim == 3 and raw_pose.shape[2] == 3:
        pose = raw_pose
    else:
        raise MotionError(f"{path}: `body_pose` must be [N, {3 * j}] or [N, {j}, 3] (axis-angle "
                          f"per joint for the avatar's {body.name} body), got {shape}")
    n = pose.shape[0]
    if pose.shape[1] != j:
        raise MotionError(f"{path}: `body_pose` {shape}: poses have {pose.shape[1]} joints, the "
                          f"avatar's body model ({body.name}) has {j} (expected [{n}, {3 * j}] "
                          f"or [{n}, {j}, 3])")
    if n == 0:
        raise MotionError(f"{path}: `body_pose` has no frames")
    trans = d["trans"]
    if not np.issubdtype(trans.dtype, np.number) or trans.shape != (n, 3):
        raise MotionError(f"{path}: `trans` must be [{n}, 3] (one per frame of `body_pose`), "
                          f"got {list(trans.shape)}")
    for key, a in (("body_pose", pose), ("trans", trans)):
        bad = ~np.isfinite(np.asarray(a, np.float64))
        if bad.any():
            frames = np.unique(np.nonzero(bad.reshape(len(a), -1).any(1))[0])
            more = " ..." if len(frames) > 8 else ""
            raise MotionError(f"{path}: `{key}` contains NaN or Inf (frames "
                              f"{', '.join(map(str, frames[:8]))}{more})")
    if n_frames is not None:
        if n_frames > n:
            raise MotionError(f"{path}: {n_frames} frames asked for, the file has {n}")
        pose, trans = pose[:n_frames], trans[:n_frames]
    return (torch.as_tensor(np.ascontiguousarray(pose), dtype=torch.float32),
            torch.as_tensor(np.ascontiguousarray(trans), dtype=torch.float32))
