"""UV-space sampling of a body: texel grids, canonical surface samples, posed position maps.

The UV layout is rasterised in torch (no OpenGL): a texel (row y, column x) of an H x W
grid is valid when its centre, at uv = ((x + 0.5) / W, 1 - (y + 0.5) / H) (row 0 is the top,
v = 1, as in image files of textures), lies in a UV triangle, edges included. Where UV
triangles overlap the lowest face index wins, so the result does not depend on any
rasterisation order. Each valid texel keeps its face and barycentric coordinates, from which
come its canonical surface point, normal and skinning weights (:func:`sample_uv`) and, for
any pose, its posed position (:func:`posed_position_map`, the stage-2 network's input).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from gavatar_cl.body.model import BodyModel
from gavatar_cl.body.weights import merge_sparse

# Candidate (face, texel) pairs tested per chunk: bounds the scratch memory (~100 B each).
_CHUNK_CANDIDATES = 1 << 22
# Texel centres this close outside a triangle (in barycentric units) still count as inside,
# so centres exactly on an edge are not lost to round-off.
_EDGE_EPS = 1e-9


def _resolution(resolution) -> tuple[int, int]:
    if isinstance(resolution, int):
        h = w = resolution
    else:
        try:
            h, w = (int(r) for r in resolution)
        except (TypeError, ValueError):
            raise ValueError(f"`resolution` must be an int or (H, W), got {resolution!r}") from None
    if h < 1 or w < 1 or h * w > (1 << 26):
        raise ValueError(f"`resolution` must be positive and at most 8192x8192, got {(h, w)}")
    return h, w


class UVRaster(NamedTuple):
    """Output of :func:`rasterize_uv`."""

    valid: torch.Tensor  #: [H, W] bool
    face: torch.Tensor  #: [H, W] int64 face index, -1 where invalid
    bary: torch.Tensor  #: [H, W, 3] float64 barycentric coordinates (0 where invalid)


def rasterize_uv(uvs: torch.Tensor, uv_faces: torch.Tensor, resolution) -> UVRaster:
    """Which texels of an H x W grid the UV triangles cover, and where in them."""
    h, w = _resolution(resolution)
    if uvs.ndim != 2 or uvs.shape[1] != 2:
        raise ValueError(f"`uvs` must be [T, 2], got {tuple(uvs.shape)}")
    if uv_faces.ndim != 2 or uv_faces.shape[1] != 3:
        raise ValueError(f"`uv_faces` must be [F, 3], got {tuple(uv_faces.shape)}")
    if not bool(torch.isfinite(uvs).all()):
        raise ValueError("`uvs` contains NaN or Inf")
    nf = uv_faces.shape[0]
    if nf and (int(uv_faces.min()) < 0 or int(uv_faces.max()) >= uvs.shape[0]):
        raise ValueError("`uv_faces` index texture coordinates out of range")
    uv = uvs.double()
    # Texel space: texel (x, y) has its centre at integer (x, y).
    px = torch.stack((uv[:, 0] * w - 0.5, (1 - uv[:, 1]) * h - 0.5), -1)
    tri = px[uv_faces.long()]  # [F, 3, 2]
    lo = tri.amin(1).ceil().long()
    hi = tri.amax(1).floor().long()
    lo[:, 0].clamp_(0, w - 1)
    lo[:, 1].clamp_(0, h - 1)
    hi[:, 0].clamp_(-1, w - 1)
    hi[:, 1].clamp_(-1, h - 1)
    bw = (hi[:, 0] - lo[:, 0] + 1).clamp_min(0)
    bh = (hi[:, 1] - lo[:, 1] + 1).clamp_min(0)
    counts = bw * bh
    best = torch.full((h * w,), nf, dtype=torch.long)
    keep_f, keep_t, keep_b = [], [], []
    start = 0
    csum = counts.cumsum(0)
    while start < nf:
        base = int(csum[start - 1]) if start else 0
        end = int(torch.searchsorted(csum, base + _CHUNK_CANDIDATES, right=True))
        end = max(end, start + 1)
        c = counts[start:end]
        fid = torch.repeat_interleave(torch.arange(start, end), c)
        if fid.numel():
            first = torch.cumsum(c, 0) - c
            li = torch.arange(fid.numel()) - torch.repeat_interleave(first, c)
            fw = bw[fid]
            x = lo[fid, 0] + li % fw
            y = lo[fid, 1] + li // fw
            p0, p1, p2 = tri[fid, 0], tri[fid, 1], tri[fid, 2]
            v0, v1 = p1 - p0, p2 - p0
            qx, qy = x.double() - p0[:, 0], y.double() - p0[:, 1]
            den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
            ok = den.abs() > 1e-12  # degenerate (zero-area) UV triangles cover nothing
            dens = torch.where(ok, den, torch.ones_like(den))
            b1 = (qx * v1[:, 1] - v1[:, 0] * qy) / dens
            b2 = (v0[:, 0] * qy - qx * v0[:, 1]) / dens
            b0 = 1 - b1 - b2
            inside = ok & (b0 >= -_EDGE_EPS) & (b1 >= -_EDGE_EPS) & (b2 >= -_EDGE_EPS)
            tid = (y * w + x)[inside]
            f_in = fid[inside]
            best.scatter_reduce_(0, tid, f_in, reduce="amin")
            keep_f.append(f_in)
            keep_t.append(tid)
            keep_b.append(torch.stack((b0, b1, b2), -1)[inside])
        start = end
    face = torch.full((h * w,), -1, dtype=torch.long)
    bary = torch.zeros((h * w, 3), dtype=torch.float64)
    if keep_f:
        f_all, t_all, b_all = torch.cat(keep_f), torch.cat(keep_t), torch.cat(keep_b)
        win = best[t_all] == f_all
        t_w, b_w = t_all[win], b_all[win].clamp_min(0)
        face[t_w] = f_all[win]
        bary[t_w] = b_w / b_w.sum(-1, keepdim=True)
    face = face.view(h, w)
    return UVRaster(face >= 0, face, bary.view(h, w, 3))


def vertex_normals(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Area-weighted vertex normals [..., V, 3] (outward for counter-clockwise faces)."""
    f = faces.long()
    v0, v1, v2 = vertices[..., f[:, 0], :], vertices[..., f[:, 1], :], vertices[..., f[:, 2], :]
    fn = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)  # length = 2 x area
    n = torch.zeros_like(vertices)
    for c in range(3):
        n = n.index_add(-2, f[:, c], fn)
    return torch.nn.functional.normalize(n, dim=-1)


class UVSamples(NamedTuple):
    """Output of :func:`sample_uv`: one entry per valid texel, in row-major texel order."""

    resolution: tuple[int, int]  #: (H, W)
    mask: torch.Tensor  #: [H, W] bool, valid texels
    texels: torch.Tensor  #: [M, 2] int64 (row, column)
    face: torch.Tensor  #: [M] int64
    bary: torch.Tensor  #: [M, 3] barycentric coordinates in the body's dtype
    points: torch.Tensor  #: [M, 3] canonical surface points
    normals: torch.Tensor  #: [M, 3] unit normals (interpolated vertex normals)
    weights_idx: torch.Tensor  #: [M, k] int64 joints, dominant first
    weights: torch.Tensor  #: [M, k] interpolated weights, rows summing to 1
    parts: torch.Tensor | None  #: [M] part index (body.part_names) of each texel's face


def sample_uv(body: BodyModel, resolution, *, vertices: torch.Tensor | None = None,
              k: int | None = None) -> UVSamples:
    """Rasterise ``body``'s UV layout and sample its surface at every valid texel.

    Args:
        body: a body model with ``uvs`` / ``uv_faces``.
        resolution: int or (H, W).
        vertices: [V, 3] canonical mesh to sample (default: the template, ``body.vertices``;
            pass e.g. the canonical-pose vertices from ``body.pose(...)``).
        k: influences kept per texel (default: the body's K). A texel blends three vertices'
            weights (up to 3K joints); the k largest are kept and renormalised.
    """
    if body.uvs is None or body.uv_faces is None:
        raise ValueError(f"{body.name}: the body model has no UV layout (uvs/uv_faces); "
                         "SMPL needs a UV file, see load_smpl(uv_path=...)")
    verts = body.vertices if vertices is None else vertices
    if tuple(verts.shape) != (body.num_vertices, 3):
        raise ValueError(f"`vertices` must be [{body.num_vertices}, 3], got "
                         f"{tuple(verts.shape)}")
    ras = rasterize_uv(body.uvs, body.uv_faces, resolution)
    texels = ras.valid.nonzero()
    face = ras.face[texels[:, 0], texels[:, 1]]
    bary = ras.bary[texels[:, 0], texels[:, 1]].to(verts.dtype)
    tri = body.faces[face]  # [M, 3]
    points = (verts[tri] * bary[..., None]).sum(1)
    normals = torch.nn.functional.normalize(
        (vertex_normals(verts, body.faces)[tri] * bary[..., None]).sum(1), dim=-1)
    kk = body.weights_idx.shape[1] if k is None else int(k)
    w_idx, w = merge_sparse(body.weights_idx[tri], body.weights[tri], bary, body.num_joints, kk)
    parts = None if body.face_parts is None else body.face_parts[face]
    return UVSamples(tuple(ras.valid.shape), ras.valid, texels, face, bary, points, normals,
                     w_idx, w, parts)


def to_uv_map(samples: UVSamples, values: torch.Tensor, fill: float = 0.0) -> torch.Tensor:
    """Scatter per-texel ``values`` [M, C] or [B, M, C] into maps [(B,) H, W, C]."""
    h, w = samples.resolution
    m = samples.texels.shape[0]
    if values.shape[-2] != m:
        raise ValueError(f"`values` must have {m} rows (one per valid texel), got "
                         f"{tuple(values.shape)}")
    lead = values.shape[:-2]
    out = values.new_full((*lead, h * w, values.shape[-1]), fill)
    flat = samples.texels[:, 0] * w + samples.texels[:, 1]
    out = out.index_copy(-2, flat, values)
    return out.view(*lead, h, w, values.shape[-1])


def posed_position_map(body: BodyModel, samples: UVSamples,
                       posed_vertices: torch.Tensor) -> torch.Tensor:
    """Posed UV position maps [B, H, W, 3]: each valid texel's point on the posed mesh.

    ``posed_vertices`` [B, V, 3] (e.g. ``body.pose(...).vertices``); invalid texels are 0.
    Interpolating the posed mesh (rather than skinning the texel points) keeps pose
    correctives and matches what a rasteriser of the posed mesh would give. Differentiable
    w.r.t. ``posed_vertices``.
    """
    if posed_vertices.ndim != 3 or tuple(posed_vertices.shape[1:]) != (body.num_vertices, 3):
        raise ValueError(f"`posed_vertices` must be [B, {body.num_vertices}, 3], got "
                         f"{tuple(posed_vertices.shape)}")
    tri = body.faces[samples.face]
    bary = samples.bary.to(posed_vertices.dtype)
    pts = (posed_vertices[:, tri] * bary[None, :, :, None]).sum(2)
    return to_uv_map(samples, pts)
