"""The camera and options of one rasterization, shared by every stage and both backends.

Their checks are :func:`gavatar_cl.checks.check_settings`.
"""

from __future__ import annotations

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
