"""The camera and options of one rasterization, shared by every stage and both backends."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from gavatar_cl.constants import TILE

SORT_MODES = ("depth_first", "key64")


@dataclass(frozen=True)
class RasterSettings:
    """graphdeco's ``GaussianRasterizationSettings`` plus our options.

    ``viewmatrix``/``projmatrix`` are 4x4 in row-vector form (``[p, 1] @ M``), as graphdeco.
    ``exact_alpha_grad``: False (default) is graphdeco's backward, which ignores the 0.99 cap
    on alpha; True gives the exact gradient (zero where alpha was capped), as gsplat.
    ``sort_mode``: "depth_first" (depth sort of visible Gaussians, then a stable sort of
    tile ids) or "key64" (graphdeco's 64-bit tile|depth keys); identical results.
    ``max_intersections``: refuse scenes whose tile intersections exceed this (memory).
    """

    image_height: int
    image_width: int
    tanfovx: float
    tanfovy: float
    bg: torch.Tensor
    scale_modifier: float
    viewmatrix: torch.Tensor
    projmatrix: torch.Tensor
    sh_degree: int
    campos: torch.Tensor
    exact_alpha_grad: bool = False
    sort_mode: str = "depth_first"
    max_intersections: int = 1 << 27
    fixed_opacity: float | None = field(default=None)

    @property
    def focal_x(self) -> float:
        return self.image_width / (2.0 * self.tanfovx)

    @property
    def focal_y(self) -> float:
        return self.image_height / (2.0 * self.tanfovy)

    @property
    def grid(self) -> tuple[int, int]:
        return (-(-self.image_width // TILE), -(-self.image_height // TILE))

    @property
    def num_tiles(self) -> int:
        gx, gy = self.grid
        return gx * gy

    @property
    def tile_bits(self) -> int:
        """Bits a tile id needs: only these are sorted."""
        return max(self.num_tiles - 1, 0).bit_length()


def check_settings(s: RasterSettings) -> None:
    """Raise ValueError naming the field that is wrong."""
    for name in ("image_height", "image_width"):
        v = getattr(s, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1 or v > 32768:
            raise ValueError(f"raster_settings.{name} must be an int in [1, 32768], got {v!r}")
    for name in ("tanfovx", "tanfovy", "scale_modifier"):
        v = float(getattr(s, name))
        if not math.isfinite(v) or v <= 0:
            raise ValueError(f"raster_settings.{name} must be finite and > 0, got {v!r}")
    if not isinstance(s.sh_degree, int) or not 0 <= s.sh_degree <= 3:
        raise ValueError(f"raster_settings.sh_degree must be 0..3, got {s.sh_degree!r}")
    for name, shape in (("viewmatrix", (4, 4)), ("projmatrix", (4, 4)), ("bg", (3,)),
                        ("campos", (3,))):
        t = getattr(s, name)
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape:
            got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise ValueError(f"raster_settings.{name} must be a tensor of shape {shape}, got {got}")
        if not torch.isfinite(t).all():
            raise ValueError(f"raster_settings.{name} contains NaN or Inf")
    if s.sort_mode not in SORT_MODES:
        raise ValueError(
            f"raster_settings.sort_mode must be one of {SORT_MODES}, got {s.sort_mode!r}")
    if not isinstance(s.max_intersections, int) or not 0 < s.max_intersections < 2 ** 31:
        # binning and blending index intersections with int32
        raise ValueError("raster_settings.max_intersections must be an int in [1, 2**31 - 1], "
                         f"got {s.max_intersections!r}")
    if s.fixed_opacity is not None and not 0.0 <= float(s.fixed_opacity) <= 1.0:
        raise ValueError(f"fixed_opacity must be in [0, 1], got {s.fixed_opacity!r}")
