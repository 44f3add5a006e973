"""GaussianAvatar's stage-1 model, body-model agnostic.

One isotropic Gaussian per valid texel of the body's UV map at the query resolution. A
learnable feature tensor in UV space, smoothed by three 5x5 convolutions, is sampled at each
texel; with the texel's UV coordinate it goes through a pointwise MLP whose heads give a
position offset, one scale and an RGB colour. Opacity is fixed at 1 and rotation is the
identity (as in the paper). The offset canonical points are skinned with the texel's
interpolated LBS weights by ``G_posed @ inv(G_canonical)`` and rendered by our rasterizer.
Per-frame pose and translation embeddings (motion refinement) are initialised from the data.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from gavatar_cl.body import kinematics
from gavatar_cl.body.model import BodyModel
from gavatar_cl.body.uv import sample_uv
from gavatar_cl.camera import settings_from_K
from gavatar_cl.ops.lbs import lbs
from gavatar_cl.rendering import rasterize_gaussians


@dataclasses.dataclass
class AvatarConfig:
    """Model options (stored in the run folder, so a run is rebuilt exactly)."""

    query_res: int = 128  #: UV query resolution: one Gaussian per valid texel
    feat_channels: int = 64  #: C of the feature tensor
    feat_res: int = 128  #: R of the feature tensor [C, R, R]
    mlp_width: int = 128
    mlp_depth: int = 8
    mlp_skip: int = 5  #: layer that receives the input again (ignored when >= depth)
    offset_scale: float = 0.02  #: the paper's x0.02 on the offset head
    #: the scale head's sigmoid spans (0, scale_max_texels) texel spacings of the query map
    scale_max_texels: float = 2.0
    motion_refinement: bool = True


class Decoded(NamedTuple):
    offsets: torch.Tensor  #: [M, 3] canonical position offsets (already x offset_scale)
    scales: torch.Tensor  #: [M, 1] isotropic scales (metres)
    colors: torch.Tensor  #: [M, 3] RGB in (0, 1)


class Rendered(NamedTuple):
    images: torch.Tensor  #: [B, 3, H, W]
    decoded: Decoded
    timings: dict  #: seconds per phase of the forward pass (network, skinning, rasterize)


class PointMLP(nn.Module):
    """Pointwise MLP with one skip connection (input concatenated again at layer ``skip``)."""

    def __init__(self, d_in: int, width: int, depth: int, skip: int, d_out: int):
        super().__init__()
        self.skip = skip if 0 < skip < depth else -1
        layers = []
        for i in range(depth):
            d = d_in if i == 0 else width
            if i == self.skip:
                d += d_in
            layers.append(nn.Linear(d, width))
        self.layers = nn.ModuleList(layers)
        self.head = nn.Linear(width, d_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for i, layer in enumerate(self.layers):
            if i == self.skip:
                h = torch.cat([h, x], -1)
            h = F.relu(layer(h))
        return self.head(h)


def _texel_area_spacing(points: torch.Tensor, body: BodyModel, verts: torch.Tensor) -> float:
    """Mean spacing (metres) between the query Gaussians: sqrt(surface area / count)."""
    f = body.faces.long()
    a = torch.linalg.cross(verts[f[:, 1]] - verts[f[:, 0]], verts[f[:, 2]] - verts[f[:, 0]])
    area = float(a.norm(dim=-1).sum() / 2)
    return math.sqrt(area / max(1, points.shape[0]))


class AvatarModel(nn.Module):
    """Stage-1 GaussianAvatar for one body model and one training sequence.

    Args:
        body: the body model (needs a UV layout).
        config: model options.
        train_pose: [N, J, 3] axis-angle per training frame (initial pose embeddings).
        train_trans: [N, 3] translation per training frame.
    """

    def __init__(self, body: BodyModel, config: AvatarConfig, train_pose: torch.Tensor,
                 train_trans: torch.Tensor):
        super().__init__()
        self.body = body.to(torch.float32)
        self.config = config
        b = self.body
        # Canonical pose: the body's named canonical pose; points sampled on that mesh.
        can_rot = kinematics.axis_angle_to_matrix(b.canonical_pose[None])
        can = b.pose(can_rot, backend="torch")
        can_verts = can.vertices[0]
        s = sample_uv(b, config.query_res, vertices=can_verts)
        self.register_buffer("canonical_points", s.points.float().contiguous())
        self.register_buffer("weights_idx", s.weights_idx.to(torch.int32).contiguous())
        self.register_buffer("skin_weights", s.weights.float().contiguous())
        self.register_buffer("inv_canonical", torch.linalg.inv(can.transforms[0]).float())
        h, w = s.resolution
        uv = torch.stack(((s.texels[:, 1].float() + 0.5) / w,
                          1 - (s.texels[:, 0].float() + 0.5) / h), -1)
        self.register_buffer("texel_uv", uv)
        self.spacing = _texel_area_spacing(s.points, b, can_verts)
        c, r = config.feat_channels, config.feat_res
        self.features = nn.Parameter(torch.randn(1, c, r, r) * 0.01)
        self.convs = nn.Sequential(
            nn.Conv2d(c, c, 5, padding=2), nn.ReLU(),
            nn.Conv2d(c, c, 5, padding=2), nn.ReLU(),
            nn.Conv2d(c, c, 5, padding=2))
        self.mlp = PointMLP(c + 2, config.mlp_width, config.mlp_depth, config.mlp_skip, 7)
        # Sparse embeddings, so that an optimizer (SparseAdam) moves only the frames of the
        # batch: dense Adam would keep moving every other frame's pose on stale momentum.
        n, j = train_pose.shape[0], b.num_joints
        self.pose_embed = nn.Embedding(n, j * 3, sparse=True)
        self.trans_embed = nn.Embedding(n, 3, sparse=True)
        with torch.no_grad():
            self.pose_embed.weight.copy_(train_pose.float().reshape(n, j * 3))
            self.trans_embed.weight.copy_(train_trans.float())
        self.pose_embed.weight.requires_grad_(config.motion_refinement)
        self.trans_embed.weight.requires_grad_(config.motion_refinement)

    @property
    def num_gaussians(self) -> int:
        return int(self.canonical_points.shape[0])

    def network_parameters(self) -> list[nn.Parameter]:
        return list(self.convs.parameters()) + list(self.mlp.parameters())

    def decode(self, warmup: bool = False) -> Decoded:
        """Per-Gaussian offsets, scales and colours. ``warmup`` fixes the scale at one texel
        spacing (the scale head is still evaluated, so the graph has the same shape)."""
        feat = self.convs(self.features)
        # grid_sample's y runs down the rows, and v = 1 is row 0.
        u, v = self.texel_uv[:, 0], self.texel_uv[:, 1]
        grid = torch.stack((u * 2 - 1, (1 - v) * 2 - 1), -1).view(1, 1, -1, 2)
        f = F.grid_sample(feat, grid, mode="bilinear", align_corners=False)[0, :, 0].T
        out = self.mlp(torch.cat([f, self.texel_uv], -1))
        offsets = out[:, :3] * self.config.offset_scale
        smax = self.config.scale_max_texels * self.spacing
        scales = torch.sigmoid(out[:, 3:4]) * smax
        if warmup:
            scales = scales * 0 + self.spacing
        colors = torch.sigmoid(out[:, 4:7])
        return Decoded(offsets, scales, colors)

    def joint_transforms(self, pose: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
        """[B, J, 4, 4] canonical -> posed transforms ``G_posed @ inv(G_canonical)``."""
        rot = kinematics.axis_angle_to_matrix(pose)
        fk = kinematics.forward_kinematics(rot, self.body.rest_joints, self.body.parents, trans)
        return fk.transforms @ self.inv_canonical

    def render(self, frames: torch.Tensor | None, K: torch.Tensor, extrinsics: torch.Tensor,
               width: int, height: int, *, pose: torch.Tensor | None = None,
               trans: torch.Tensor | None = None, backend: str | None = None,
               warmup: bool = False, bg=(1.0, 1.0, 1.0)) -> Rendered:
        """Render frames: training frames by index (``frames``, using the pose embeddings) or
        any poses (``pose`` [B, J, 3], ``trans`` [B, 3]).

        Args:
            K: [3, 3] intrinsics at the render size; extrinsics: [4, 4] or [B, 4, 4].
            backend: "opencl" or "torch" for skinning and rasterization.
        """
        import time

        t0 = time.perf_counter()
        dec = self.decode(warmup)
        t1 = time.perf_counter()
        if pose is None:
            frames = torch.as_tensor(frames, dtype=torch.long)
            pose = self.pose_embed(frames).view(len(frames), -1, 3)
            trans = self.trans_embed(frames)
        tf = self.joint_transforms(pose.float(), trans.float())
        pts = self.canonical_points + dec.offsets
        posed = lbs(pts, self.weights_idx, self.skin_weights, tf, backend=backend)
        t2 = time.perf_counter()
        ext = extrinsics if extrinsics.ndim == 3 else extrinsics[None].expand(len(posed), 4, 4)
        imgs = []
        for i in range(posed.shape[0]):
            st = settings_from_K(ext[i], K, width, height, bg=bg, fixed_opacity=1.0)
            img, _, _ = rasterize_gaussians(posed[i].contiguous(), None, None, None,
                                            dec.colors, dec.scales, None, None, st,
                                            backend=backend)
            imgs.append(img)
        t3 = time.perf_counter()
        return Rendered(torch.stack(imgs), dec,
                        {"network": t1 - t0, "skinning": t2 - t1, "rasterize": t3 - t2})
