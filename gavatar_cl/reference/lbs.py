"""Linear blend skinning in pure torch: the reference twin of ``kernels/lbs.cl``.

Gradients come from autograd. The math (see the kernel's header for the same in C):

    M_n    = sum_k w[n,k] T[b, idx[n,k]]                      (3x4 blend)
    y[b,n] = M_n[:, :3] p_n + M_n[:, 3]
    r[b,n] = unit(sum_k w[n,k] s_k Q[b, idx[n,k]]) (x) q_n       (with rotations)

where Q are the joint rotations as quaternions (w, x, y, z), s_k = sign(<Q_k, Q_0>) aligns
every influence with the first one (sign(0) = +1) and (x) is the Hamilton product. Blending
quaternions rather than the 3x3 blocks keeps the carried rotation a rotation (the blended
3x3 of LBS shrinks at twisted joints); it is the rotation part of dual-quaternion skinning.

Both backends check their inputs with :func:`gavatar_cl.checks.validate_lbs_inputs`, so the
reference and the kernel reject exactly the same inputs.
"""

from __future__ import annotations

import torch

from gavatar_cl.checks import validate_lbs_inputs
from gavatar_cl.quaternions import matrix_to_quat, quat_mul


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
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Skin ``points`` [N, 3] by ``transforms`` [B, J, 4, 4] with sparse weights.

    ``weights_idx`` [N, K] (int) and ``weights`` [N, K] give each point's K joints and their
    weights (rows sum to 1). With ``rotations`` [N, 4] (quaternions w, x, y, z) returns
    ``(posed [B, N, 3], posed_rotations [B, N, 4])``, else ``posed``. The signature of
    :func:`gavatar_cl.ops.lbs.lbs`.
    """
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
