"""The tile side of matching verification, made once at index time.

Every query verifies its candidates' local features; decoding, resizing and describing each
tile anew per query is work the gallery can do once (``geoloc index-gallery``). What a tile's
keypoints depend on is its *recipe*: the working size and the matcher settings that act before
description (feature budget, tile blur, CLAHE), and OpenCV's version (SIFT's output is not
promised across releases). Features are kept per recipe, under a folder named by its digest, so
a job matching with other settings never reads features made for different ones; it extracts
its own, as before. One file per vector row: rows are never reused (``worker.gallery.files``),
so a removed tile's file can only be garbage, never another tile's.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import zipfile
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from worker.localize.matching_verification import (
    LocalFeatures,
    MatchingConfig,
    SiftKeypoints,
    detect_sift,
    tile_view,
)
from worker.options import DEFAULTS

log = logging.getLogger(__name__)

LOCAL_FEATURES_DIR = "local_features"
RECIPE_FILE = "recipe.json"


@dataclass(frozen=True)
class TileRecipe:
    size: int  # px, the tile side verification matches at (the render size)
    max_features: int
    tile_blur: float
    clahe: bool
    opencv: str = cv2.__version__

    @classmethod
    def of(cls, size: int, config: MatchingConfig) -> TileRecipe:
        return cls(int(size), config.max_features, float(config.tile_blur), bool(config.clahe))

    @property
    def key(self) -> str:
        digest = hashlib.sha256(json.dumps(asdict(self), sort_keys=True).encode()).hexdigest()
        return f"sift{self.size}-{digest[:12]}"

    def matching(self) -> MatchingConfig:
        """A matcher config whose extraction settings are this recipe's."""
        return MatchingConfig(max_features=self.max_features, tile_blur=self.tile_blur,
                              clahe=self.clahe)

    def extract(self, rgb: np.ndarray) -> SiftKeypoints:
        """The tile's keypoints by this recipe, from the full-size RGB image."""
        return detect_sift(tile_view(rgb, self.size), None, self.matching(), tile=True)


def default_recipe() -> TileRecipe:
    """The recipe of a job with no options (the option table's render size and matcher)."""
    return TileRecipe.of(DEFAULTS["render_size"], MatchingConfig())


class LocalFeatureStore:
    """``<gallery>/local_features/<recipe key>/<row>.npz`` and the recipe beside them."""

    def __init__(self, gallery_dir: Path) -> None:
        self.root = Path(gallery_dir) / LOCAL_FEATURES_DIR

    def _path(self, recipe: TileRecipe, row: int) -> Path:
        return self.root / recipe.key / f"{int(row)}.npz"

    def has(self, recipe: TileRecipe, row: int) -> bool:
        return self._path(recipe, row).is_file()

    def write(self, recipe: TileRecipe, row: int, kps: SiftKeypoints) -> None:
        folder = self.root / recipe.key
        if not (folder / RECIPE_FILE).is_file():
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f"{RECIPE_FILE}.tmp"
            tmp.write_text(json.dumps(asdict(recipe), indent=1))
            os.replace(tmp, folder / RECIPE_FILE)
        path = self._path(recipe, row)
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:  # np.savez would append ".npz" to a temporary name
            np.savez_compressed(f, keypoints=kps.keypoints, raw=kps.raw, angles=kps.angles,
                     sizes=kps.sizes)
        os.replace(tmp, path)  # atomic: a killed index run never leaves half a file

    def read(self, recipe: TileRecipe, row: int) -> LocalFeatures | None:
        """The stored features, or None when this recipe has none for the row (or the file
        is unreadable: the caller then extracts, which is always correct)."""
        path = self._path(recipe, row)
        if not path.is_file():
            return None
        try:
            with np.load(path) as z:
                kps = SiftKeypoints(z["keypoints"], z["raw"], z["angles"], z["sizes"])
            ok = kps.raw.dtype == np.uint8 and kps.raw.shape[1:] == (128,) and (
                len(kps.raw) == len(kps.keypoints) == len(kps.angles) == len(kps.sizes))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error):
            ok = False
        if not ok:
            log.warning("unreadable tile features %s; extracting them again", path)
            return None
        return kps.features()

    def discard(self, rows: list[int]) -> None:
        """Drop the features of removed rows under every recipe."""
        for folder in self.root.glob("*/") if self.root.is_dir() else []:
            for r in rows:
                (folder / f"{int(r)}.npz").unlink(missing_ok=True)

    def recipes(self) -> list[dict]:
        """The recipes this gallery holds features for, with how many tiles each."""
        out = []
        for folder in sorted(self.root.glob("*/")) if self.root.is_dir() else []:
            try:
                recipe = json.loads((folder / RECIPE_FILE).read_text())
            except (OSError, ValueError):
                continue
            out.append({**recipe, "key": folder.name,
                        "tiles": sum(1 for _ in folder.glob("*.npz"))})
        return out


__all__ = ["LOCAL_FEATURES_DIR", "LocalFeatureStore", "TileRecipe", "default_recipe"]
