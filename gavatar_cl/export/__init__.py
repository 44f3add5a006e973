"""The 3D Gaussian Splatting PLY format (:mod:`~.ply`) and a trained avatar's Gaussians as
its arrays (:mod:`~.avatar`)."""

from gavatar_cl.export.avatar import avatar_gaussians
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

__all__ = ["OPAQUE_LOGIT", "SH_C0", "PlyError", "avatar_gaussians", "decode_gaussians",
           "gaussians_to_vertices", "property_names", "read_ply", "write_ply"]
