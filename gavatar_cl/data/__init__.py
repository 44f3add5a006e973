"""Subject data: the on-disk layout and its validating loader (:mod:`~.dataset`), the
motions that drive a body (:mod:`~.motions`), and the synthetic default subject
(:mod:`~.synth`, with :mod:`~.texture` and :mod:`~.raycast`, the ray-cast ground-truth
renderer). ``synth`` is imported on demand (it needs Embree via ``embreex``)."""

from gavatar_cl.data.dataset import (
    POSE_FILE,
    SPLITS,
    DatasetError,
    Split,
    Subject,
    frame_name,
    load_subject,
)

__all__ = ["DatasetError", "Split", "Subject", "load_subject", "frame_name", "SPLITS",
           "POSE_FILE"]
