"""Linear blend skinning on the OpenCL kernels of ``kernels/lbs.cl``, as a torch autograd op.

:func:`lbs` checks its inputs as the reference ``gavatar_cl.reference.lbs.lbs`` does (both
with ``gavatar_cl.checks``); the backend choice is ``gavatar_cl.backend``'s. It computes in
float32 (float64 inputs are rounded to float32 and the results cast back) and only the
gradients whose inputs require grad. The gradient to the joint transforms is reduced
without atomics (see ``lbs_backward_joints`` in the kernel), so it is bitwise identical
from run to run on one device.
"""

from __future__ import annotations

import pyopencl as cl
import torch

from gavatar_cl.checks import validate_lbs_inputs
from gavatar_cl.cl.bridge import Transfer, i32, round_up
from gavatar_cl.cl.device import Runtime, get_runtime
from gavatar_cl.cl.staging import staged
from gavatar_cl.constants import LBS_STAGED
from gavatar_cl.quaternions import matrix_to_quat

STAGE = "lbs"
#: Bytes of the per-sub-chunk partial joint gradients the backward pass may use.
_PARTIAL_BUDGET = 16 << 20


def _local_size(rt: Runtime, want: int = 256) -> int:
    return max(1, min(want, rt.max_work_group_size))


def _rows_for(rt: Runtime, nc: int) -> int:
    """Rows of nc work-items per joint-reduction work-group: one on CPUs, where a work-group
    runs on one core anyway; several on GPUs so a group has enough work-items to hide
    latency."""
    return 1 if rt.is_cpu else max(1, min(4, rt.max_work_group_size // nc))


def _joint_layout(rt: Runtime, n: int, b: int, j: int, k: int, nc: int) -> tuple[int, int, int]:
    """(rows, sub-chunks S, chunk) of the joint-gradient reduction for this device."""
    rows = _rows_for(rt, nc)

    def local_bytes(r: int) -> int:
        # the joint accumulators, and per point its staged record, K indices, weights, signs
        return 4 * r * (j * nc + nc * (LBS_STAGED.width + 3 * k))

    while rows > 1 and local_bytes(rows) > rt.local_mem_size:
        rows -= 1
    if local_bytes(rows) > rt.local_mem_size:
        raise RuntimeError(
            f"lbs: {j} joints need {local_bytes(1)} bytes of local memory for the gradient "
            f"reduction; {rt.name} has {rt.local_mem_size}. Use backend='torch'."
        )
    tiles = -(-n // nc)
    # Several sub-chunks per compute unit, so a core slowed by other work does not hold up
    # the others (work-groups are handed out dynamically).
    s = max(1, rt.compute_units * (16 if rt.is_cpu else 8) * rows)
    s = min(s, max(1, _PARTIAL_BUDGET // (4 * b * j * nc)), tiles)
    s = round_up(s, rows)
    chunk = round_up(-(-n // s), nc)
    return rows, s, chunk


def _defines(k: int, rot: bool, **need: bool) -> dict:
    d = {"K": k, "ROT": int(rot)}
    d.update({key: int(v) for key, v in need.items()})
    return d


class _LBSFunction(torch.autograd.Function):
    """float32 contiguous CPU inputs: points [N,3], idx [N,K] int32, weights [N,K],
    t12 [B,J,12], rotations [N,4] or None, jq [B,J,4] or None."""

    @staticmethod
    def forward(ctx, points, idx, weights, t12, rotations, jq):
        rt = get_runtime()
        n, k = idx.shape
        b, j = t12.shape[0], t12.shape[1]
        rot = rotations is not None
        posed = torch.empty((b, n, 3), dtype=torch.float32)
        rout = torch.empty((b, n, 4), dtype=torch.float32) if rot else None
        if n:
            kern = rt.kernel(STAGE, "lbs_forward", _defines(k, rot))
            ls = _local_size(rt)
            with Transfer(rt) as tr:
                args = [tr.input(points), tr.input(idx), tr.input(weights), tr.input(t12),
                        tr.input(rotations) if rot else rt.dummy,
                        tr.input(jq) if rot else rt.dummy,
                        tr.output(posed), tr.output(rout) if rot else rt.dummy,
                        i32(n), i32(j)]
                tr.launch(STAGE, kern, (round_up(n, ls), b), (ls, 1), *args)
        ctx.save_for_backward(points, idx, weights, t12, rotations, jq)
        if rot:
            return posed, rout
        return posed

    @staticmethod
    def backward(ctx, g_posed, g_rout=None):
        points, idx, weights, t12, rotations, jq = ctx.saved_tensors
        need = ctx.needs_input_grad
        need_dp, need_dw, need_dt = need[0], need[2], need[3]
        rot = rotations is not None
        need_dq = rot and need[4]
        need_dt = need_dt or (rot and need[5])
        rt = get_runtime()
        n, k = idx.shape
        b, j = t12.shape[0], t12.shape[1]
        g_posed = (torch.zeros((b, n, 3)) if g_posed is None
                   else g_posed.to(torch.float32).contiguous())
        if rot:
            g_rout = (torch.zeros((b, n, 4)) if g_rout is None
                      else g_rout.to(torch.float32).contiguous())
        dp = torch.empty((n, 3)) if need_dp else None
        dw = torch.empty((n, k)) if need_dw else None
        dq = torch.empty((n, 4)) if need_dq else None
        dt = torch.zeros((b, j, 12)) if need_dt else None
        djq = torch.zeros((b, j, 4)) if (need_dt and rot) else None
        if n == 0 or not (need_dp or need_dw or need_dq or need_dt):
            return dp, None, dw, dt, dq, djq
        flags = dict(NEED_DP=need_dp, NEED_DW=need_dw, NEED_DQ=need_dq, NEED_DT=need_dt)
        nc = 16 if rot else 12
        with Transfer(rt) as tr:
            b_pts, b_idx, b_w = tr.input(points), tr.input(idx), tr.input(weights)
            b_rq = tr.input(rotations) if rot else rt.dummy
            b_jq = tr.input(jq) if rot else rt.dummy
            b_g = tr.input(g_posed)
            b_gr = tr.input(g_rout) if rot else rt.dummy
            dqb = rt.alloc(4 * b * n * 4) if (rot and need_dt) else rt.dummy
            if need_dp or need_dw or need_dq or (rot and need_dt):
                kern = rt.kernel(STAGE, "lbs_backward_points", _defines(k, rot, **flags))
                ls = _local_size(rt)
                tr.launch(STAGE, kern, (round_up(n, ls),), (ls,),
                          b_pts, b_idx, b_w, tr.input(t12), b_rq, b_jq, b_g, b_gr,
                          tr.output(dp) if need_dp else rt.dummy,
                          tr.output(dw) if need_dw else rt.dummy,
                          tr.output(dq) if need_dq else rt.dummy,
                          dqb, i32(n), i32(j), i32(b))
            if need_dt:
                rows, s, chunk = _joint_layout(rt, n, b, j, k, nc)
                defs = _defines(k, rot, NEED_DT=True, NC=nc, ROWS=rows)
                partial = rt.alloc(4 * s * b * j * nc)
                kj = rt.kernel(STAGE, "lbs_backward_joints", defs)
                tr.launch(STAGE, kj, ((s // rows) * nc, rows * b), (nc, rows),
                          b_pts, b_idx, b_w, b_jq, b_g, dqb, partial,
                          i32(n), i32(j), i32(b), i32(chunk),
                          cl.LocalMemory(4 * rows * j * nc))
                kr = rt.kernel(STAGE, "lbs_reduce_joints", defs)
                ls = _local_size(rt, 64)
                tr.launch(STAGE, kr, (round_up(b * j * nc, ls),), (ls,),
                          partial, tr.output(dt),
                          tr.output(djq) if rot else rt.dummy, i32(s), i32(b * j))
        return dp, None, dw, dt, dq, djq


def _lbs_opencl(points, weights_idx, weights, transforms, rotations):
    dtype = points.dtype
    f32 = torch.float32
    b, j = transforms.shape[0], transforms.shape[1]
    t = transforms[..., :3, :].to(f32)
    t12 = t.reshape(b, j, 12).contiguous()
    idx = weights_idx.to(torch.int32).contiguous()
    p = points.to(f32).contiguous()
    w = weights.to(f32).contiguous()
    if rotations is None:
        posed = _LBSFunction.apply(p, idx, w, t12, None, None)
        return posed.to(dtype)
    jq = matrix_to_quat(t[..., :3]).contiguous()
    posed, rout = _LBSFunction.apply(p, idx, w, t12, rotations.to(f32).contiguous(), jq)
    return posed.to(dtype), rout.to(dtype)


@staged
def lbs(
    points: torch.Tensor,
    weights_idx: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    rotations: torch.Tensor | None = None,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Linear blend skinning of ``points`` by a batch of joint ``transforms`` on the device.

    Callers that pick a backend use ``gavatar_cl.lbs(..., backend=)`` or
    ``gavatar_cl.backend.stages(name).lbs``; this is the ``opencl`` one.

    Args:
        points: [N, 3] canonical positions.
        weights_idx: [N, K] int32/int64 joint indices (K <= 16; SMPL's dense 24-wide
            weights convert with :func:`gavatar_cl.body.weights.dense_to_sparse`). Put each
            point's dominant joint first: carried rotations are sign-aligned to it.
        weights: [N, K] non-negative weights, rows summing to 1.
        transforms: [B, J, 4, 4] (or [B, J, 3, 4]) affine joint transforms, rest -> posed.
        rotations: optional [N, 4] quaternions (w, x, y, z) of anisotropic Gaussians. The
            transforms' 3x3 blocks must then be rotations.

    Tensors may lie on any torch device (all on one); they are staged through host memory
    and the results, and gradients, come back on it.

    Returns:
        posed [B, N, 3], or (posed, posed_rotations [B, N, 4]) when ``rotations`` is given.
        Differentiable w.r.t. points, weights, transforms and rotations.

    Raises:
        ValueError: naming the argument, for bad shapes, dtypes, devices, NaN/Inf, indices
            out of range, weights not summing to 1, non-affine transforms, or non-rigid
            transforms with ``rotations``, or tensors on different devices.
    """
    validate_lbs_inputs(points, weights_idx, weights, transforms, rotations)
    return _lbs_opencl(points, weights_idx, weights, transforms, rotations)


__all__ = ["lbs"]
