"""Motions: the procedural ones of the synthetic subject, and the loaders that drive a
trained avatar with a motion name or a pose file.

Procedural motions are joint rotations of a :class:`BodyModel`.

Poses follow the body model's convention (:meth:`BodyModel.pose`): axis-angle rotations
local to each joint, about axes aligned with the world at rest. Rotations are built from
rest-pose directions ("swing this bone from direction a towards direction b"), so the
motions read the same on any body whose joints are named like Anny's (Z up, facing -Y).

Every motion returns ``[N, J, 3]`` float64 axis-angle poses. Root translation is left to
the caller (:func:`ground` puts the lowest vertex on the floor).

:func:`load_motion` (the procedural novel-pose motions, static poses, or a pose file in the
subject layout, ``body_parms.npz`` / ``smpl_parms.pth``; a pose file made for another
skeleton -- SMPL, SMPL+H, SMPL-X, AMASS, estimators' output, Anny -- is retargeted onto the
avatar's body by :mod:`gavatar_cl.body.retarget`) returns ``(pose [N, J, 3] float32
axis-angle, trans [N, 3] float32)`` for the avatar's body model, or raises
:class:`MotionError` naming what is wrong.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import torch

from gavatar_cl.body import load_anny, retarget
from gavatar_cl.body.model import BodyModel
from gavatar_cl.data.smpl_params import ROTATION_KEYS, read_arrays, read_parameters

#: Novel-pose motions, in the order they are played by default.
NOVEL_MOTIONS = ("walk", "arm_raise", "squat", "kick")

_UP = np.array([0.0, 0.0, 1.0])
_FWD = np.array([0.0, -1.0, 0.0])  # Anny faces -Y
_BACK = -_FWD


class Rig:
    """Joint lookup and "swing a bone towards a direction" rotations for one body."""

    def __init__(self, body: BodyModel):
        if body.up_axis != "z":
            raise ValueError(f"the synthetic motions are written for a Z-up body (Anny), "
                             f"{body.name} is {body.up_axis}-up")
        self.body = body
        self.index = {n: i for i, n in enumerate(body.joint_names)}
        self.joints = body.rest_joints.double().numpy()
        self.parents = body.parents
        self.children: dict[int, int] = {}
        for j, p in enumerate(body.parents):
            self.children.setdefault(p, j)  # first child: the bone's direction

    def j(self, name: str) -> int:
        try:
            return self.index[name]
        except KeyError:
            raise ValueError(f"{self.body.name} has no joint {name!r} needed by the synthetic "
                             f"motions") from None

    def bone_dir(self, name: str, tip: str | None = None) -> np.ndarray:
        """Unit rest direction from joint ``name`` to ``tip`` (default: its first child)."""
        a = self.j(name)
        b = self.j(tip) if tip else self.children[a]
        d = self.joints[b] - self.joints[a]
        return d / np.linalg.norm(d)

    @staticmethod
    def swing(a: np.ndarray, b: np.ndarray, angle) -> np.ndarray:
        """Axis-angle [..., 3] turning direction ``a`` towards ``b`` by ``angle`` (radians)."""
        axis = np.cross(a, b)
        axis = axis / np.linalg.norm(axis)
        return np.asarray(angle, np.float64)[..., None] * axis

    def zeros(self, n: int) -> np.ndarray:
        return np.zeros((n, self.body.num_joints, 3))

    # -- building blocks ---------------------------------------------------------------------
    def arm_limb(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        return (self.bone_dir(f"upperarm01.{side}", f"lowerarm01.{side}"),
                self.bone_dir(f"lowerarm01.{side}", f"wrist.{side}"))

    def add_arm(self, pose, side, raise_=0.0, forward=0.0, elbow=0.0) -> None:
        """Raise the arm towards up, swing it forward (negative: back), bend the elbow."""
        upper, fore = self.arm_limb(side)
        pose[:, self.j(f"upperarm01.{side}")] += (self.swing(upper, _UP, raise_)
                                                   + self.swing(upper, _FWD, forward))
        pose[:, self.j(f"lowerarm01.{side}")] += self.swing(fore, _FWD, elbow)

    def add_leg(self, pose, side, hip=0.0, knee=0.0, ankle=0.0, spread=0.0) -> None:
        """Hip flexion (thigh forward), knee flexion (shin back), ankle (toes up), spread."""
        down = -_UP
        out = np.array([1.0 if side == "L" else -1.0, 0.0, 0.0])
        pose[:, self.j(f"upperleg01.{side}")] += (self.swing(down, _FWD, hip)
                                                   + self.swing(down, out, spread))
        pose[:, self.j(f"lowerleg01.{side}")] += self.swing(down, _BACK, knee)
        pose[:, self.j(f"foot.{side}")] += self.swing(_FWD, _UP, ankle)

    def add_spine(self, pose, lean=0.0, twist=0.0) -> None:
        """Lean the trunk forward (spread over the spine joints) and twist it about Z."""
        names = ("spine05", "spine04", "spine03", "spine02", "spine01")
        for n in names:
            pose[:, self.j(n)] += (self.swing(_UP, _FWD, np.asarray(lean) / len(names))
                                   + np.asarray(twist)[..., None] / len(names) * _UP)

    def add_yaw(self, pose, yaw) -> None:
        """Turn the whole body about the vertical axis (the root's rotation)."""
        pose[:, self.j("root")] += np.asarray(yaw, np.float64)[..., None] * _UP


def _times(n: int) -> np.ndarray:
    """Frame times in (0, 1), at the middle of each of n equal steps: even one frame shows
    a motion's peak, and back-to-back motions do not repeat their rest frames."""
    return (np.arange(n) + 0.5) / max(n, 1)


def _bump(t: np.ndarray) -> np.ndarray:
    """0 -> 1 -> 0 over t in [0, 1], smooth at both ends (motions start and end at rest)."""
    return np.sin(np.pi * np.clip(t, 0, 1)) ** 2


# -- the training sequence -------------------------------------------------------------------
def turn_in_place(rig: Rig, n: int, n_turn: int, rng: np.random.Generator) -> np.ndarray:
    """People-Snapshot-like: one full turn every ``n_turn`` frames in an A-pose, with small
    arm and leg motion (random phases and periods from ``rng``)."""
    t = np.arange(n, dtype=np.float64)
    pose = rig.zeros(n)
    rig.add_yaw(pose, 2 * math.pi * t / n_turn)
    ph = rng.uniform(0, 2 * math.pi, size=8)
    per = rng.uniform(18, 34, size=8)

    def osc(k, amp_deg, mean_deg=0.0):
        return np.radians(mean_deg + amp_deg * np.sin(2 * math.pi * t / per[k] + ph[k]))

    for s, k in (("L", 0), ("R", 2)):
        rig.add_arm(pose, s, raise_=osc(k, 7.0, 2.0), forward=osc(k + 1, 5.0),
                    elbow=osc(k + 1, 6.0, 10.0))
    for s, k in (("L", 4), ("R", 5)):
        rig.add_leg(pose, s, hip=osc(k, 3.0), knee=osc(k, 3.0, 3.0), spread=osc(k + 2, 2.0))
    rig.add_spine(pose, lean=osc(7, 2.0))
    return pose


#: The exercises of :func:`turn_and_exercise`, one repetition each, cycled in this order.
EXERCISES = ("stride", "squat", "arm_raise", "leg_swing", "curl", "squat", "stride",
             "knee_lift", "arm_raise")
#: Frames of one repetition (the segments are this long, give or take a fifth).
EXERCISE_FRAMES = 10


def turn_and_exercise(rig: Rig, n: int, n_turn: int, rng: np.random.Generator) -> np.ndarray:
    """The hard subject's training sequence: :func:`turn_in_place`'s turn, doing exercises
    that bend the hips, knees, shoulders and elbows over the range of the novel poses
    (strides, squats, arm raises, leg swings, elbow curls, knee lifts), one repetition per
    segment of about :data:`EXERCISE_FRAMES` frames, alternating sides; the first round at
    full depth (a little beyond the novel poses' bends), later ones at a random 60..100 %,
    so that the novel poses are interpolations of bends seen in training, not copies.
    The pose-dependent clothing (skirt, wrinkles) then has something to show: in the
    A-pose turn the knees and elbows barely bend."""
    pose = turn_in_place(rig, n, n_turn, rng)
    start = 0
    k = 0
    done: list[str] = []
    while start < n:
        m = int(rng.integers(EXERCISE_FRAMES * 4 // 5, EXERCISE_FRAMES * 6 // 5 + 1))
        seg = slice(start, min(start + m, n))
        t = (np.arange(seg.stop - seg.start) + 0.5) / m
        amp = rng.uniform(0.6, 1.0) if k >= len(EXERCISES) else 1.0  # each peak once
        kind = EXERCISES[k % len(EXERCISES)]
        side = ("L", "R")[done.count(kind) % 2]  # one-sided exercises alternate sides
        other = "R" if side == "L" else "L"
        part = rig.zeros(len(t))
        _exercise(rig, kind, part, t, amp, side, other)
        done.append(kind)
        pose[seg] += part
        start += m
        k += 1
    return pose


def _exercise(rig: Rig, kind: str, pose: np.ndarray, t: np.ndarray, amp: float, side: str,
              other: str) -> None:
    """Add one repetition of exercise ``kind`` over times ``t`` in (0, 1) to ``pose``."""
    d = amp * _bump(t)  # 0 -> amp -> 0: the repetition starts and ends at the A-pose
    r = np.radians
    if kind == "stride":  # one stride cycle in place, arms swinging against the legs
        ph = 2 * math.pi * t
        env = _bump(t) ** 0.25
        for s, sign in ((side, 1.0), (other, -1.0)):
            swing = sign * np.sin(ph)
            rig.add_leg(pose, s, hip=amp * env * r(30) * swing,
                        knee=amp * env * r(45) * np.clip(-sign * np.cos(ph), 0, None) ** 1.5)
            rig.add_arm(pose, s, forward=-amp * env * r(30) * swing,
                        elbow=amp * env * r(30))
    elif kind == "squat":
        for s in ("L", "R"):
            rig.add_leg(pose, s, hip=r(95) * d, knee=r(125) * d, ankle=-r(25) * d,
                        spread=r(12) * d)
            rig.add_arm(pose, s, forward=r(60) * d, elbow=r(50) * d)
        rig.add_spine(pose, lean=r(25) * d)
    elif kind == "arm_raise":  # one arm high, the other to the side
        rig.add_arm(pose, side, raise_=r(140) * d, elbow=r(20) * d)
        rig.add_arm(pose, other, raise_=r(70) * d, forward=r(20) * d, elbow=r(60) * d)
    elif kind == "leg_swing":  # a straight leg forward (the kick's extension)
        rig.add_leg(pose, side, hip=r(90) * d, knee=r(15) * d)
        rig.add_leg(pose, other, knee=r(10) * d)
        rig.add_arm(pose, side, raise_=r(30) * d, forward=-r(20) * d)
        rig.add_spine(pose, lean=-r(8) * d)
    elif kind == "curl":  # elbow curls with a small knee bend
        rig.add_arm(pose, side, forward=r(25) * d, elbow=r(120) * d)
        rig.add_arm(pose, other, forward=r(10) * d, elbow=r(90) * d)
        for s in ("L", "R"):
            rig.add_leg(pose, s, hip=r(20) * d, knee=r(40) * d)
    elif kind == "knee_lift":  # the kick's chamber: thigh up, knee bent
        rig.add_leg(pose, side, hip=r(85) * d, knee=r(100) * d)
        rig.add_leg(pose, other, knee=r(12) * d)
        for s in ("L", "R"):
            rig.add_arm(pose, s, raise_=r(25) * d, forward=r(20) * d, elbow=r(50) * d)
    else:
        raise ValueError(f"unknown exercise {kind!r}; known: {sorted(set(EXERCISES))}")


def a_pose(rig: Rig, n: int = 1) -> np.ndarray:
    """The mean pose of :func:`turn_in_place`, facing the camera (the novel-view pose)."""
    pose = rig.zeros(n)
    for s in ("L", "R"):
        rig.add_arm(pose, s, raise_=np.radians(2.0), elbow=np.radians(10.0))
        rig.add_leg(pose, s, knee=np.radians(3.0))
    return pose


# -- novel poses -----------------------------------------------------------------------------
def walk(rig: Rig, n: int) -> np.ndarray:
    """Walking in place: two strides with opposite arm swing."""
    ph = 2 * math.pi * 2 * np.arange(n) / n
    env = _bump(_times(n)) ** 0.25  # eases in and out of the stride
    pose = a_pose(rig, n)
    for s, sign in (("L", 1.0), ("R", -1.0)):
        swing = sign * np.sin(ph)
        rig.add_leg(pose, s, hip=env * np.radians(28) * swing,
                    knee=env * np.radians(30) * np.clip(-sign * np.cos(ph), 0, None) ** 1.5
                    + env * np.radians(8))
        rig.add_arm(pose, s, forward=-env * np.radians(25) * swing, elbow=env * np.radians(15))
    return pose


def arm_raise(rig: Rig, n: int) -> np.ndarray:
    """Both arms up over the head (left first), then back down."""
    t = _times(n)
    pose = a_pose(rig, n)
    rig.add_arm(pose, "L", raise_=np.radians(125) * _bump(t * 1.25), elbow=-np.radians(8))
    rig.add_arm(pose, "R", raise_=np.radians(125) * _bump(t * 1.25 - 0.25),
                elbow=-np.radians(8))
    return pose


def squat(rig: Rig, n: int) -> np.ndarray:
    """A deep squat with the arms forward for balance."""
    d = _bump(_times(n))
    pose = a_pose(rig, n)
    for s in ("L", "R"):
        rig.add_leg(pose, s, hip=np.radians(85) * d, knee=np.radians(110) * d,
                    ankle=-np.radians(25) * d, spread=np.radians(10) * d)
        rig.add_arm(pose, s, forward=np.radians(75) * d, raise_=-np.radians(10) * d)
    rig.add_spine(pose, lean=np.radians(25) * d)
    return pose


def kick(rig: Rig, n: int) -> np.ndarray:
    """A front kick with the right leg: chamber, extend, return."""
    t = _times(n)
    pose = a_pose(rig, n)
    lift = _bump(t)
    bend = _bump(t * 2) + _bump(t * 2 - 1)  # knee bent going up and coming down
    rig.add_leg(pose, "R", hip=np.radians(80) * lift, knee=np.radians(80) * bend)
    rig.add_leg(pose, "L", knee=np.radians(8) * lift)
    for s in ("L", "R"):
        rig.add_arm(pose, s, raise_=np.radians(25) * lift, forward=np.radians(20) * lift,
                    elbow=np.radians(40) * lift)
    rig.add_spine(pose, lean=-np.radians(8) * lift)
    return pose


_MOTIONS = {"walk": walk, "arm_raise": arm_raise, "squat": squat, "kick": kick}


def novel_poses(rig: Rig, n: int, motions=NOVEL_MOTIONS, yaw_deg: float = -25.0) -> np.ndarray:
    """``n`` frames playing ``motions`` one after another (frames split as evenly as
    possible), turned by ``yaw_deg`` so that limbs moving forward are seen."""
    unknown = [m for m in motions if m not in _MOTIONS]
    if unknown or not motions:
        raise ValueError(f"unknown motions {unknown}; known: {sorted(_MOTIONS)}")
    counts = [n // len(motions) + (i < n % len(motions)) for i in range(len(motions))]
    parts = [_MOTIONS[m](rig, c) for m, c in zip(motions, counts, strict=True) if c]
    pose = np.concatenate(parts) if parts else rig.zeros(0)
    rig.add_yaw(pose, np.full(len(pose), np.radians(yaw_deg)))
    return pose


def rest_floor(body: BodyModel) -> float:
    """Lowest point of the rest template along the up axis: the floor height the synthetic
    subjects stand on (``floor_height`` in ``metadata.json``)."""
    return float(body.vertices[:, "xyz".index(body.up_axis)].min())


def ground(body: BodyModel, pose: torch.Tensor, floor: float,
           chunk: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """(translation [N, 3], posed vertices [N, V, 3]) putting each frame's lowest vertex on
    ``floor`` (height along Z), so feet stay on the ground in squats and kicks."""
    verts = []
    for i in range(0, pose.shape[0], chunk):
        verts.append(body.pose(pose[i:i + chunk], backend="torch").vertices)
    v = torch.cat(verts) if verts else torch.zeros(0, body.num_vertices, 3, dtype=body.dtype)
    trans = torch.zeros(v.shape[0], 3, dtype=v.dtype)
    trans[:, 2] = floor - v[..., 2].amin(1)
    return trans, v + trans[:, None]


# -- driving a trained avatar ----------------------------------------------------------------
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
MOTION_NAMES = (*NOVEL_MOTIONS, "novel_pose", *STATIC_POSES)
POSE_SUFFIXES = (".npz", ".pth", ".pt")


class MotionError(ValueError):
    """A motion that cannot drive this avatar (unknown name, bad or mismatched pose file)."""


def is_motion_name(spec: str | os.PathLike) -> bool:
    """True for a built-in motion name (as opposed to a pose file)."""
    return isinstance(spec, str) and spec in MOTION_NAMES


def motion_label(spec: str | os.PathLike) -> str:
    """The name outputs are filed under: the motion's name, or the pose file's stem."""
    return spec if is_motion_name(spec) else Path(spec).stem


def reference_placement(subject) -> tuple[np.ndarray, np.ndarray]:
    """(root rotation [3] axis-angle, translation [3]) of the subject's first training frame:
    where a retargeted motion starts, so the avatar stands as its camera saw it."""
    sp = subject["train" if "train" in subject.splits else next(iter(subject.splits))]
    return np.asarray(sp.body_pose[0, 0]), np.asarray(sp.trans[0])


def load_motion(spec: str | os.PathLike, body: BodyModel, n_frames: int | None = None, *,
                floor: float | None = None, static_frames: int | None = None,
                reference: tuple[np.ndarray, np.ndarray] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """(pose [N, J, 3] float32, trans [N, 3] float32) of a motion for ``body``.

    Args:
        spec: a motion name -- ``walk``, ``arm_raise``, ``squat``, ``kick`` (as in the
            novel-pose split: turned 25 degrees so forward motion shows), ``novel_pose``
            (the four in turn), ``apose`` or ``rest`` (a static pose); made on Anny and
            retargeted for an SMPL-family body -- or the path of a pose file: ``.npz`` or
            ``.pth``/``.pt`` (a ``torch.save`` dict) with ``body_pose`` [N, 3 J] or
            [N, J, 3] and ``trans`` [N, 3], or a motion of another skeleton (SMPL 72,
            SMPL+H 156, SMPL-X 165 numbers a frame, Anny's 104 joints; named as
            GaussianAvatar, AMASS (``poses``/``trans``) or an estimator
            (``global_orient``/``body_pose``/``transl``) names them), retargeted
            (:mod:`gavatar_cl.body.retarget`).
        body: the avatar's body model (a procedural motion needs a Z-up, Anny-like rig).
        n_frames: frames to make (named motions: per motion, ``novel_pose`` splits them
            over its four; default 48 each), or the first ``n_frames`` of a file (default:
            all of them).
        floor: height of the floor along the up axis; procedural motions are grounded on
            it (lowest vertex on the floor each frame). Default:
            :func:`rest_floor`.
        static_frames: frames of a static pose when ``n_frames`` is None (default 1).
        reference: (root rotation, translation) a retargeted pose file starts at
            (:func:`reference_placement`; default the body's rest placement).
    Raises:
        MotionError: unknown name, unreadable file, missing key, wrong shape or joint
            count, NaN/Inf, or a body the procedural motions are not written for.
    """
    if n_frames is not None and (not isinstance(n_frames, int) or n_frames < 1):
        raise MotionError(f"the number of frames must be a positive integer, got {n_frames!r}")
    if is_motion_name(spec):
        return _named(str(spec), body, n_frames, floor, static_frames, reference)
    path = Path(spec)
    if path.suffix.lower() not in POSE_SUFFIXES:
        raise MotionError(f"{spec}: neither a motion ({', '.join(MOTION_NAMES)}) nor a pose "
                          f"file ({', '.join(POSE_SUFFIXES)})")
    return load_pose_file(path, body, n_frames, reference=reference)


def _named(name: str, body: BodyModel, n_frames, floor, static_frames, reference=None):
    try:
        rig = Rig(body)
    except ValueError as exc:  # not an Anny-like rig (SMPL is y-up): retarget Anny's motion
        return _named_retargeted(name, body, n_frames, static_frames, reference, exc)
    try:
        if name in STATIC_POSES:
            n = n_frames or static_frames or DEFAULT_STATIC_FRAMES
            pose = a_pose(rig, n) if name == "apose" else rig.zeros(n)
        elif name == "novel_pose":
            per = n_frames or DEFAULT_MOTION_FRAMES
            pose = novel_poses(rig, per * len(NOVEL_MOTIONS))
        else:
            pose = novel_poses(rig, n_frames or DEFAULT_MOTION_FRAMES, (name,))
    except ValueError as exc:  # e.g. a Y-up SMPL body, or a joint the rig needs is missing
        raise MotionError(f"motion {name!r} cannot drive the {body.name} body: {exc}; give a "
                          f"pose file instead") from None
    # float32 like the stored truth of the synthetic splits; ground in the body's dtype.
    pose32 = torch.as_tensor(pose, dtype=torch.float32)
    trans, _ = ground(body, pose32.to(body.dtype),
                      rest_floor(body) if floor is None else float(floor))
    return pose32.contiguous(), trans.float().contiguous()


def _named_retargeted(name: str, body: BodyModel, n_frames, static_frames, reference, why):
    """A named motion for a body the procedural motions are not written for (SMPL, SMPL-X):
    made on Anny and retargeted; ``rest`` is the body's own rest pose at the reference."""
    try:
        target = retarget.skeleton_of(body)
    except retarget.RetargetError:
        raise MotionError(f"motion {name!r} cannot drive the {body.name} body: {why}; give a "
                          f"pose file instead") from None
    ref_root, ref_trans = (np.zeros(3), np.zeros(3)) if reference is None else reference
    if name == "rest":
        n = n_frames or static_frames or DEFAULT_STATIC_FRAMES
        pose = torch.zeros(n, body.num_joints, 3)
        pose[:, 0] = torch.as_tensor(np.asarray(ref_root), dtype=torch.float32)
        trans = torch.as_tensor(np.asarray(ref_trans), dtype=torch.float32).expand(n, 3)
        return pose.contiguous(), trans.contiguous()
    anny = load_anny(shape_space=False)
    pose, trans = _named(name, anny, n_frames, None, static_frames)
    pose, trans = retarget.retarget(retarget.skeleton_of(anny), target, pose, trans,
                                    reference_root=ref_root, reference_trans=ref_trans)
    return pose.contiguous(), trans.contiguous()


def _read(path: Path) -> dict:
    if not path.is_file():
        raise MotionError(f"{path}: no such pose file")
    try:
        return read_arrays(path)
    except ValueError as exc:
        raise MotionError(str(exc)) from None


def _is_foreign(d: dict, body: BodyModel) -> bool:
    """True for a pose file made for another skeleton than ``body``'s, or named as another
    tool names SMPL parameters (AMASS, estimators): :mod:`~gavatar_cl.body.retarget` maps it."""
    if "body_pose" in d and "trans" in d and "global_orient" not in d:
        shape = np.shape(d["body_pose"])
        j = shape[1] // 3 if len(shape) == 2 and shape[1] % 3 == 0 else \
            shape[1] if len(shape) == 3 and shape[2] == 3 else None
        return j != body.num_joints and j in retarget.known_joint_counts()
    return any(k in d for k, _ in ROTATION_KEYS)


def load_pose_file(path: str | os.PathLike, body: BodyModel, n_frames: int | None = None, *,
                   reference: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(pose [N, J, 3], trans [N, 3]) float32 from a pose file (see :func:`load_motion`)."""
    path = Path(path)
    d = _read(path)
    if _is_foreign(d, body):  # another skeleton's motion: retarget it
        try:
            p = read_parameters(d, str(path))
            if n_frames is not None and n_frames > len(p):
                raise MotionError(f"{path}: {n_frames} frames asked for, the file has {len(p)}")
            src = retarget.source_skeleton(p.pose.shape[1], avatar=body)
            pose, trans = retarget.retarget(
                src, retarget.skeleton_of(body), torch.from_numpy(p.pose[:n_frames]),
                torch.from_numpy(p.trans[:n_frames]),
                **({} if reference is None else dict(reference_root=reference[0],
                                                    reference_trans=reference[1])))
        except ValueError as exc:
            raise MotionError(f"{path}: {exc}" if str(path) not in str(exc) else str(exc)) \
                from None
        return pose.contiguous(), trans.contiguous()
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
