"""CPU/CUDA Gaussian splatting: ``rasterize`` (pinhole + orthographic) and a 3DGS trainer.

Importing this package compiles nothing: the numba kernels are compiled (or loaded from the
on-disk cache) on the first CPU ``rasterize`` call.
"""

from worker.splat.rasterization import rasterize
from worker.splat.sh import eval_sh, rgb_to_sh, sh_to_colors

__all__ = ["eval_sh", "rasterize", "rgb_to_sh", "sh_to_colors"]
