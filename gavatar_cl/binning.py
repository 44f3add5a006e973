"""What tile binning hands to the blend: the sorted intersection lists of one image."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Binning:
    """Per-intersection and per-tile lists (int32 CPU tensors).

    gid[m]          Gaussian of the j-th intersection, sorted by (tile, depth)
    ranges[T, 2]    [start, end) of each tile's run in ``gid``
    slots[m]        emission slot of the j-th sorted intersection
    slot_offset[N]  first slot of each Gaussian; its slots are contiguous, ``tiles[g]`` long
    tiles[N]        tiles touched per Gaussian (0 = culled)
    """

    gid: torch.Tensor
    ranges: torch.Tensor
    slots: torch.Tensor
    slot_offset: torch.Tensor
    tiles: torch.Tensor

    @property
    def num_intersections(self) -> int:
        return int(self.gid.shape[0])


def count_intersections(tiles: torch.Tensor, limit: int) -> int:
    """Total tile intersections, refused with a clear error beyond ``limit``."""
    m = int(tiles.detach().numpy().sum(dtype=np.int64))  # numpy: see checks.py
    if m > limit:
        raise RuntimeError(
            f"the scene makes {m} tile intersections, more than max_intersections={limit} "
            "(huge or very many Gaussians covering the image). Lower the image size or the "
            "Gaussians' scales, or raise max_intersections if memory allows "
            "(about 40 bytes per intersection)."
        )
    return m
