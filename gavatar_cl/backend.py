"""Backend choice and the one registry of each backend's stages.

``opencl`` runs the kernels (``gavatar_cl.ops``), ``torch`` the pure-torch reference
(``gavatar_cl.reference``). Choose per process with :func:`set_backend`, per call with the
``backend=`` argument of the public functions, or by the environment variable
``GAVATAR_BACKEND``; :func:`stages` gives the stage functions of the one in force. Every
caller that picks a backend (the rasterizer, the sort, skinning, the benchmarks, the tests)
goes through here, so ``ops`` and ``reference`` never know of each other.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

from gavatar_cl.ops import bin as _ops_bin
from gavatar_cl.ops import blend as _ops_blend
from gavatar_cl.ops import lbs as _ops_lbs
from gavatar_cl.ops import pipeline as _ops_pipeline
from gavatar_cl.ops import project as _ops_project
from gavatar_cl.ops import sort as _ops_sort
from gavatar_cl.ops import ssim as _ops_ssim
from gavatar_cl.reference import bin as _ref_bin
from gavatar_cl.reference import blend as _ref_blend
from gavatar_cl.reference import lbs as _ref_lbs
from gavatar_cl.reference import pipeline as _ref_pipeline
from gavatar_cl.reference import project as _ref_project
from gavatar_cl.reference import sort as _ref_sort
from gavatar_cl.reference import ssim as _ref_ssim

BACKENDS = ("opencl", "torch")
_current: str | None = None


@dataclass(frozen=True)
class Stages:
    """One backend's stages; the same signatures on every backend.

    ``project(means3d, scales, rotations, cov3d, shs, settings)`` ->
    ``(means2d, conics, depths, radii, tiles, rgb)``;
    ``bin_gaussians(means2d, radii, depths, tiles, settings)`` -> ``Binning``;
    ``blend(means2d, conics, opacities, colors, bg, binning, settings)`` ->
    ``(image, final_T, n_contrib)``; ``radix_sort(keys, values, key_bits=None)`` ->
    ``(keys, values)``; ``lbs(points, weights_idx, weights, transforms, rotations=None)`` ->
    ``posed`` or ``(posed, posed_rotations)``; ``ssim(a, b)`` -> mean SSIM ``[B]`` of images
    ``[B, C, H, W]``; ``photometric(pred, gt)`` -> ``(ssim, l1_sum, sq_err_sum)``, each
    ``[B]``: the training loss's D-SSIM and L1 terms and the squared error of
    ``pred.clamp(0, 1)`` for its PSNR, from one pass (``gavatar_cl.ops.ssim.photometric``).

    ``pipeline(fn)`` wraps a function that calls several stages, so that tensors from
    another torch device cross to where the backend computes once around all of them,
    not at every stage: the opencl backend stages them through host memory (results and
    gradients go back), the torch backend computes where they are (``fn`` unchanged).
    """

    project: Callable
    bin_gaussians: Callable
    blend: Callable
    radix_sort: Callable
    lbs: Callable
    ssim: Callable
    photometric: Callable
    pipeline: Callable[[Callable], Callable]


_STAGES = {
    "opencl": Stages(project=_ops_project.project, bin_gaussians=_ops_bin.bin_gaussians,
                     blend=_ops_blend.blend, radix_sort=_ops_sort.radix_sort,
                     lbs=_ops_lbs.lbs, ssim=_ops_ssim.ssim,
                     photometric=_ops_ssim.photometric,
                     pipeline=_ops_pipeline.pipeline),
    "torch": Stages(project=_ref_project.project, bin_gaussians=_ref_bin.bin_gaussians,
                    blend=_ref_blend.blend, radix_sort=_ref_sort.radix_sort,
                    lbs=_ref_lbs.lbs, ssim=_ref_ssim.ssim,
                    photometric=_ref_ssim.photometric, pipeline=_ref_pipeline.pipeline),
}


def set_backend(name: str) -> None:
    """Use ``name`` ("opencl" or "torch") for every later call that does not say otherwise."""
    global _current
    _current = _check(name, "set_backend(name)")


def get_backend() -> str:
    """The backend in force: set_backend's, else GAVATAR_BACKEND, else "opencl"."""
    if _current is not None:
        return _current
    return _check(os.environ.get("GAVATAR_BACKEND", "opencl"), "GAVATAR_BACKEND")


def resolve(backend: str | None) -> str:
    """``backend`` if given (validated), else the one in force."""
    return get_backend() if backend is None else _check(backend, "backend")


def stages(backend: str | None = None) -> Stages:
    """The stages of ``backend`` ("opencl" or "torch"; None: the one in force)."""
    return _STAGES[resolve(backend)]


def _check(name: str, what: str) -> str:
    name = str(name).strip().lower()
    if name not in BACKENDS:
        raise ValueError(f"{what} must be one of {BACKENDS}, got {name!r}")
    return name
