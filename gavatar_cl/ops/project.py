"""Stage 1, projection: autograd Function over kernels/project.cl."""

from __future__ import annotations

import torch

from gavatar_cl.cl import get_runtime
from gavatar_cl.cl.bridge import Transfer, f32, host_zeros, i32, lanes_launch
from gavatar_cl.cl.staging import staged
from gavatar_cl.settings import RasterSettings


def _variant(scales, rotations, cov3d, shs, settings) -> dict:
    if cov3d is not None:
        cov_mode = 2
    elif scales.shape[1] == 1:
        cov_mode = 1
    elif rotations is None:
        cov_mode = 3  # axis-aligned: three scales, no rotation
    else:
        cov_mode = 0
    d = {"COV_MODE": cov_mode}
    if shs is not None:
        d["SH_DEGREE"] = settings.sh_degree
        d["SH_STRIDE"] = shs.shape[1]
    else:
        d["SH_DEGREE"] = -1
    return d


def _camera_args(tr: Transfer, s: RasterSettings):
    V = tr.input(s.viewmatrix.detach().to(torch.float32).contiguous())
    P = tr.input(s.projmatrix.detach().to(torch.float32).contiguous())
    cam = s.campos.detach().to(torch.float64).tolist()
    return [V, P, f32(cam[0]), f32(cam[1]), f32(cam[2]), i32(s.image_width),
            i32(s.image_height), f32(s.tanfovx), f32(s.tanfovy), f32(s.focal_x),
            f32(s.focal_y), f32(s.scale_modifier)]


def _opt(tr: Transfer, t):
    return tr.input(t.detach()) if t is not None else tr.rt.dummy


class _Project(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means3d, scales, rotations, cov3d, shs, settings: RasterSettings):
        rt = get_runtime()
        n = means3d.shape[0]
        var = _variant(scales, rotations, cov3d, shs, settings)
        f = dict(dtype=torch.float32)
        means2d = torch.empty(n, 2, **f)
        conics = torch.empty(n, 3, **f)
        depths = torch.empty(n, **f)
        rgb = torch.empty(n, 3, **f) if shs is not None else torch.empty(0, 3, **f)
        radii = torch.empty(n, dtype=torch.int32)
        tiles = torch.empty(n, dtype=torch.int32)
        if n:
            gx, gy = settings.grid
            with Transfer(rt) as tr:
                lanes, gsize, lsize = lanes_launch(rt, n)
                k = rt.kernel("project", "project_fwd", dict(var, GLANES=lanes))
                tr.launch("project", k, gsize, lsize, i32(n), tr.input(means3d.detach()),
                          _opt(tr, scales), _opt(tr, rotations), _opt(tr, cov3d),
                          _opt(tr, shs), *_camera_args(tr, settings), i32(gx), i32(gy),
                          tr.output(means2d), tr.output(conics), tr.output(depths),
                          tr.output(radii), tr.output(tiles),
                          tr.output(rgb) if shs is not None else rt.dummy)
        ctx.settings = settings
        ctx.var = var
        ctx.save_for_backward(means3d, scales, rotations, cov3d, shs, radii)
        ctx.mark_non_differentiable(depths, radii, tiles)
        ctx.set_materialize_grads(False)  # None, not torch.zeros, for unused outputs (blend.py)
        return means2d, conics, depths, radii, tiles, rgb

    @staticmethod
    def backward(ctx, g_means2d, g_conics, _d, _r, _t, g_rgb):
        means3d, scales, rotations, cov3d, shs, radii = ctx.saved_tensors
        need = ctx.needs_input_grad
        grad_means, grad_cov, grad_sh = need[0], need[1] or need[2] or need[3], need[4]
        n = means3d.shape[0]
        if n == 0 or not (grad_means or grad_cov or grad_sh):
            # an empty scene's gradients are empty tensors (as the reference's), not None
            return tuple(torch.zeros_like(t) if t is not None and need[i] else None
                         for i, t in enumerate((means3d, scales, rotations, cov3d, shs))) \
                + (None,)
        rt = get_runtime()
        var = dict(ctx.var, GRAD_MEANS=int(grad_means), GRAD_COV=int(grad_cov),
                   GRAD_SH=int(grad_sh))
        z = host_zeros
        d_means = z(n, 3) if grad_means else None
        d_scales = z(scales.shape) if grad_cov and scales is not None else None
        d_rot = z(rotations.shape) if grad_cov and rotations is not None else None
        d_cov = z(cov3d.shape) if grad_cov and cov3d is not None else None
        d_sh = z(shs.shape) if grad_sh else None
        g_means2d = (g_means2d if g_means2d is not None else z(n, 2)).contiguous()
        g_conics = (g_conics if g_conics is not None else z(n, 3)).contiguous()
        if shs is not None:
            g_rgb = (g_rgb if g_rgb is not None else z(n, 3)).contiguous()
        s = ctx.settings
        with Transfer(rt) as tr:
            def out(t):
                return tr.output(t) if t is not None else rt.dummy

            lanes, gsize, lsize = lanes_launch(rt, n)
            k = rt.kernel("project_bwd", "project_bwd", dict(var, GLANES=lanes))
            tr.launch("backward", k, gsize, lsize, i32(n), tr.input(means3d.detach()),
                      _opt(tr, scales), _opt(tr, rotations), _opt(tr, cov3d), _opt(tr, shs),
                      *_camera_args(tr, s), tr.input(radii), tr.input(g_means2d),
                      tr.input(g_conics), tr.input(g_rgb) if shs is not None else rt.dummy,
                      out(d_means), out(d_scales), out(d_rot), out(d_cov), out(d_sh))
        return (d_means, d_scales if need[1] else None, d_rot if need[2] else None,
                d_cov if need[3] else None, d_sh, None)


@staged
def project(means3d: torch.Tensor, scales: torch.Tensor | None, rotations: torch.Tensor | None,
            cov3d: torch.Tensor | None, shs: torch.Tensor | None, settings: RasterSettings):
    """Project Gaussians (validated float32 tensors, all on one torch device) to the image.

    Covariances from ``scales[N,3]`` + ``rotations[N,4]``, ``scales[N,3]`` alone (axis-aligned,
    as with identity rotations), ``scales[N,1]`` (isotropic) or ``cov3d[N,6]``.

    Returns ``means2d[N,2]`` (pixels), ``conics[N,3]``, ``depths[N]``, ``radii[N]`` int32,
    ``tiles[N]`` int32 (tiles touched; 0 = culled) and ``rgb[N,3]`` (from SH; empty when
    ``shs`` is None: the caller's precomputed colours are used as they are), on the
    inputs' device.
    """
    return _Project.apply(means3d, scales, rotations, cov3d, shs, settings)


