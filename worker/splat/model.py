"""Gaussian splat model: raw (optimised) parameters, initialisation, rendering, 3DGS .ply I/O."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worker.splat.rasterization import Backend, CameraModel, rasterize
from worker.splat.sh import num_sh_bases, rgb_to_sh, sh_to_colors


@dataclass
class GaussianModel:
    """Parameters in the space they are optimised in (as stored in 3DGS .ply files).

    Scales are log, opacities are logits, colours are SH coefficients with ``sh_dc`` [N, 1, 3]
    and ``sh_rest`` [N, (max_sh_degree + 1)^2 - 1, 3]; ``sh_degree`` is the active degree.
    """

    means: torch.Tensor  # [N, 3]
    quats: torch.Tensor  # [N, 4] (w, x, y, z), not necessarily unit
    log_scales: torch.Tensor  # [N, 3]
    logit_opacities: torch.Tensor  # [N]
    sh_dc: torch.Tensor  # [N, 1, 3]
    sh_rest: torch.Tensor  # [N, K - 1, 3]
    sh_degree: int = 0

    @property
    def num_gaussians(self) -> int:
        return int(self.means.shape[0])

    @property
    def max_sh_degree(self) -> int:
        return int(round(math.sqrt(self.sh_rest.shape[1] + 1))) - 1

    def params(self) -> dict[str, torch.Tensor]:
        return {
            "means": self.means,
            "quats": self.quats,
            "log_scales": self.log_scales,
            "logit_opacities": self.logit_opacities,
            "sh_dc": self.sh_dc,
            "sh_rest": self.sh_rest,
        }

    def colors(
        self, viewmat: torch.Tensor, camera_model: CameraModel = "pinhole"
    ) -> torch.Tensor:  # [N, 3]
        if self.sh_degree == 0:
            return sh_to_colors(self.sh_dc, self.means, viewmat, 0)
        k = num_sh_bases(self.sh_degree)
        sh = torch.cat([self.sh_dc, self.sh_rest[:, : k - 1]], dim=1)
        return sh_to_colors(sh, self.means, viewmat, self.sh_degree, camera_model)

    def render(
        self,
        viewmat: torch.Tensor,  # [4, 4]
        K: torch.Tensor,  # [3, 3]
        width: int,
        height: int,
        camera_model: CameraModel = "pinhole",
        background: torch.Tensor | None = None,  # [3]
        backend: Backend = "auto",
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        """``rasterize`` with this model's activated parameters; image [H,W,3], alpha [H,W,1]."""
        return rasterize(
            self.means,
            self.quats,
            torch.exp(self.log_scales),
            torch.sigmoid(self.logit_opacities),
            self.colors(viewmat, camera_model),
            viewmat,
            K,
            width,
            height,
            camera_model=camera_model,
            background=background,
            backend=backend,
        )

    @classmethod
    def from_points(
        cls,
        xyz: np.ndarray | torch.Tensor,  # [N, 3]
        rgb: np.ndarray | torch.Tensor,  # [N, 3] in 0..1
        max_sh_degree: int = 3,
        initial_opacity: float = 0.1,
    ) -> GaussianModel:
        """3DGS initialisation from an SfM point cloud.

        Isotropic scales = RMS distance to the 3 nearest neighbours, identity rotations,
        opacity 0.1, DC colour from ``rgb`` and zero higher SH bands.
        """
        from scipy.spatial import cKDTree

        pts = np.asarray(xyz, dtype=np.float64)
        cols = np.asarray(rgb, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3 or cols.shape != pts.shape:
            raise ValueError(f"xyz and rgb must both be [N, 3], got {pts.shape}, {cols.shape}")
        if pts.shape[0] < 2:
            raise ValueError("need at least 2 points to initialise Gaussians")
        k = min(4, pts.shape[0])
        dist, _ = cKDTree(pts).query(pts, k=k)
        d2 = np.mean(dist[:, 1:] ** 2, axis=1)
        scale = np.sqrt(np.maximum(d2, 1e-14)).astype(np.float32)
        n = pts.shape[0]
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1.0
        return cls(
            means=torch.from_numpy(pts.astype(np.float32)),
            quats=quats,
            log_scales=torch.from_numpy(np.log(scale))[:, None].repeat(1, 3),
            logit_opacities=torch.full((n,), math.log(initial_opacity / (1 - initial_opacity))),
            sh_dc=rgb_to_sh(torch.from_numpy(cols))[:, None, :],
            sh_rest=torch.zeros(n, num_sh_bases(max_sh_degree) - 1, 3),
            sh_degree=0,
        )

    def save_ply(self, path: str | Path) -> None:
        """Standard 3DGS layout, readable by common splat viewers."""
        from plyfile import PlyData, PlyElement

        n = self.num_gaussians
        f_rest = self.sh_rest.detach().transpose(1, 2).reshape(n, -1)  # channel-major, as 3DGS
        cols = [
            self.means.detach(),
            torch.zeros(n, 3),
            self.sh_dc.detach().reshape(n, 3),
            f_rest,
            self.logit_opacities.detach()[:, None],
            self.log_scales.detach(),
            self.quats.detach(),
        ]
        data = torch.cat(cols, dim=1).to(torch.float32).numpy()
        names = (
            ["x", "y", "z", "nx", "ny", "nz"]
            + [f"f_dc_{i}" for i in range(3)]
            + [f"f_rest_{i}" for i in range(f_rest.shape[1])]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
        )
        rec = np.empty(n, dtype=[(nm, "f4") for nm in names])
        for i, nm in enumerate(names):
            rec[nm] = data[:, i]
        PlyData([PlyElement.describe(rec, "vertex")]).write(str(path))

    @classmethod
    def load_ply(cls, path: str | Path) -> GaussianModel:
        from plyfile import PlyData

        v = PlyData.read(str(path))["vertex"]
        names = [p.name for p in v.properties]

        def cols(prefix: str, count: int) -> torch.Tensor:
            if count == 0:
                return torch.zeros(len(v["x"]), 0)
            return torch.from_numpy(
                np.stack([np.asarray(v[f"{prefix}{i}"], np.float32) for i in range(count)], 1)
            )

        n_rest = sum(nm.startswith("f_rest_") for nm in names)
        k = n_rest // 3 + 1
        degree = int(round(math.sqrt(k))) - 1
        if (degree + 1) ** 2 != k or n_rest % 3:
            raise ValueError(f"{path}: {n_rest} f_rest_* properties is not a valid SH layout")
        n = len(v["x"])
        rest = cols("f_rest_", n_rest).reshape(n, 3, k - 1).transpose(1, 2).contiguous()
        return cls(
            means=torch.from_numpy(
                np.stack([np.asarray(v[c], np.float32) for c in "xyz"], 1)
            ),
            quats=cols("rot_", 4),
            log_scales=cols("scale_", 3),
            logit_opacities=torch.from_numpy(np.asarray(v["opacity"], np.float32)),
            sh_dc=cols("f_dc_", 3)[:, None, :],
            sh_rest=rest,
            sh_degree=degree,
        )
