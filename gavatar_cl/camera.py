"""Cameras: graphdeco's matrices from a pose and a field of view, or from intrinsics K."""

from __future__ import annotations

import math

import torch

from gavatar_cl.settings import RasterSettings


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> torch.Tensor:
    """World-to-camera 4x4 (column-vector form, OpenCV axes: x right, y down, z forward);
    ``up`` is the world direction that appears up in the image."""
    eye, target, up = (torch.as_tensor(v, dtype=torch.float64) for v in (eye, target, up))
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    if x.norm() < 1e-12:
        raise ValueError("look_at: up is parallel to the viewing direction")
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    R = torch.stack([x, y, z])
    M = torch.eye(4, dtype=torch.float64)
    M[:3, :3] = R
    M[:3, 3] = -R @ eye
    return M


def intrinsics_projection(K: torch.Tensor, width: int, height: int, znear: float = 0.01,
                          zfar: float = 100.0) -> torch.Tensor:
    """Column-vector projection whose ndc2pix lands on ``fx x/z + cx - 0.5``.

    K follows OpenCV/gsplat (pixel centres at +0.5); graphdeco's pixels have centres at
    integers, hence the half-pixel shift. A centred K gives graphdeco's getProjectionMatrix.
    """
    K = torch.as_tensor(K, dtype=torch.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = torch.zeros(4, 4, dtype=torch.float64)
    P[0, 0] = 2 * fx / width
    P[0, 2] = 2 * cx / width - 1
    P[1, 1] = 2 * fy / height
    P[1, 2] = 2 * cy / height - 1
    P[2, 2] = zfar / (zfar - znear)
    P[2, 3] = -(zfar * znear) / (zfar - znear)
    P[3, 2] = 1.0
    return P


def settings_from_K(world2cam: torch.Tensor, K: torch.Tensor, width: int, height: int, *,
                    bg=(0.0, 0.0, 0.0), sh_degree: int = 0, scale_modifier: float = 1.0,
                    **options) -> RasterSettings:
    """RasterSettings for a world-to-camera matrix (column-vector form) and intrinsics K."""
    W2C = torch.as_tensor(world2cam, dtype=torch.float64)
    K = torch.as_tensor(K, dtype=torch.float64)
    if tuple(W2C.shape) != (4, 4):
        raise ValueError(f"viewmat must be 4x4, got {list(W2C.shape)}")
    if tuple(K.shape) != (3, 3):
        raise ValueError(f"K must be 3x3, got {list(K.shape)}")
    if not (torch.isfinite(W2C).all() and torch.isfinite(K).all()):
        raise ValueError("viewmat and K must be finite")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError("K must have positive focal lengths")
    view = W2C.T.contiguous()
    proj = view @ intrinsics_projection(K, width, height).T
    campos = torch.linalg.inv(W2C)[:3, 3]
    return RasterSettings(
        image_height=int(height), image_width=int(width),
        tanfovx=float(width / (2 * K[0, 0])), tanfovy=float(height / (2 * K[1, 1])),
        bg=torch.as_tensor(bg, dtype=torch.float32), scale_modifier=float(scale_modifier),
        viewmatrix=view.float(), projmatrix=proj.float(), sh_degree=int(sh_degree),
        campos=campos.float(), **options)


def fov_K(width: int, height: int, fovx_deg: float, fovy_deg: float | None = None) -> torch.Tensor:
    """A centred K for horizontal (and vertical) fields of view in degrees."""
    fx = width / (2 * math.tan(math.radians(fovx_deg) / 2))
    fy = fx if fovy_deg is None else height / (2 * math.tan(math.radians(fovy_deg) / 2))
    return torch.tensor([[fx, 0, width / 2], [0, fy, height / 2], [0, 0, 1]], dtype=torch.float64)
