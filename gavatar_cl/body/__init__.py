"""Body models: the :class:`BodyModel` abstraction, forward kinematics, SMPL/SMPL-X loaders,
the free default body Anny, and UV-space sampling.

Submodules: ``model`` (BodyModel, posing), ``kinematics`` (rotations, FK), ``weights``
(dense <-> sparse skinning weights), ``smpl`` (SMPL/SMPL+H/SMPL-X files), ``anny`` (Anny
conversion and cache), ``uv`` (UV rasterisation, samples, posed position maps). The
``anny`` package itself is imported only on a cache miss of ``load_anny``.
"""

from gavatar_cl.body.anny import load_anny
from gavatar_cl.body.kinematics import (
    FKResult,
    as_rotation_matrices,
    axis_angle_to_matrix,
    forward_kinematics,
    matrix_to_axis_angle,
    rotation_6d_to_matrix,
)
from gavatar_cl.body.model import BodyModel, PosedBody
from gavatar_cl.body.smpl import SMPLFileError, load_smpl
from gavatar_cl.body.uv import UVSamples, posed_position_map, rasterize_uv, sample_uv
from gavatar_cl.body.weights import dense_to_sparse, sparse_to_dense

__all__ = [
    "BodyModel", "PosedBody", "FKResult", "UVSamples", "SMPLFileError",
    "as_rotation_matrices", "axis_angle_to_matrix", "rotation_6d_to_matrix",
    "matrix_to_axis_angle", "forward_kinematics", "load_smpl", "load_anny",
    "dense_to_sparse", "sparse_to_dense", "rasterize_uv", "sample_uv", "posed_position_map",
]
