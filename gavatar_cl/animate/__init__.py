"""Animate a trained avatar: drive it with a motion (:mod:`~.motion`) and render frames
and a video (:mod:`~.render`); the ``gavatar animate`` / ``gavatar export`` commands
(:mod:`~.cli`)."""

from gavatar_cl.animate.motion import (
    MOTION_NAMES,
    STATIC_POSES,
    MotionError,
    load_motion,
    load_pose_file,
)
from gavatar_cl.animate.render import animate_run, orbit_extrinsics, subject_camera

__all__ = ["MOTION_NAMES", "STATIC_POSES", "MotionError", "animate_run", "load_motion",
           "load_pose_file", "orbit_extrinsics", "subject_camera"]
