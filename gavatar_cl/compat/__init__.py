"""Drop-in replacements for the CUDA packages that 3DGS-style code imports."""

from __future__ import annotations

import sys

from gavatar_cl.compat import diff_gaussian_rasterization


def install() -> None:
    """Register ``diff_gaussian_rasterization`` so unchanged code imports ours."""
    sys.modules["diff_gaussian_rasterization"] = diff_gaussian_rasterization


__all__ = ["install", "diff_gaussian_rasterization"]
