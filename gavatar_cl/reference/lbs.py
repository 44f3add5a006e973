"""Linear blend skinning in pure torch: the reference twin of ``kernels/lbs.cl``.

Gradients come from autograd. The math (see the kernel's header for the same in C):

    M_n    = sum_k w[n,k] T[b, idx[n,k]]                      (3x4 blend)
    y[b,n] = M_n[:, :3] p_n + M_n[:, 3]
    r[b,n] = unit(sum_k w[n,k] s_k Q[b, idx[n,k]]) (x) q_n       (with rotations)

where Q are the joint rotations as quaternions (w, x, y, z), s_k = sign(<Q_k, Q_0>) aligns
every influence with the first one (sign(0) = +1) and (x) is the Hamilton product. Blending
quaternions rather than the 3x3 blocks keeps the carried rotation a rotation (the blended
3x3 of LBS shrinks at twisted joints); it is the rotation part of dual-quaternion skinning.

This module also holds the input validation shared by both backends, so the reference and
the kernel reject exactly the same inputs.
"""

from __future__ import annotations

import torch

#: Weights must sum to 1 within this (float32 round-off of a 9-term sum is ~1e-6; this leaves
#: room for weights stored in half precision by other tools, and still catches unnormalised
#: dense rows).
WEIGHT_SUM_TOL = 1e-3
#: Rotation blocks must be orthonormal with det +1 within this where rotations are carried.
RIGID_TOL = 1e-3
#: Most influences per point the kernels are built for.
MAX_K = 16


# -- quaternions ----------------------------------------------------------------------------
def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of quaternions stored (w, x, y, z) in the last dimension."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        -1,
    )


def matrix_to_quat(m: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (w, x, y, z) of rotation matrices ``[..., 3, 3]``, differentiable.

    Of the four algebraically equivalent formulas (one per largest of |w|, |x|, |y|, |z|),
    the one with the largest square root is picked per matrix, so no division by a small
    number happens (Shepperd's method). Returns w >= 0 for the trace branch; the sign of a
    quaternion is immaterial to the rotation.
    """
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4 q_i^2 for i = w, x, y, z.
    sq = torch.stack(
        (
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ),
        -1,
    )
    # Each candidate row is 4 q_i q; the clamp only protects the unpicked candidates.
    root = torch.sqrt(sq.clamp_min(1e-12))  # 2 |q_i|
    cands = torch.stack(
        (
            torch.stack((sq[..., 0], m21 - m12, m02 - m20, m10 - m01), -1),
            torch.stack((m21 - m12, sq[..., 1], m10 + m01, m02 + m20), -1),
            torch.stack((m02 - m20, m10 + m01, sq[..., 2], m21 + m12), -1),
            torch.stack((m10 - m01, m20 + m02, m21 + m12, sq[..., 3]), -1),
        ),
        -2,
    ) / (2.0 * root[..., :, None])
    best = sq.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    return q / q.norm(dim=-1, keepdim=True)


# -- validation -----------------------------------------------------------------------------
def _finite(t: torch.Tensor, name: str) -> None:
    # NaN and Inf propagate through a sum, which is ~20x cheaper than isfinite().all() on
    # large inputs; only a non-finite sum (possibly a mere overflow) gets the exact test.
    if t.numel() and not bool(torch.isfinite(t.sum())) and not bool(torch.isfinite(t).all()):
        raise ValueError(f"lbs: `{name}` contains NaN or Inf")


def validate_lbs_inputs(
    points: torch.Tensor,
    weights_idx: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    rotations: torch.Tensor | None = None,
) -> tuple[int, int, int, int]:
    """Check the inputs of :func:`lbs`; return ``(B, N, K, J)``.

    Raises ValueError naming the offending argument: wrong type, shape, dtype or device,
    NaN/Inf, joint indices out of range, weights not summing to 1, transforms whose bottom
    row is not (0, 0, 0, 1), or (only with ``rotations``) whose 3x3 blocks are not rotations.
    """
    named = {"points": points, "weights_idx": weights_idx, "weights": weights,
             "transforms": transforms}
    if rotations is not None:
        named["rotations"] = rotations
    for name, t in named.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"lbs: `{name}` must be a torch.Tensor, got {type(t).__name__}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"lbs: `points` must have shape [N, 3], got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"lbs: `points` must be floating point, got {points.dtype}")
    n = points.shape[0]
    if weights_idx.ndim != 2 or weights_idx.shape[0] != n:
        raise ValueError(
            f"lbs: `weights_idx` must have shape [N, K] with N = {n} (points), "
            f"got {tuple(weights_idx.shape)}"
        )
    if weights_idx.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"lbs: `weights_idx` must be int32 or int64, got {weights_idx.dtype}")
    k = weights_idx.shape[1]
    if not 1 <= k <= MAX_K:
        raise ValueError(
            f"lbs: `weights_idx` has K = {k} influences per point; 1 <= K <= {MAX_K} is "
            "supported (convert dense weights with gavatar_cl.body.weights.dense_to_sparse)"
        )
    if tuple(weights.shape) != (n, k):
        raise ValueError(
            f"lbs: `weights` must have the shape of `weights_idx` {(n, k)}, "
            f"got {tuple(weights.shape)}"
        )
    if weights.dtype != points.dtype:
        raise ValueError(f"lbs: `weights` dtype {weights.dtype} differs from `points` "
                         f"dtype {points.dtype}")
    if transforms.ndim != 4 or transforms.shape[-1] != 4 or transforms.shape[-2] not in (3, 4):
        raise ValueError(
            "lbs: `transforms` must have shape [B, J, 4, 4] (or [B, J, 3, 4]), "
            f"got {tuple(transforms.shape)}"
        )
    if transforms.dtype != points.dtype:
        raise ValueError(f"lbs: `transforms` dtype {transforms.dtype} differs from `points` "
                         f"dtype {points.dtype}")
    b, j = transforms.shape[0], transforms.shape[1]
    if b < 1 or j < 1:
        raise ValueError("lbs: `transforms` needs B >= 1 and J >= 1, got "
                         f"{tuple(transforms.shape)}")
    if rotations is not None:
        if tuple(rotations.shape) != (n, 4):
            raise ValueError(f"lbs: `rotations` must have shape [N, 4] (quaternions w, x, y, z),"
                             f" got {tuple(rotations.shape)}")
        if rotations.dtype != points.dtype:
            raise ValueError(f"lbs: `rotations` dtype {rotations.dtype} differs from `points` "
                             f"dtype {points.dtype}")
    devices = {t.device for t in named.values()}
    if len(devices) > 1:
        raise ValueError("lbs: all inputs must be on one device, got "
                         + ", ".join(f"`{k_}` on {t.device}" for k_, t in named.items()))
    for name, t in named.items():
        if name != "weights_idx":
            _finite(t.detach(), name)
    if n and k:
        lo, hi = (int(v) for v in torch.aminmax(weights_idx))
        if lo < 0 or hi >= j:
            raise ValueError(
                f"lbs: `weights_idx` must index joints in [0, {j}) (J from `transforms`), "
                f"got values in [{lo}, {hi}]"
            )
        wd = weights.detach()
        if float(wd.amin()) < 0:
            raise ValueError("lbs: `weights` must be non-negative")
        err = float((wd.sum(1) - 1.0).abs().amax())
        if err > WEIGHT_SUM_TOL:
            raise ValueError(
                f"lbs: `weights` rows must sum to 1 (within {WEIGHT_SUM_TOL}); the worst row "
                f"is off by {err:.3g}"
            )
    td = transforms.detach()
    if td.shape[-2] == 4:
        bottom = td[..., 3, :]
        ref = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=td.dtype, device=td.device)
        if float((bottom - ref).abs().max()) > RIGID_TOL:
            raise ValueError("lbs: `transforms` must be affine: their bottom row must be "
                             "(0, 0, 0, 1)")
    if rotations is not None:
        check_rotation_blocks(td[..., :3, :3], "transforms",
                              why="the rotation of carried Gaussians is only defined for "
                                  "rigid joint transforms")
    return b, n, k, j


def check_rotation_blocks(r: torch.Tensor, name: str, tol: float = RIGID_TOL,
                          why: str = "rotations") -> None:
    """ValueError naming ``name`` unless every ``[..., 3, 3]`` is a rotation within ``tol``;
    ``why`` says why rigidity is assumed there."""
    if r.numel() == 0:
        return
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    ortho = float((r.transpose(-1, -2) @ r - eye).abs().max())
    det_ok = bool((torch.linalg.det(r.double()) > 0).all())
    if ortho > tol or not det_ok:
        raise ValueError(
            f"`{name}` must be rigid (rotation blocks orthonormal with det +1) here: {why} "
            f"(max |R^T R - I| = {ortho:.3g}, all det > 0: {det_ok})"
        )


# -- skinning -------------------------------------------------------------------------------
def blend_quaternions(jq: torch.Tensor, weights_idx: torch.Tensor,
                      weights: torch.Tensor) -> torch.Tensor:
    """unit(sum_k w_k s_k Q[b, idx_k]) for joint quaternions ``jq`` [B, J, 4] -> [B, N, 4]."""
    qg = jq[:, weights_idx]  # [B, N, K, 4]
    s = torch.where((qg * qg[:, :, :1]).sum(-1) < 0, -1.0, 1.0).to(qg.dtype)
    a = (weights[None, :, :, None] * s[..., None] * qg).sum(2)
    return a * torch.rsqrt((a * a).sum(-1, keepdim=True).clamp_min(1e-30))


def lbs(
    points: torch.Tensor,
    weights_idx: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    rotations: torch.Tensor | None = None,
    backend: str | None = None,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Skin ``points`` [N, 3] by ``transforms`` [B, J, 4, 4] with sparse weights.

    ``weights_idx`` [N, K] (int) and ``weights`` [N, K] give each point's K joints and their
    weights (rows sum to 1). With ``rotations`` [N, 4] (quaternions w, x, y, z) returns
    ``(posed [B, N, 3], posed_rotations [B, N, 4])``, else ``posed``. ``backend`` is accepted
    for signature parity with :func:`gavatar_cl.ops.lbs.lbs` and ignored.
    """
    del backend
    validate_lbs_inputs(points, weights_idx, weights, transforms, rotations)
    idx = weights_idx.long()
    t = transforms[..., :3, :]  # [B, J, 3, 4]
    m = torch.einsum("nk,bnkij->bnij", weights, t[:, idx])  # [B, N, 3, 4]
    posed = (m[..., :3] @ points[None, :, :, None]).squeeze(-1) + m[..., 3]
    if rotations is None:
        return posed
    jq = matrix_to_quat(t[..., :3])
    u = blend_quaternions(jq, idx, weights)
    return posed, quat_mul(u, rotations[None].expand_as(u))
