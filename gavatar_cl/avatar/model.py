"""GaussianAvatar's model, body-model agnostic.

One Gaussian per valid texel of the body's UV map at the query resolution. A learnable
feature tensor in UV space, smoothed by three 5x5 convolutions (``conv_kernel``), is
sampled at each texel; with the texel's UV coordinate it goes through a pointwise MLP whose
heads give a position offset, a scale and an RGB colour. By default, as in the paper, the
scale is isotropic, the opacity fixed at 1 and the rotation the identity; ``anisotropic``
adds three scales and a rotation, ``learn_opacity`` an opacity head. The offset canonical
points are skinned with the texel's interpolated LBS weights by ``G_posed @
inv(G_canonical)`` and rendered by our rasterizer. Per-frame pose and translation
embeddings (motion refinement) start at the data's values. Stage 2 adds
:class:`PoseEncoder` over the posed body's UV position map, whose output is added to the
feature tensor.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from gavatar_cl import backend as _backend
from gavatar_cl.avatar.fused import conv2d, conv_relu, point_mlp, resolve_precision
from gavatar_cl.avatar.pose_encoder import PoseEncoder
from gavatar_cl.body import kinematics
from gavatar_cl.body.model import BodyModel
from gavatar_cl.body.uv import sample_uv
from gavatar_cl.camera import settings_from_K
from gavatar_cl.rendering import rasterize_gaussians


@dataclasses.dataclass
class AvatarConfig:
    """Model options (stored in the run folder, so a run is rebuilt exactly)."""

    query_res: int = 128  #: UV query resolution: one Gaussian per valid texel
    feat_channels: int = 64  #: C of the feature tensor
    feat_res: int = 128  #: R of the feature tensor [C, R, R] and of the pose map
    mlp_width: int = 128
    mlp_depth: int = 8
    mlp_skip: int = 5  #: layer that receives the input again (ignored when >= depth)
    #: side of the three smoothing convolutions' kernels (the paper: 5; odd)
    conv_kernel: int = 5
    offset_scale: float = 0.02  #: the paper's x0.02 on the offset head
    #: the scale head's sigmoid spans (scale_min_texels, scale_max_texels) texel spacings of
    #: the query map. The floor keeps the surface closed: below the render's pixel size a
    #: splat's size is invisible (the rasterizer's low-pass dilates it), so nothing but the
    #: scale regulariser acts on it and it shrinks to a point, leaving holes when the avatar
    #: is rendered larger than it was trained.
    scale_min_texels: float = 0.25
    scale_max_texels: float = 2.0
    #: refine per-frame poses in stage 1; None: decided by the data (off for ground truth)
    motion_refinement: bool | None = None
    #: motion refinement also fits a correction shared by neighbouring training frames,
    #: piecewise linear in the frame index with a knot every ``motion_knots`` frames (0:
    #: per-frame corrections only). A monocular estimate's error drifts slowly over the
    #: video, and a frame's own embedding moves once an epoch, a knot by every frame
    #: beside it: the drift is fitted in a few dozen epochs (the training split must be
    #: in video order, as every layout stores it).
    motion_knots: int = 0
    anisotropic: bool = False  #: three scales and a rotation per Gaussian (paper: one scale)
    learn_opacity: bool = False  #: an opacity head (paper: opacity 1)
    encoder_width: int = 16  #: stage 2's UNet channels at full resolution
    encoder_depth: int = 3  #: its down-sampling levels
    #: the decoder's and pose encoder's products: "float32", "bfloat16" (oneDNN's bf16 math
    #: mode: float32 tensors, bf16-rounded inputs to each product, float32 sums; faster
    #: on CPUs with AMX units) or "auto" (bfloat16 on such a CPU, else float32). The
    #: rasterizer, skinning and losses are float32 whatever this says.
    network_precision: str = "auto"


class Decoded(NamedTuple):
    """Per-Gaussian attributes; the leading dimension is 1 when they are pose-independent
    (stage 1) and the batch otherwise (stage 2)."""

    offsets: torch.Tensor  #: [B', M, 3] canonical position offsets (already x offset_scale)
    scales: torch.Tensor  #: [B', M, 1] isotropic or [B', M, 3] scales (metres)
    colors: torch.Tensor  #: [B', M, 3] RGB in (0, 1)
    rotations: torch.Tensor | None  #: [B', M, 4] canonical unit quaternions (w, x, y, z)
    opacities: torch.Tensor | None  #: [B', M, 1] in (0, 1); None: fixed at 1
    pose_features: torch.Tensor | None  #: [B, C, R, R] the encoder's output (stage 2)


class Posed(NamedTuple):
    """Gaussians of a batch of poses, in world space."""

    means: torch.Tensor  #: [B, M, 3]
    rotations: torch.Tensor | None  #: [B, M, 4] (anisotropic only)
    decoded: Decoded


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

    def forward(self, x: torch.Tensor, bf16: bool = False) -> torch.Tensor:
        """``x`` [..., d_in] -> [..., d_out] (``bf16``: products in bfloat16 math)."""
        lead = x.shape[:-1]
        # as rows of one matrix: a linear layer's backward on [B, M, C] copies its
        # activations and gradients (bench/train_ab.py); on [B M, C] it does not
        x = x.reshape(-1, x.shape[-1])
        return point_mlp(x, self.layers, self.head, self.skip, bf16).view(*lead, -1)


def _bilinear_taps(uv: torch.Tensor, res: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The fixed bilinear taps of ``F.grid_sample(..., align_corners=False)`` (zero padding)
    at texel coordinates ``uv`` [M, 2] in a [R, R] map: (flat pixel index [M, T], weight
    [M, T]). T is 1 when every point falls on a pixel centre (the query map at the feature
    map's resolution, the default and the demo's), so sampling is a plain gather; else 4."""
    u, v = uv[:, 0].double(), uv[:, 1].double()
    x, y = u * res - 0.5, (1 - v) * res - 0.5  # pixel coordinates; row 0 is v = 1
    x0, y0 = x.floor(), y.floor()
    wx, wy = x - x0, y - y0
    idx, wts = [], []
    for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)):
        xi, yi = x0 + dx, y0 + dy
        w = (wx if dx else 1 - wx) * (wy if dy else 1 - wy)
        inside = (xi >= 0) & (xi < res) & (yi >= 0) & (yi < res)
        idx.append((yi.clamp(0, res - 1) * res + xi.clamp(0, res - 1)).long())
        wts.append(torch.where(inside, w, torch.zeros_like(w)))
    idx, wts = torch.stack(idx, 1), torch.stack(wts, 1).float()
    if bool((wts[:, 0] == 1).all()):
        return idx[:, :1].contiguous(), wts[:, :1].contiguous()
    return idx, wts


def _texel_area_spacing(points: torch.Tensor, body: BodyModel, verts: torch.Tensor) -> float:
    """Mean spacing (metres) between the query Gaussians: sqrt(surface area / count)."""
    f = body.faces.long()
    a = torch.linalg.cross(verts[f[:, 1]] - verts[f[:, 0]], verts[f[:, 2]] - verts[f[:, 0]])
    area = float(a.norm(dim=-1).sum() / 2)
    return math.sqrt(area / max(1, points.shape[0]))


class AvatarModel(nn.Module):
    """GaussianAvatar for one body model and one training sequence.

    Args:
        body: the body model (needs a UV layout).
        config: model options.
        train_pose: [N, J, 3] axis-angle per training frame (initial pose embeddings).
        train_trans: [N, 3] translation per training frame.

    ``use_pose_encoder`` (False after construction) switches stage 2 on: the decoder then
    sees ``features + encoder(position map)`` of each frame's pose.
    """

    def __init__(self, body: BodyModel, config: AvatarConfig, train_pose: torch.Tensor,
                 train_trans: torch.Tensor, train_expression: torch.Tensor | None = None):
        super().__init__()
        self.body = body.to(torch.float32)
        self.config = config
        self.use_pose_encoder = False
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
        # decode()'s sampling of the feature map at the texels: fixed taps, derived (not
        # saved: checkpoints stay as they were)
        tap_idx, tap_w = _bilinear_taps(uv, config.feat_res)
        self.register_buffer("tap_index", tap_idx, persistent=False)
        self.register_buffer("tap_weight", tap_w, persistent=False)
        self.spacing = _texel_area_spacing(s.points, b, can_verts)
        # SMPL-X expressions: each texel moves with the expression blend shapes at its
        # surface point, so a frame's expression reaches the Gaussians.
        self.has_expression = "expr_dirs" in b.extras and train_expression is not None
        if self.has_expression:
            e = min(int(train_expression.shape[1]), int(b.extras["expr_dirs"].shape[-1]))
            dirs = b.extras["expr_dirs"][..., :e].float()
            tri = b.faces[s.face]
            self.register_buffer("texel_expr_dirs", (dirs[tri] * s.bary.float()[
                ..., None, None]).sum(1).contiguous())  # [M, 3, E]
            self.register_buffer("train_expression", train_expression[:, :e].float())
        # The pose map's texels: which face and barycentric point each valid texel samples.
        r = config.feat_res
        m = sample_uv(b, r)
        self.register_buffer("map_tri", b.faces[m.face].long())
        self.register_buffer("map_bary", m.bary.float())
        self.register_buffer("map_index", (m.texels[:, 0] * r + m.texels[:, 1]).long())
        #: the network's products in bfloat16 math (``network_precision`` on this machine)
        self.network_bf16 = resolve_precision(config.network_precision) == "bfloat16"
        c = config.feat_channels
        k = config.conv_kernel
        if k < 1 or k % 2 == 0:
            raise ValueError(f"conv_kernel: must be a positive odd number, got {k}")
        self.features = nn.Parameter(torch.randn(1, c, r, r) * 0.01)
        self.convs = nn.Sequential(
            nn.Conv2d(c, c, k, padding=k // 2), nn.ReLU(),
            nn.Conv2d(c, c, k, padding=k // 2), nn.ReLU(),
            nn.Conv2d(c, c, k, padding=k // 2))
        self.heads = {"offset": 3, "scale": 3 if config.anisotropic else 1, "color": 3}
        if config.anisotropic:
            self.heads["rotation"] = 4
        if config.learn_opacity:
            self.heads["opacity"] = 1
        self.mlp = PointMLP(c + 2, config.mlp_width, config.mlp_depth, config.mlp_skip,
                            sum(self.heads.values()))
        self.pose_encoder = PoseEncoder(c, config.encoder_width, config.encoder_depth)
        # Sparse embeddings, so that an optimizer (SparseAdam) moves only the frames of the
        # batch: dense Adam would keep moving every other frame's pose on stale momentum.
        n, j = train_pose.shape[0], b.num_joints
        self.pose_embed = nn.Embedding(n, j * 3, sparse=True)
        self.trans_embed = nn.Embedding(n, 3, sparse=True)
        with torch.no_grad():
            self.pose_embed.weight.copy_(train_pose.float().reshape(n, j * 3))
            self.trans_embed.weight.copy_(train_trans.float())
        if config.motion_knots < 0:
            raise ValueError(f"motion_knots: must be >= 0, got {config.motion_knots}")
        if config.motion_knots:  # zero corrections: the stored poses until refined
            k = -(-(n - 1) // config.motion_knots) + 1
            self.pose_knots = nn.Embedding(k, j * 3, sparse=True)
            self.trans_knots = nn.Embedding(k, 3, sparse=True)
            nn.init.zeros_(self.pose_knots.weight)
            nn.init.zeros_(self.trans_knots.weight)
        for p in self.motion_parameters():
            p.requires_grad_(bool(config.motion_refinement))

    @property
    def num_gaussians(self) -> int:
        return int(self.canonical_points.shape[0])

    def network_parameters(self) -> list[nn.Parameter]:
        """The decoder's parameters (convolutions and MLP)."""
        return list(self.convs.parameters()) + list(self.mlp.parameters())

    def frame_expression(self, frames) -> torch.Tensor | None:
        """[B, E] expressions of training frames (SMPL-X with expressions), else None."""
        if not self.has_expression:
            return None
        return self.train_expression[torch.as_tensor(frames, dtype=torch.long)]

    def motion_parameters(self) -> list[nn.Parameter]:
        """What motion refinement optimises: the per-frame pose and translation embeddings
        (and the knots of ``motion_knots``), all sparse."""
        out = [self.pose_embed.weight, self.trans_embed.weight]
        if self.config.motion_knots:
            out += [self.pose_knots.weight, self.trans_knots.weight]
        return out

    @torch.no_grad()
    def center_motion(self, pose: torch.Tensor, trans: torch.Tensor,
                      rotations: bool = True) -> None:
        """Shift the refined corrections so that their mean over the training frames is
        zero: ``frame_pose`` minus the given (estimated) ``pose`` [N, J, 3] and ``trans``
        [N, 3] then averages to zero. A correction shared by every frame is what a change
        of the avatar itself would do (a constant depth offset what a change of size does,
        a constant joint offset what a change of the canonical shape does), so the images
        cannot pin it and it drifts with the avatar; an estimator's error averages out over
        a video. ``rotations=False``: the translations only (a joint's mean rotation error
        is then left for the images to correct)."""
        n = self.pose_embed.num_embeddings
        p, t = self.frame_pose(torch.arange(n))
        dp = (p.reshape(n, -1) - pose.reshape(n, -1)).mean(0)
        dt = (t - trans).mean(0)
        # a shift of every knot shifts every frame's correction by as much (the
        # interpolation weights sum to one); the per-frame embeddings take the rest
        if rotations:
            self.pose_embed.weight -= dp
        self.trans_embed.weight -= dt

    def frame_pose(self, frames) -> tuple[torch.Tensor, torch.Tensor]:
        """(pose [B, J, 3], trans [B, 3]) of training frames: the (refined) embeddings,
        plus the knots' interpolated correction with ``motion_knots``."""
        frames = torch.as_tensor(frames, dtype=torch.long)
        pose, trans = self.pose_embed(frames), self.trans_embed(frames)
        step = self.config.motion_knots
        if step:
            k0 = torch.div(frames, step, rounding_mode="floor")
            w1 = ((frames - k0 * step).float() / step)[:, None]
            k1 = (k0 + 1).clamp(max=self.pose_knots.num_embeddings - 1)
            pose = pose + (1 - w1) * self.pose_knots(k0) + w1 * self.pose_knots(k1)
            trans = trans + (1 - w1) * self.trans_knots(k0) + w1 * self.trans_knots(k1)
        return pose.view(len(frames), -1, 3), trans

    def pose_maps(self, pose: torch.Tensor) -> torch.Tensor:
        """Posed UV position maps [B, 3, R, R] of poses [B, J, 3]: the posed body surface at
        each texel, without the root translation (where the body stands is not its pose);
        zero off the UV islands."""
        b = self.body
        rot = kinematics.axis_angle_to_matrix(pose.float())
        verts = b.pose(rot, backend="torch").vertices  # [B, V, 3]
        pts = (verts[:, self.map_tri] * self.map_bary[None, :, :, None]).sum(2)
        r = self.config.feat_res
        out = pts.new_zeros(pts.shape[0], r * r, 3).index_copy(1, self.map_index, pts)
        return out.view(-1, r, r, 3).permute(0, 3, 1, 2).contiguous()

    def sample_features(self, feat: torch.Tensor) -> torch.Tensor:
        """[B, C, R, R] feature maps sampled bilinearly at the texels: [B, M, C]. The same
        values as ``F.grid_sample(feat, texel grid, align_corners=False)`` (bitwise when
        the taps are pixel centres), as a gather of fixed taps."""
        b, c, r, _ = feat.shape
        rows = feat.permute(0, 2, 3, 1).reshape(b, r * r, c)  # a view when channels-last
        # index_select: its backward (index_add_) is deterministic on CPU; advanced
        # indexing's (index_put_ with accumulate) is not, and a resumed run must repeat
        if self.tap_index.shape[1] == 1:
            return rows.index_select(1, self.tap_index[:, 0])
        taps = rows.index_select(1, self.tap_index.flatten()).view(b, *self.tap_index.shape, c)
        return (taps * self.tap_weight[None, :, :, None]).sum(2)

    def decode(self, warmup: bool = False, pose_maps: torch.Tensor | None = None) -> Decoded:
        """Per-Gaussian attributes. ``warmup`` fixes the scale at one texel spacing (the
        head is still evaluated, so the graph has the same shape). ``pose_maps``
        [B, 3, R, R] (stage 2) adds the pose encoder's features."""
        # channels-last: the convolutions run faster so (bench/train_ab.py), and the texels'
        # feature vectors are then rows of the map, gathered without a transpose
        cl = torch.channels_last
        bf16 = self.network_bf16
        pose_feat = None
        feat = self.features.contiguous(memory_format=cl)
        if pose_maps is not None:
            pose_feat = self.pose_encoder(pose_maps.contiguous(memory_format=cl), bf16=bf16)
            feat = feat + pose_feat
        for conv in self.convs[:-1:2]:  # (conv, ReLU) pairs, then the last conv
            feat = conv_relu(feat, conv, bf16)
        feat = conv2d(feat, self.convs[-1], bf16)
        f = self.sample_features(feat)  # [B', M, C]
        uv = self.texel_uv[None].expand(f.shape[0], -1, -1)
        out = self.mlp(torch.cat([f, uv], -1), bf16=bf16)
        parts = dict(zip(self.heads, out.split(list(self.heads.values()), -1), strict=True))
        offsets = parts["offset"] * self.config.offset_scale
        lo = self.config.scale_min_texels * self.spacing
        hi = self.config.scale_max_texels * self.spacing
        scales = lo + torch.sigmoid(parts["scale"]) * (hi - lo)
        if warmup:
            scales = scales * 0 + self.spacing
        colors = torch.sigmoid(parts["color"])
        rot = None
        if "rotation" in parts:  # identity at a zero output, so training starts isotropic-like
            q = parts["rotation"] + parts["rotation"].new_tensor([1.0, 0, 0, 0])
            rot = F.normalize(q, dim=-1)
        opac = torch.sigmoid(parts["opacity"]) if "opacity" in parts else None
        return Decoded(offsets, scales, colors, rot, opac, pose_feat)

    def joint_transforms(self, pose: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
        """[B, J, 4, 4] canonical -> posed transforms ``G_posed @ inv(G_canonical)``."""
        rot = kinematics.axis_angle_to_matrix(pose)
        fk = kinematics.forward_kinematics(rot, self.body.rest_joints, self.body.parents, trans)
        return fk.transforms @ self.inv_canonical

    def posed(self, pose: torch.Tensor, trans: torch.Tensor, *, backend: str | None = None,
              warmup: bool = False, pose_maps: torch.Tensor | None = None,
              decoded: Decoded | None = None, timings: dict | None = None,
              expression: torch.Tensor | None = None) -> Posed:
        """The avatar's Gaussians in poses [B, J, 3] with translations [B, 3].

        In stage 2 the position maps of ``pose`` are computed unless given. ``decoded``:
        stage 1's pose-independent :meth:`decode` output, computed once and reused for
        every frame of an animation (the network then costs nothing per frame).
        ``expression`` [B, E]: SMPL-X expression coefficients (ignored for other bodies)."""
        t0 = time.perf_counter()
        if decoded is not None:
            if self.use_pose_encoder:
                raise ValueError("`decoded` can be reused only in stage 1: stage 2's "
                                 "attributes depend on the pose")
            dec = decoded
        else:
            if self.use_pose_encoder and pose_maps is None:
                with torch.no_grad():
                    pose_maps = self.pose_maps(pose)
            dec = self.decode(warmup, pose_maps if self.use_pose_encoder else None)
        t1 = time.perf_counter()
        tf = self.joint_transforms(pose.float(), trans.float())
        pts = self.canonical_points + dec.offsets  # [B', M, 3]
        if expression is not None and self.has_expression:
            e = self.texel_expr_dirs.shape[-1]
            pts = pts + torch.einsum("mce,be->bmc", self.texel_expr_dirs,
                                     expression[:, :e].to(pts.dtype))
        lbs = _backend.stages(backend).lbs
        means, rots = [], []
        for i in range(pts.shape[0]):  # stage 2: each frame its own canonical points
            sel = tf if pts.shape[0] == 1 else tf[i:i + 1]
            r = None if dec.rotations is None else dec.rotations[min(i, len(dec.rotations) - 1)]
            out = lbs(pts[i], self.weights_idx, self.skin_weights, sel, rotations=r)
            if dec.rotations is None:
                means.append(out)
            else:
                means.append(out[0])
                rots.append(out[1])
        t2 = time.perf_counter()
        if timings is not None:
            timings.update(network=t1 - t0, skinning=t2 - t1)
        return Posed(torch.cat(means), torch.cat(rots) if rots else None, dec)

    def render(self, frames: torch.Tensor | None, K: torch.Tensor, extrinsics: torch.Tensor,
               width: int, height: int, *, pose: torch.Tensor | None = None,
               trans: torch.Tensor | None = None, backend: str | None = None,
               warmup: bool = False, bg=(1.0, 1.0, 1.0),
               pose_maps: torch.Tensor | None = None,
               decoded: Decoded | None = None,
               expression: torch.Tensor | None = None) -> Rendered:
        """Render frames: training frames by index (``frames``, using the pose embeddings) or
        any poses (``pose`` [B, J, 3], ``trans`` [B, 3]).

        Args:
            K: [3, 3] intrinsics at the render size; extrinsics: [4, 4] or [B, 4, 4].
            backend: "opencl" or "torch" for skinning and rasterization.
            pose_maps: stage 2's position maps of the poses (computed when None).
            decoded: stage 1's cached :meth:`decode` output (see :meth:`posed`).
            expression: [B, E] SMPL-X expressions (training frames: their own).
        """
        if pose is None:
            pose, trans = self.frame_pose(frames)
            if expression is None:
                expression = self.frame_expression(frames)
        timings: dict = {}
        p = self.posed(pose, trans, backend=backend, warmup=warmup, pose_maps=pose_maps,
                       decoded=decoded, timings=timings, expression=expression)
        t2 = time.perf_counter()
        b = p.means.shape[0]
        ext = extrinsics if extrinsics.ndim == 3 else extrinsics[None].expand(b, 4, 4)
        dec = p.decoded
        imgs = []
        for i in range(b):
            j = 0 if dec.colors.shape[0] == 1 else i
            st = settings_from_K(ext[i], K, width, height, bg=bg,
                                 fixed_opacity=None if dec.opacities is not None else 1.0)
            img, _, _ = rasterize_gaussians(
                p.means[i].contiguous(), None,
                None if dec.opacities is None else dec.opacities[j], None, dec.colors[j],
                dec.scales[j], None if p.rotations is None else p.rotations[i], None, st,
                backend=backend)
            imgs.append(img)
        timings["rasterize"] = time.perf_counter() - t2
        # one frame (training's batch): a view, not stack's copy of the image and its grad
        out = imgs[0].unsqueeze(0) if b == 1 else torch.stack(imgs)
        return Rendered(out, dec, timings)
