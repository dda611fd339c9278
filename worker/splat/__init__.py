"""CPU/CUDA Gaussian splatting: ``rasterize`` (pinhole + orthographic) and a 3DGS trainer.

Importing this package compiles nothing: the numba kernels are compiled (or loaded from the
on-disk cache) on the first CPU ``rasterize`` call.
"""

from worker.splat.cameras import camera_centre, intrinsics, look_at
from worker.splat.losses import SSIM, psnr
from worker.splat.model import GaussianModel
from worker.splat.rasterization import rasterize
from worker.splat.sh import eval_sh, rgb_to_sh, sh_to_colors
from worker.splat.trainer import DEFAULT_ITERATIONS, TrainConfig, TrainView, train

__all__ = [
    "DEFAULT_ITERATIONS",
    "SSIM",
    "GaussianModel",
    "TrainConfig",
    "TrainView",
    "camera_centre",
    "eval_sh",
    "intrinsics",
    "look_at",
    "psnr",
    "rasterize",
    "rgb_to_sh",
    "sh_to_colors",
    "train",
]
