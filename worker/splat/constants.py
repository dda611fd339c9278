"""The rasterizer's constants, one definition for every backend: the numba kernels
(``_kernels``, ``_cpu``), the pure-torch twin (``_torch_impl``) and gsplat (``_gsplat``, which
takes ``EPS2D`` and ``TILE`` as arguments; its CUDA kernels hard-code the same alpha and
transmittance thresholds, the values of 3DGS).

numba freezes these into the machine code it caches on disk (``cache=True``), and that cache
is keyed on ``_kernels.py``'s own timestamp: after changing a value or ``fov_limits`` here, touch
``worker/splat/_kernels.py`` so the kernels recompile.
"""

from __future__ import annotations

TILE = 16  # pixels per side of a compositing tile
ALPHA_MAX = 0.99  # a Gaussian's alpha is clamped to this
ALPHA_MIN = 1.0 / 255.0  # below this a Gaussian is skipped for the pixel
T_EPS = 1e-4  # a pixel stops before the Gaussian that would take its transmittance below this
EPS2D = 0.3  # low-pass dilation of the 2D covariance, pixels^2 (3DGS)
FOV_CLAMP = 0.3  # pinhole Jacobian is evaluated no further than 30% of the FOV outside the image


def fov_limits(width: int, height: int, fx: float, fy: float, cx: float,
               cy: float) -> tuple[float, float, float, float]:
    """How far left, right, up and down (in x/z, y/z) the pinhole Jacobian is evaluated:
    the image's extent plus ``FOV_CLAMP`` of the half field of view (plain arithmetic, so the
    numba kernels compile it and the torch twin calls it on tensors)."""
    tanx = 0.5 * width / fx
    tany = 0.5 * height / fy
    return (cx / fx + FOV_CLAMP * tanx, (width - cx) / fx + FOV_CLAMP * tanx,
            cy / fy + FOV_CLAMP * tany, (height - cy) / fy + FOV_CLAMP * tany)
