"""Input checks shared by the public entry points: clear errors naming the argument."""

from __future__ import annotations

import torch


def tensor(name: str, t, shape: tuple, *, backend: str, optional: bool = False):
    """Check ``t`` against ``shape`` (ints, or None for any size); return it contiguous.

    The OpenCL backend takes float32 CPU tensors; the torch backend also float64, on any
    device. NaN or Inf anywhere is refused.
    """
    if t is None:
        if optional:
            return None
        raise ValueError(f"{name} is required")
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() != len(shape) or any(
            s is not None and s != d for s, d in zip(shape, t.shape, strict=True)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(t.shape)}")
    allowed = (torch.float32,) if backend == "opencl" else (torch.float32, torch.float64)
    if t.dtype not in allowed:
        raise ValueError(f"{name} must be {' or '.join(map(str, allowed))}, got {t.dtype}")
    if backend == "opencl" and t.device.type != "cpu":
        raise ValueError(
            f"{name} is on {t.device}; the OpenCL backend takes CPU tensors (it picks its own "
            "OpenCL device: PYOPENCL_CTX)"
        )
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or Inf")
    return t if t.is_contiguous() else t.contiguous()


def same_rows(n: int, **tensors) -> None:
    for name, t in tensors.items():
        if t is not None and t.shape[0] != n:
            raise ValueError(f"{name} has {t.shape[0]} rows but means3D has {n}")


def nonnegative(name: str, t) -> None:
    if t is not None and t.numel() and bool((t < 0).any()):
        raise ValueError(f"{name} has negative entries (scales must be >= 0; pass exp(log_scale))")


def unit_interval(name: str, t) -> None:
    if t is not None and t.numel() and bool(((t < 0) | (t > 1)).any()):
        raise ValueError(f"{name} must lie in [0, 1] (pass sigmoid(logit))")


def nonzero_rows(name: str, t) -> None:
    if t is not None and t.numel() and bool((t == 0).all(dim=1).any()):
        i = int(torch.nonzero((t == 0).all(dim=1))[0])
        raise ValueError(f"{name}[{i}] is the zero quaternion, which has no rotation")
