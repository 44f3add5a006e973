"""Skinning weights: dense [V, J] rows <-> sparse top-k (indices, weights) pairs."""

from __future__ import annotations

import torch

#: Dense rows must sum to 1 within this before conversion.
DENSE_SUM_TOL = 1e-3


def dense_to_sparse(
    weights: torch.Tensor, k: int = 9, *, renormalize: bool = True, name: str = "weights"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` largest weights of each row of ``weights`` [V, J] and their joint indices.

    Returns ``(idx [V, k] int64, w [V, k])``, sorted by decreasing weight (the dominant joint
    first, as :func:`gavatar_cl.lbs` wants it). With ``renormalize`` the kept weights
    are rescaled to sum to 1, which is exact when a row has at most ``k`` non-zeros (SMPL has
    at most 4, Anny 9). Rows with fewer than ``k`` non-zeros are padded with zero weights on
    valid joint indices, so the result is always in range.
    """
    if not isinstance(weights, torch.Tensor) or weights.ndim != 2:
        raise ValueError(f"`{name}` must be a [V, J] tensor of dense skinning weights")
    if not weights.is_floating_point():
        raise ValueError(f"`{name}` must be floating point, got {weights.dtype}")
    if not bool(torch.isfinite(weights).all()):
        raise ValueError(f"`{name}` contains NaN or Inf")
    if bool((weights < 0).any()):
        raise ValueError(f"`{name}` must be non-negative")
    v, j = weights.shape
    if v and j:
        err = float((weights.sum(1) - 1).abs().max())
        if err > DENSE_SUM_TOL:
            raise ValueError(f"`{name}` rows must sum to 1 (within {DENSE_SUM_TOL}); the worst "
                             f"row is off by {err:.3g}")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    kk = min(k, j)
    w, idx = torch.topk(weights, kk, dim=1, largest=True, sorted=True)
    if kk < k:  # fewer joints than k: pad with zero weights on joint 0
        w = torch.cat([w, w.new_zeros(v, k - kk)], 1)
        idx = torch.cat([idx, idx.new_zeros(v, k - kk)], 1)
    if renormalize and v:
        w = w / w.sum(1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
    return idx.long(), w


def sparse_to_dense(weights_idx: torch.Tensor, weights: torch.Tensor,
                    num_joints: int) -> torch.Tensor:
    """The dense [V, num_joints] matrix of sparse (indices, weights) rows (sums duplicates)."""
    out = weights.new_zeros(weights.shape[0], num_joints)
    return out.scatter_add_(1, weights_idx.long(), weights)


def merge_sparse(
    weights_idx: torch.Tensor, weights: torch.Tensor, coeffs: torch.Tensor, num_joints: int,
    k: int, *, chunk: int = 65536,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Blend sparse rows: ``out[m] = sum_i coeffs[m, i] * row[m, i]``, kept as top-``k``.

    ``weights_idx``/``weights`` are [M, R, K] (R rows to blend per output, e.g. a triangle's
    three vertices), ``coeffs`` [M, R] (e.g. barycentric coordinates summing to 1). The blend
    may touch up to R*K joints; the ``k`` largest are kept and renormalised to sum to 1.
    Works in chunks of ``chunk`` outputs so the dense [chunk, J] scratch stays small.
    """
    m = weights.shape[0]
    out_i = torch.empty((m, k), dtype=torch.long)
    out_w = torch.empty((m, k), dtype=weights.dtype)
    for s in range(0, m, chunk):
        e = min(m, s + chunk)
        dense = weights.new_zeros(e - s, num_joints)
        contrib = (weights[s:e] * coeffs[s:e, :, None]).reshape(e - s, -1)
        dense.scatter_add_(1, weights_idx[s:e].reshape(e - s, -1).long(), contrib)
        i, w = dense_to_sparse(dense, k, renormalize=True, name="blended weights")
        out_i[s:e], out_w[s:e] = i, w
    return out_i, out_w
