"""Image metrics: PSNR, SSIM, LPIPS (from local weights) and the comparison grid."""

from gavatar_cl.eval.lpips import LPIPS, LPIPSWeightsError
from gavatar_cl.eval.metrics import psnr, ssim, write_grid

__all__ = ["LPIPS", "LPIPSWeightsError", "psnr", "ssim", "write_grid"]
