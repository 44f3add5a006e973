"""Cameras to film a trained avatar with: the subject's own camera at a render size, and a
turntable orbit round the subject."""

from __future__ import annotations

import math

import numpy as np
import torch

from gavatar_cl.runs import scaled_intrinsics


def subject_camera(subject, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(K [3, 3] at ``size`` x ``size``, world-to-camera [4, 4]) of the subject's camera:
    the test split's (the training camera's, for a subject without one), first frame.

    K is rescaled as for training (:func:`gavatar_cl.runs.scaled_intrinsics`), so a
    render at the run's image size matches what training saw."""
    sp = subject["test" if "test" in subject.splits else "train"]
    K = scaled_intrinsics(sp, size)
    E = torch.as_tensor(np.asarray(sp.extrinsics)[0] if np.ndim(sp.extrinsics) == 3
                        else sp.extrinsics, dtype=torch.float64)
    return K, E


def _axis_rotation(axis, angle: float) -> torch.Tensor:
    """4x4 rotation by ``angle`` radians about the unit ``axis`` (Rodrigues)."""
    a = torch.as_tensor(axis, dtype=torch.float64)
    a = a / a.norm()
    k = torch.tensor([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]],
                     dtype=torch.float64)
    R = torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    M = torch.eye(4, dtype=torch.float64)
    M[:3, :3] = R
    return M


def orbit_extrinsics(world2cam: torch.Tensor, n: int, pivot, up) -> torch.Tensor:
    """[n, 4, 4] world-to-camera matrices of the camera carried once round the vertical
    line through ``pivot`` (direction ``up``), frame i at 360 i / n degrees, so a loop of
    the video does not repeat a frame. Positive angles turn counter-clockwise seen from
    above, as :func:`gavatar_cl.data.synth.camera`'s ``yaw``."""
    E0 = torch.as_tensor(world2cam, dtype=torch.float64)
    c = torch.as_tensor(pivot, dtype=torch.float64)
    T, Ti = torch.eye(4, dtype=torch.float64), torch.eye(4, dtype=torch.float64)
    T[:3, 3], Ti[:3, 3] = c, -c
    # The camera moves by M = T(c) R T(-c); its world-to-camera matrix is E0 inv(M).
    out = [E0 @ (T @ _axis_rotation(up, -2 * math.pi * i / n) @ Ti) for i in range(n)]
    return torch.stack(out) if out else E0.new_zeros(0, 4, 4)
