"""Image metrics and evaluation of trained runs."""

from gavatar_cl.eval.lpips import LPIPS, LPIPSWeightsError
from gavatar_cl.eval.metrics import evaluate_run, psnr, ssim, write_grid

__all__ = ["LPIPS", "LPIPSWeightsError", "evaluate_run", "psnr", "ssim", "write_grid"]
