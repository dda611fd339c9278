"""Verification's tile side: local features read from the index (made by `geoloc index-gallery`)
against extracting them per query (decode, resize, SIFT), the baseline, in the same run.

    python bench/tile_features.py --data-dir /tmp/u1652/run/data [--tiles 100]

Prints ms per tile for both and their ratio, and checks that both give the same features.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]


def main() -> None:
    import numpy as np

    from service.config import Settings
    from service.jobs.gallery import open_gallery
    from worker.gallery.local_features import default_recipe
    from worker.localize.adapters import GalleryTiles

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="an indexed gallery's folder")
    ap.add_argument("--tiles", type=int, default=100)
    args = ap.parse_args()
    gallery = open_gallery(Settings(data_dir=args.data_dir))
    recipe = default_recipe()
    ids = [t for t in gallery.tile_ids() if gallery.has_tile_features(t, recipe)][: args.tiles]
    if not ids:
        sys.exit(f"no tile of {args.data_dir} has features of recipe {recipe.key}: "
                 "run `geoloc index-gallery` on its folder again")
    config = recipe.matching()

    def per_tile(fn) -> tuple[float, list]:  # type: ignore[no-untyped-def]
        t0 = time.perf_counter()
        out = [fn(t) for t in ids]
        return (time.perf_counter() - t0) / len(ids) * 1000, out

    stored_ms, stored = per_tile(lambda t: GalleryTiles(gallery).tile_features(
        t, recipe.size, config))
    # A new GalleryTiles per tile: no image cache, as a query meets each candidate once.
    from worker.localize import adapters

    def extract(t: str):  # type: ignore[no-untyped-def]
        tiles = GalleryTiles(gallery)
        return adapters.extract_local_features(tiles.tile_image(t, recipe.size), None, config,
                                               tile=True)

    fresh_ms, fresh = per_tile(extract)
    same = all(np.array_equal(a.descriptors, b.descriptors)
               and np.array_equal(a.keypoints, b.keypoints)
               for a, b in zip(stored, fresh, strict=True))
    kps = np.mean([len(f.keypoints) for f in stored])
    print(f"{len(ids)} tiles, {kps:.0f} keypoints each on average, recipe {recipe.key}")
    print(f"read from the index: {stored_ms:.1f} ms/tile")
    print(f"extracted per query (baseline): {fresh_ms:.1f} ms/tile")
    print(f"ratio: {fresh_ms / stored_ms:.1f}x faster; identical features: {same}")


if __name__ == "__main__":
    main()
