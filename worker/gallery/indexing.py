"""Stage function: scan a tile folder, extract vectors, add new tiles to the gallery.

Plain function (hloc-style) so the ``geoloc index-gallery`` command and a Celery task call the
same code (through ``service.jobs.gallery.index_gallery``, which fills in the settings).
Already-indexed tiles are skipped, so a re-run is idempotent and an interrupted run resumes;
every chunk is committed as it completes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from worker.features import FeatureExtractor, get_extractor
from worker.gallery.ingest import Issue, Layout, TileRecord, scan_gallery
from worker.gallery.local_features import TileRecipe
from worker.gallery.store import Gallery, GalleryError

log = logging.getLogger(__name__)

CHUNK = 256  # tiles per extract + commit


@dataclass
class IndexSummary:
    root: Path
    layout: str
    extractor_id: str
    found: int = 0
    added: int = 0
    skipped: int = 0  # already in the gallery
    failed: int = 0  # unreadable images
    without_geo: int = 0  # indexed tiles that have no lat/lon
    features_added: int = 0  # tiles indexed before that got their local features now
    issues: list[Issue] = field(default_factory=list)
    total_in_gallery: int = 0

    def lines(self, max_issues: int = 20) -> list[str]:
        out = [
            f"{self.root} ({self.layout}): {self.found} tiles found; added {self.added}, "
            f"skipped {self.skipped} already indexed, failed {self.failed}; "
            f"gallery now holds {self.total_in_gallery} tiles (extractor {self.extractor_id})"
        ]
        if self.features_added:
            out.append(f"local features added to {self.features_added} tiles indexed before")
        if self.without_geo:
            out.append(f"{self.without_geo} added tiles have no geo-reference (retrieval only)")
        if self.issues:
            out.append(f"{len(self.issues)} problem(s):")
            out += [f"  {i}" for i in self.issues[:max_issues]]
            if len(self.issues) > max_issues:
                out.append(f"  ... and {len(self.issues) - max_issues} more")
        return out


def read_rgb(path: Path) -> np.ndarray | None:
    """The image as HxWx3 uint8 RGB, or None when OpenCV cannot decode it."""
    data = np.fromfile(path, np.uint8) if path.is_file() else np.zeros(0, np.uint8)
    im = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    return None if im is None else np.ascontiguousarray(im[..., ::-1])


def _read_chunk(tiles: list[TileRecord], issues: list[Issue]) -> tuple[list, list]:
    ok, images = [], []
    for t in tiles:
        im = read_rgb(t.path)
        if im is None:
            issues.append(Issue(t.path.name, "unreadable image; tile skipped"))
        else:
            ok.append(t)
            images.append(im)
    return ok, images


def _extractor(gallery: Gallery, name: str, device: str, weights: Path | str | None,
               options: dict[str, Any]) -> FeatureExtractor:
    """The gallery's own extractor, or a new one for an empty gallery; never a mix."""
    if gallery.extractor_name is None:
        return get_extractor(name, weights, device, weights_dir=gallery.weights_dir, **options)
    if name != gallery.extractor_name:
        raise GalleryError(
            f"this gallery was indexed with extractor {gallery.extractor_name!r}; refusing to "
            f"mix in {name!r} vectors (remove {gallery.dir} and its tiles to re-index)"
        )
    return gallery.load_extractor(device=device, weights=weights, **options)


def _backfill(gallery: Gallery, tiles: list[TileRecord], recipe: TileRecipe,
              issues: list[Issue]) -> int:
    """Local features for tiles indexed before ``recipe``'s existed; returns how many."""
    added = 0
    for i in range(0, len(tiles), CHUNK):
        ok, images = _read_chunk(tiles[i : i + CHUNK], issues)
        added += gallery.add_tile_features(
            recipe, {t.tile_id: im for t, im in zip(ok, images, strict=True)})
    return added


def index_gallery(
    gallery: Gallery,
    path: Path | str,
    layout: Layout | None = None,
    csv: Path | str | None = None,
    extractor: str | None = None,
    *,
    device: str = "cpu",
    weights: Path | str | None = None,
    progress: Callable[[int], Any] | None = None,
    extractor_options: dict[str, Any] | None = None,
    tile_features: TileRecipe | None = None,
) -> IndexSummary:
    """Add the tiles under ``path`` to ``gallery``; returns what happened.

    ``extractor`` defaults to the gallery's own (it must match when the gallery has tiles);
    ``tile_features``: also store each tile's local features by that recipe (verification's
    tile side), for the new tiles and for tiles indexed before without them; ``progress(n)``
    is called after each chunk of n tiles. Raises ``GalleryInputError`` for unusable input,
    ``GalleryError`` / ``ExtractorError`` for a mismatched extractor.
    """
    scan = scan_gallery(path, layout, csv)
    name = extractor or gallery.extractor_name
    if name is None:
        raise GalleryError("name the extractor: the gallery is empty and records none yet")
    log.info(
        "index %s (%s, csv=%s) with %s on %s", scan.root, scan.layout, scan.csv_path, name, device
    )
    ext = _extractor(gallery, name, device, weights, extractor_options or {})

    issues = list(scan.issues)
    new = [t for t in scan.tiles if t.tile_id not in gallery]
    summary = IndexSummary(scan.root, scan.layout, "", found=len(scan.tiles), issues=issues)
    summary.skipped = len(scan.tiles) - len(new)
    # Tiles indexed before this recipe's features existed get them now (an upgrade path).
    backfill = [] if tile_features is None else [
        t for t in scan.tiles if t.tile_id in gallery
        and not gallery.has_tile_features(t.tile_id, tile_features)
    ]

    if new and not ext.is_fitted:
        # Vocabulary from the tiles being indexed (the gallery is empty): a spread-out subset.
        limit = int(getattr(getattr(ext, "config", None), "fit_max_images", 400))
        pick = sorted({int(i) for i in np.linspace(0, len(new) - 1, min(len(new), limit))})
        fit_images = [im for i in pick if (im := read_rgb(new[i].path)) is not None]
        if not fit_images:
            raise GalleryError("no readable tile image to fit the extractor's vocabulary on")
        ext.fit(fit_images)

    try:
        for i in range(0, len(new), CHUNK):
            chunk = new[i : i + CHUNK]
            ok, images = _read_chunk(chunk, issues)
            summary.failed += len(chunk) - len(ok)
            if ok:
                vectors = ext.extract(images)
                # The index file is written once at the end (a large index per chunk would
                # dominate); vectors and rows are durable per chunk, so a crash only costs an
                # index rebuild on the next open.
                gallery.add(ok, vectors, ext, extractor_options, persist_index=False)
                if tile_features is not None:
                    gallery.add_tile_features(
                        tile_features, {t.tile_id: im for t, im in zip(ok, images, strict=True)})
                summary.added += len(ok)
                summary.without_geo += sum(t.lat is None for t in ok)
            if progress is not None:
                progress(len(chunk))
        if tile_features is not None:
            summary.features_added = _backfill(gallery, backfill, tile_features, issues)
    finally:
        if summary.added:
            gallery.flush()
    summary.extractor_id = gallery.extractor_id or (ext.id if ext.is_fitted else name)
    summary.total_in_gallery = len(gallery)
    return summary
