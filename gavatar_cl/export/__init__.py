"""Export a trained avatar: its Gaussians as a 3D Gaussian Splatting PLY (:mod:`~.ply`)."""

from gavatar_cl.export.avatar import CANONICAL, avatar_gaussians, export_run
from gavatar_cl.export.ply import (
    OPAQUE_LOGIT,
    SH_C0,
    PlyError,
    decode_gaussians,
    gaussians_to_vertices,
    property_names,
    read_ply,
    write_ply,
)

__all__ = ["CANONICAL", "OPAQUE_LOGIT", "SH_C0", "PlyError", "avatar_gaussians",
           "decode_gaussians", "export_run", "gaussians_to_vertices", "property_names",
           "read_ply", "write_ply"]
