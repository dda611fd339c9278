"""What a renderer of the scene gives back, below every renderer and every user of renders.

The splat renderer (``worker.localize.adapters.SplatRenderer``) and the ground mosaic
(``worker.ground_mosaic``) both make a ``Render`` at a ``VirtualCamera``; the refinement loop
(``worker.localize.refinement``) only needs that interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from worker.virtual_camera import VirtualCamera


@dataclass(frozen=True)
class Render:
    image: np.ndarray  # [H, W, 3] uint8 RGB
    mask: np.ndarray  # [H, W] bool: pixels the scene actually covers
    source: str = "splat"  # what drew it: "splat" or "mosaic" (named in match pictures)


class SceneRenderer(Protocol):
    def render(self, camera: VirtualCamera) -> Render: ...
