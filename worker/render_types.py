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


class LazyRender:
    """A ``Render`` of ``camera`` drawn on first use: the T=0 views at further extents, which
    a sweep that stops early never matches (``RefinementConfig.extent_stop``)."""

    def __init__(self, renderer: SceneRenderer, camera: VirtualCamera) -> None:
        self._renderer, self._camera = renderer, camera
        self._render: Render | None = None

    def get(self) -> Render:
        if self._render is None:
            self._render = self._renderer.render(self._camera)
        return self._render

    @property
    def image(self) -> np.ndarray:
        return self.get().image

    @property
    def mask(self) -> np.ndarray:
        return self.get().mask

    @property
    def source(self) -> str:
        return self.get().source

    @property
    def drawn(self) -> bool:
        return self._render is not None
