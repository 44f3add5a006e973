"""Rotations and forward kinematics in torch, differentiable end to end.

Convention (SMPL's): every joint j has a rest position ``J_j`` and a local rotation ``R_j``
about it, expressed in world-aligned axes of the rest pose; its world transform chains as

    G_root = [R_root | J_root + t],        G_j = G_parent(j) [R_j | J_j - J_parent(j)]

and the skinning transform (rest -> posed) is ``A_j = G_j [I | -J_j]``, so the identity pose
gives identity transforms and leaves the rest mesh where it is. Joints are chained level by
level (all joints of one depth at once), for any tree whose roots have parent -1.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

from gavatar_cl.checks import check_rotation_blocks
from gavatar_cl.quaternions import matrix_to_quat

# Below this angle (radians) sin(x)/x and (1-cos x)/x^2 use their Taylor series, where the
# closed forms lose all precision in float32.
_SMALL_ANGLE = 1e-3


def skew(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrices."""
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack((o, -z, y, z, o, -x, -y, x, o), -1).reshape(*v.shape[:-1], 3, 3)


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, [..., 3] axis-angle -> [..., 3, 3]; smooth through angle 0."""
    t2 = (aa * aa).sum(-1)
    small = t2 < _SMALL_ANGLE**2
    t2s = torch.where(small, torch.ones_like(t2), t2)  # keeps the unused branch finite
    t = torch.sqrt(t2s)
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(t)) / t2s)
    k = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """Zhou et al.'s continuous 6D representation -> rotation matrices.

    The 6 numbers are the first two *rows* of the matrix before Gram-Schmidt (the layout of
    PyTorch3D, so 6D poses from other tools carry over).
    """
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), -2)


def matrix_to_rotation_6d(m: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rotation_6d_to_matrix` for rotation matrices: the first two rows."""
    return m[..., :2, :].reshape(*m.shape[:-2], 6)


def matrix_to_axis_angle(m: torch.Tensor) -> torch.Tensor:
    """Rotation matrices -> axis-angle with angle in [0, pi]."""
    q = matrix_to_quat(m)
    q = torch.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = v.norm(dim=-1)
    angle = 2 * torch.atan2(s, q[..., 0])
    small = s < 1e-7
    # angle / sin(angle / 2) -> 2 as the angle -> 0
    scale = torch.where(small, 2.0 + angle * angle / 12,
                        angle / torch.where(small, torch.ones_like(s), s))
    return v * scale[..., None]


def as_rotation_matrices(pose: torch.Tensor, num_joints: int | None = None,
                         name: str = "pose", batch_dims: int | None = None) -> torch.Tensor:
    """Joint rotations in any supported form -> [..., J, 3, 3].

    ``pose`` may be axis-angle [..., J, 3], 6D [..., J, 6] or matrices [..., J, 3, 3]
    (checked to be rotations). ``batch_dims`` (the number of leading batch dimensions)
    settles the one ambiguous case, [B, 3, 3] being axis-angle for 3 joints or matrices;
    without it, trailing (3, 3) means matrices. ValueError naming ``name`` for other
    shapes, a joint count other than ``num_joints``, or NaN/Inf.
    """
    if not isinstance(pose, torch.Tensor) or not pose.is_floating_point():
        raise ValueError(f"`{name}` must be a floating-point tensor")
    if not bool(torch.isfinite(pose).all()):
        raise ValueError(f"`{name}` contains NaN or Inf")
    if batch_dims is None:
        is_mat = pose.ndim >= 3 and pose.shape[-2:] == (3, 3)
    else:
        is_mat = pose.ndim == batch_dims + 3 and pose.shape[-2:] == (3, 3)
    vec_ok = batch_dims is None or pose.ndim == batch_dims + 2
    if is_mat:
        check_rotation_blocks(pose.detach(), name, why="rotations")
        mats = pose
    elif vec_ok and pose.ndim >= 2 and pose.shape[-1] == 3:
        mats = axis_angle_to_matrix(pose)
    elif vec_ok and pose.ndim >= 2 and pose.shape[-1] == 6:
        mats = rotation_6d_to_matrix(pose)
    else:
        lead = "..., " if batch_dims is None else "B, " * batch_dims
        raise ValueError(
            f"`{name}` must be axis-angle [{lead}J, 3], 6D [{lead}J, 6] or rotation matrices "
            f"[{lead}J, 3, 3], got shape {tuple(pose.shape)}"
        )
    if num_joints is not None and mats.shape[-3] != num_joints:
        raise ValueError(f"`{name}` has {mats.shape[-3]} joints, the body model has "
                         f"{num_joints}")
    return mats


# -- joint trees ----------------------------------------------------------------------------
@functools.lru_cache(maxsize=64)
def joint_levels(parents: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
    """Joints grouped by depth (roots first). ValueError for cycles or bad parents."""
    n = len(parents)
    if n == 0:
        raise ValueError("`parents`: the joint tree is empty")
    children: list[list[int]] = [[] for _ in range(n)]
    roots = []
    for j, p in enumerate(parents):
        if p == -1:
            roots.append(j)
        elif not 0 <= p < n or p == j:
            raise ValueError(f"`parents`: joint {j} has invalid parent {p} (J = {n})")
        else:
            children[p].append(j)
    if not roots:
        raise ValueError("`parents`: no root joint (parent -1)")
    levels, seen, cur = [], set(), roots
    while cur:
        levels.append(tuple(cur))
        seen.update(cur)
        cur = [c for j in cur for c in children[j]]
    if len(seen) != n:
        missing = sorted(set(range(n)) - seen)[:5]
        raise ValueError(f"`parents`: joints {missing} are not reachable from a root "
                         "(a cycle in the joint tree)")
    return tuple(levels)


def check_parents(parents, num_joints: int | None = None, name: str = "parents"
                  ) -> tuple[int, ...]:
    """``parents`` as a validated tuple of ints (-1 for roots)."""
    if isinstance(parents, torch.Tensor):
        parents = parents.tolist()
    try:
        tup = tuple(int(p) for p in parents)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"`{name}` must be a sequence of joint indices") from exc
    if num_joints is not None and len(tup) != num_joints:
        raise ValueError(f"`{name}` has {len(tup)} joints, expected {num_joints}")
    try:
        joint_levels(tup)
    except ValueError as exc:
        raise ValueError(str(exc).replace("`parents`", f"`{name}`")) from None
    return tup


class FKResult(NamedTuple):
    """Output of :func:`forward_kinematics`."""

    transforms: torch.Tensor  #: [B, J, 4, 4] skinning transforms, rest -> posed
    joints: torch.Tensor  #: [B, J, 3] posed joint positions
    world: torch.Tensor  #: [B, J, 4, 4] joint frames (world-aligned at rest)


def _rigid(r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    top = torch.cat([r, t[..., None]], -1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], -2)


def forward_kinematics(
    rotations: torch.Tensor,
    rest_joints: torch.Tensor,
    parents,
    translation: torch.Tensor | None = None,
) -> FKResult:
    """Chain local joint rotations into world and skinning transforms.

    Args:
        rotations: [B, J, 3, 3] local rotations (or axis-angle [B, J, 3] / 6D [B, J, 6]).
        rest_joints: [J, 3] or [B, J, 3] rest joint positions.
        parents: J parent indices, -1 for roots (any order: levels are found by search).
        translation: optional [B, 3] added to every root.
    """
    rot = as_rotation_matrices(rotations, name="rotations", batch_dims=1)
    b, j = rot.shape[:2]
    par = check_parents(parents, j)
    if rest_joints.ndim == 2:
        rest_joints = rest_joints[None].expand(b, -1, -1)
    if tuple(rest_joints.shape) != (b, j, 3):
        raise ValueError(f"`rest_joints` must be [J, 3] or [B, J, 3] with J = {j}, got "
                         f"{tuple(rest_joints.shape)}")
    if not bool(torch.isfinite(rest_joints).all()):
        raise ValueError("`rest_joints` contains NaN or Inf")
    if translation is not None:
        if tuple(translation.shape) != (b, 3):
            raise ValueError(f"`translation` must be [B, 3] with B = {b}, got "
                             f"{tuple(translation.shape)}")
        if not bool(torch.isfinite(translation).all()):
            raise ValueError("`translation` contains NaN or Inf")
    levels = joint_levels(par)
    order: list[int] = []
    pos = [0] * j  # position of each joint in `order`
    wr: list[torch.Tensor] = []  # per level: world rotations [B, n, 3, 3]
    wt: list[torch.Tensor] = []  # per level: world translations [B, n, 3]
    for li, lvl in enumerate(levels):
        ids = torch.tensor(lvl, dtype=torch.long, device=rot.device)
        r_loc = rot[:, ids]
        if li == 0:
            t = rest_joints[:, ids]
            if translation is not None:
                t = t + translation[:, None]
            wr.append(r_loc)
            wt.append(t)
        else:
            pids = [par[c] for c in lvl]
            pp = torch.tensor([pos[p] for p in pids], dtype=torch.long, device=rot.device)
            all_r, all_t = torch.cat(wr, 1), torch.cat(wt, 1)
            r_p, t_p = all_r[:, pp], all_t[:, pp]
            off = rest_joints[:, ids] - rest_joints[:, torch.tensor(pids, device=rot.device)]
            wr.append(r_p @ r_loc)
            wt.append(t_p + (r_p @ off[..., None]).squeeze(-1))
        for c in lvl:
            pos[c] = len(order)
            order.append(c)
    inv = torch.tensor(pos, dtype=torch.long, device=rot.device)
    r_w = torch.cat(wr, 1)[:, inv]
    t_w = torch.cat(wt, 1)[:, inv]
    t_skin = t_w - (r_w @ rest_joints[..., None]).squeeze(-1)
    return FKResult(_rigid(r_w, t_skin), t_w, _rigid(r_w, t_w))


def pose_feature(rotations: torch.Tensor) -> torch.Tensor:
    """SMPL's pose-corrective feature: (R_j - I) flattened for every non-root joint j >= 1."""
    eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
    return (rotations[:, 1:] - eye).reshape(rotations.shape[0], -1)
