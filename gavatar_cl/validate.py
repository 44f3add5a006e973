"""Input checks shared by the public entry points: clear errors naming the argument.

Checks of CPU tensors run in numpy (single-threaded, on a zero-copy view): on a 100k x 3
tensor here torch's threaded reduction takes ~0.5 ms against numpy's 0.04 ms, and tens of
ms when the cores are oversubscribed (OpenCL CPU workers, other processes); these checks run
on every call.
"""

from __future__ import annotations

import numpy as np
import torch


def host(t: torch.Tensor) -> np.ndarray:
    """A numpy view of a CPU tensor (no copy)."""
    return t.detach().numpy()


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
    if t.device.type == "meta":
        raise ValueError(f"{name} is a meta tensor (no data); pass a tensor that holds values")
    finite = np.isfinite(host(t)).all() if t.device.type == "cpu" else torch.isfinite(t).all()
    if not finite:
        raise ValueError(f"{name} contains NaN or Inf")
    return t if t.is_contiguous() else t.contiguous()


def same_device(device: torch.device, **tensors) -> None:
    for name, t in tensors.items():
        if t is not None and t.device != device:
            raise ValueError(f"{name} is on {t.device} but means3D is on {device}")


def same_rows(n: int, **tensors) -> None:
    for name, t in tensors.items():
        if t is not None and t.shape[0] != n:
            raise ValueError(f"{name} has {t.shape[0]} rows but means3D has {n}")


def nonnegative(name: str, t) -> None:
    if t is not None and t.numel() and bool((_np(t) < 0).any()):
        raise ValueError(f"{name} has negative entries (scales must be >= 0; pass exp(log_scale))")


def unit_interval(name: str, t) -> None:
    if t is not None and t.numel() and bool(((_np(t) < 0) | (_np(t) > 1)).any()):
        raise ValueError(f"{name} must lie in [0, 1] (pass sigmoid(logit))")


def nonzero_rows(name: str, t) -> None:
    zero = (_np(t) == 0).all(1) if t is not None and t.numel() else None
    if zero is not None and zero.any():
        i = int(np.flatnonzero(zero)[0])
        raise ValueError(f"{name}[{i}] is the zero quaternion, which has no rotation")


def _np(t: torch.Tensor):
    return host(t) if t.device.type == "cpu" else t
