"""The project's objects seen through the refinement's interfaces: the FAISS gallery as a
``TileGallery``, a trained splat model as a ``SceneRenderer``."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from worker.gallery.local_features import TileRecipe
from worker.geo import distance_m
from worker.images import read_image
from worker.localize.geofix import TileGeoRef
from worker.localize.ground_consensus import containing_tile
from worker.localize.matching_verification import (
    LocalFeatures,
    MatchingConfig,
    extract_local_features,
    tile_view,
)
from worker.localize.refinement import Hit
from worker.localize.run import PipelineError
from worker.render_types import Render
from worker.virtual_camera import VirtualCamera

if TYPE_CHECKING:
    from worker.gallery.store import Gallery
    from worker.splat.model import GaussianModel


class GalleryTiles:
    """The FAISS gallery seen through the refinement's ``TileGallery`` interface."""

    def __init__(self, gallery: Gallery, prior: dict[str, float] | None = None) -> None:
        self.gallery = gallery
        self.prior = prior
        self._images: dict[tuple[str, int], np.ndarray] = {}
        self._refs: dict[str, TileGeoRef | None] = {}
        self._footprints: list[tuple[str, TileGeoRef]] | None = None

    def _near_prior(self, meta: dict[str, Any]) -> bool:
        p = self.prior
        assert p is not None
        if meta.get("lat") is None or meta.get("lon") is None:
            return False  # a tile we cannot place cannot be inside the search area
        return distance_m(p["lat"], p["lon"], meta["lat"], meta["lon"]) <= p["radius_m"]

    def search(self, vectors: np.ndarray, k: int) -> list[list[Hit]]:
        if self.prior is None:
            rows = self.gallery.search(vectors, k)
            return [[Hit(h.tile_id, h.score) for h in row] for row in rows]
        # Over-fetch, then keep the tiles inside the prior's radius.
        rows = self.gallery.search(vectors, min(len(self.gallery), max(20 * k, 1000)))
        return [
            [Hit(h.tile_id, h.score) for h in row if self._near_prior(h.metadata)][:k]
            for row in rows
        ]

    def vectors_of(self, tile_ids: Sequence[str]) -> np.ndarray:
        return self.gallery.vectors_of(list(tile_ids))

    def tile_image(self, tile_id: str, size: int) -> np.ndarray:
        key = (tile_id, size)
        if key not in self._images:
            path = self.gallery.image_path(tile_id)
            bgr = read_image(path)
            if bgr is None:
                raise PipelineError(f"gallery tile {tile_id}: cannot read {path}")
            self._images[key] = tile_view(bgr[..., ::-1], size)
        return self._images[key]

    def tile_features(self, tile_id: str, size: int, config: MatchingConfig) -> LocalFeatures:
        # Made once by `geoloc index-gallery` when the gallery holds this recipe's, else now.
        stored = self.gallery.tile_features(tile_id, TileRecipe.of(size, config))
        if stored is not None:
            return stored
        return extract_local_features(self.tile_image(tile_id, size), None, config, tile=True)

    def georef(self, tile_id: str) -> TileGeoRef | None:
        # Verification asks for the same candidates at every iteration: one read each.
        if tile_id not in self._refs:
            self._refs[tile_id] = _georef(self.gallery.metadata(tile_id))
        return self._refs[tile_id]

    def containing(self, lat: float, lon: float) -> str | None:
        """The tile whose footprint holds (lat, lon) nearest its middle, of the whole gallery
        (or of the prior's area; read once per query)."""
        if self._footprints is None:
            self._footprints = [
                (t, ref) for t, m in self.gallery.all_metadata().items()
                if (self.prior is None or self._near_prior(m)) and (ref := _georef(m))
            ]
        return containing_tile((lat, lon), self._footprints)


def _georef(meta: dict[str, Any]) -> TileGeoRef | None:
    return TileGeoRef.from_row(meta.get("lat"), meta.get("lon"), meta.get("extent_m"),
                               meta.get("rotation"))


class SplatRenderer:
    """Orthographic renders of a trained splat model at a virtual camera."""

    def __init__(self, model: GaussianModel, size: int) -> None:
        self.model, self.size = model, size

    def render(self, camera: VirtualCamera) -> Render:
        import torch

        with torch.no_grad():
            viewmat = torch.tensor(camera.to_viewmat(), dtype=torch.float32)
            K = torch.tensor(camera.K(self.size, self.size), dtype=torch.float32)
            img, alpha, _ = self.model.render(viewmat, K, self.size, self.size, "ortho")
        rgb = (img.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        return Render(rgb, alpha[..., 0].numpy() > 0.5)
