"""A trained avatar's Gaussians, posed in one frame of a motion or canonical, as the arrays
:func:`~gavatar_cl.export.ply.write_ply` takes (``gavatar export``'s job is
:mod:`gavatar_cl.app.export`)."""

from __future__ import annotations

import numpy as np
import torch


@torch.no_grad()
def avatar_gaussians(model, pose: torch.Tensor | None = None, trans: torch.Tensor | None = None,
                     *, backend: str | None = None) -> dict[str, np.ndarray]:
    """The avatar's Gaussians as numpy float32 arrays: ``means`` [M, 3], ``colors`` [M, 3],
    ``scales`` [M, 1|3], ``rotations`` [M, 4] or None (identity), ``opacities`` [M, 1] or
    None (fixed 1).

    ``pose`` [1, J, 3] / ``trans`` [1, 3]: skinned into that pose (world space, as rendered);
    None: in the canonical space the offsets are learnt in (stage 2 decodes with the
    position map of the canonical pose)."""
    if pose is None:
        maps = None
        if getattr(model, "use_pose_encoder", False):
            maps = model.pose_maps(model.body.canonical_pose[None].float())
        dec = model.decode(pose_maps=maps)
        means, rots = model.canonical_points + dec.offsets[0], dec.rotations
        rots = None if rots is None else rots[0]
    else:
        if pose.shape[0] != 1:
            raise ValueError(f"export one frame at a time, got a batch of {pose.shape[0]}")
        p = model.posed(pose, trans, backend=backend)
        dec = p.decoded
        means, rots = p.means[0], None if p.rotations is None else p.rotations[0]

    def np32(t):
        return None if t is None else t.detach().float().cpu().numpy()

    return {"means": np32(means), "colors": np32(dec.colors[0]), "scales": np32(dec.scales[0]),
            "rotations": np32(rots),
            "opacities": None if dec.opacities is None else np32(dec.opacities[0])}
