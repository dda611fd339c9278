"""The scene's surface from its trained splats: heights under a virtual camera, depth per view.

The ground mosaic warps the drone photos onto the RANSAC ground plane, which is right for roads
and lawns and wrong for everything that stands on them: a 40 m building seen from twelve sides
lands in twelve places. With a surface, each top-down pixel is the point where the splats are
(height above the plane, from an orthographic render of the Gaussians' heights), and a drone
view only lends it colour where that point is not hidden behind something nearer to the view
(its depth, from a pinhole render of the Gaussians' depths) — a true orthophoto.

Both maps are the rasterizer's alpha-weighted mean of a per-Gaussian value (``rasterize`` takes
any number of colour channels), divided by the alpha.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from worker.virtual_camera import VirtualCamera


@dataclass(frozen=True)
class SurfaceConfig:
    min_alpha: float = 0.5  # below it a pixel has no surface (height 0, no occluder)
    depth_scale: float = 0.5  # drone-view depth maps at this fraction of the image size
    # A point is seen by a view when its depth is within this fraction of the view's own
    # depth there: composited splat depth lies in front of an oblique surface by up to a few
    # per cent (the nearest overlapping Gaussian wins), so a tight tolerance drops what is seen.
    occlusion_tol: float = 0.06


class SplatSurface:
    """Heights and view depths of a ``GaussianModel`` in the scene frame ``frame`` (z up)."""

    def __init__(self, model: object, frame: np.ndarray, config: SurfaceConfig | None = None):
        import torch

        self.model = model
        self.frame = np.asarray(frame, float)
        self.config = config or SurfaceConfig()
        means = model.means.detach().double()  # type: ignore[attr-defined]
        f = torch.tensor(self.frame, dtype=torch.float64)
        self._height = (means @ f[2, :3] + f[2, 3]).float()[:, None]  # scene z of each Gaussian
        self._means = means.float()
        self._depth_cache: dict[int, np.ndarray] = {}

    def _mean_value(self, values: object, viewmat: np.ndarray, K: np.ndarray, width: int,
                    height: int, camera_model: str) -> np.ndarray:
        import torch

        from worker.splat.rasterization import rasterize

        m = self.model
        with torch.no_grad():
            img, alpha, _ = rasterize(
                m.means, m.quats, torch.exp(m.log_scales),  # type: ignore[attr-defined]
                torch.sigmoid(m.logit_opacities), values,  # type: ignore[attr-defined]
                torch.tensor(viewmat, dtype=torch.float32), torch.tensor(K, dtype=torch.float32),
                width, height, camera_model=camera_model,  # type: ignore[arg-type]
            )
        a = alpha[..., 0].numpy()
        out = np.full(a.shape, np.nan, np.float32)
        ok = a >= self.config.min_alpha
        out[ok] = img[..., 0].numpy()[ok] / a[ok]
        return out

    def heights(self, camera: VirtualCamera, size: int) -> np.ndarray:
        """[size, size] height above the ground plane under each pixel of ``camera``
        (0 where the splats leave the pixel empty)."""
        h = self._mean_value(self._height, camera.to_viewmat(), camera.K(size, size), size, size,
                             "ortho")
        return np.nan_to_num(h, nan=0.0)

    def depth(self, index: int, viewmat: np.ndarray, K: np.ndarray, width: int,
              height: int) -> tuple[np.ndarray, float]:
        """Depth map of drone view ``index`` at ``depth_scale`` of its size (inf where empty)
        and that scale; computed once per view."""
        import torch

        s = self.config.depth_scale
        if index not in self._depth_cache:
            vm = torch.tensor(viewmat, dtype=torch.float32)
            z = (self._means @ vm[2, :3] + vm[2, 3])[:, None]
            Ks = np.array(K, float).copy()
            Ks[:2] *= s
            d = self._mean_value(z, viewmat, Ks, max(1, round(width * s)),
                                 max(1, round(height * s)), "pinhole")
            self._depth_cache[index] = np.nan_to_num(d, nan=np.inf)
        return self._depth_cache[index], s
