"""Stage 2's pose encoder: a small UNet from a posed UV position map to pose features.

Its output has the feature tensor's shape and is added to it, which is what makes the
avatar's appearance depend on the pose (cloth wrinkles, and on our synthetic subject the
shading of a light fixed in the world as the body turns).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from gavatar_cl.avatar.fused import conv2d


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1), nn.LeakyReLU(0.2),
                         nn.Conv2d(c_out, c_out, 3, padding=1), nn.LeakyReLU(0.2))


class PoseEncoder(nn.Module):
    """UNet: ``depth`` down-sampling levels of ``width * 2**level`` channels with skips.

    Args:
        out_channels: channels of the feature tensor it is added to.
        width: channels at full resolution.
        depth: down-sampling steps (the map side must divide by ``2**depth``).
    Input [B, 3, R, R] position maps (metres, zero off the UV islands); output [B, C, R, R].
    The last layer starts near zero (``init_std``), so stage 2 begins at stage 1's avatar;
    not at exactly zero: that would leave every inner layer without a gradient until the
    last one had grown, and Adam, whose steps are normalised by the gradients seen so far,
    would then move them all at full rate at once (measured: the pose features blew up to
    ~500 within 40 iterations of the learning-rate ramp's end).
    """

    def __init__(self, out_channels: int, width: int = 16, depth: int = 3,
                 init_std: float = 1e-4):
        super().__init__()
        self.depth = depth
        chans = [width * 2 ** i for i in range(depth + 1)]
        self.down = nn.ModuleList(
            [_block(3 if i == 0 else chans[i - 1], chans[i]) for i in range(depth + 1)])
        self.up = nn.ModuleList(
            [_block(chans[i + 1] + chans[i], chans[i]) for i in reversed(range(depth))])
        self.out = nn.Conv2d(width, out_channels, 1)
        nn.init.normal_(self.out.weight, std=init_std)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        """Pose features of position maps ``x``; ``bf16``: the convolutions' products in
        bfloat16 math (:func:`gavatar_cl.avatar.fused.conv2d`)."""

        def run(block: nn.Sequential, h: torch.Tensor) -> torch.Tensor:
            for layer in block:
                h = conv2d(h, layer, bf16) if isinstance(layer, nn.Conv2d) else layer(h)
            return h

        r = x.shape[-1]
        if x.shape[-2] % 2 ** self.depth or r % 2 ** self.depth:
            raise ValueError(f"position maps of {tuple(x.shape[-2:])} texels: each side must "
                             f"divide by {2 ** self.depth}")
        skips = []
        h = x
        for i, block in enumerate(self.down):
            h = run(block, h if i == 0 else F.avg_pool2d(h, 2))
            skips.append(h)
        for block, skip in zip(self.up, reversed(skips[:-1]), strict=True):
            h = run(block, torch.cat([F.interpolate(h, scale_factor=2.0, mode="bilinear",
                                                    align_corners=False), skip], 1))
        return conv2d(h, self.out, bf16)
