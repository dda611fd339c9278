"""Why the true tile fails to verify: inliers of the true tile against the best wrong tile, per
scene of a finished suite run, for several render variants of the T=0 camera.

    python bench/verify_diag.py --out /work/suite/dev --key it400_g300000_v30 [--scenes 8]

Each variant is a (extent factor, render size) pair; the render is matched to every gallery tile
of the same town (and the true one) with the production matching verification. Prints per scene
and per variant: true-tile inliers, best wrong inliers, and whether the true tile is the top.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--key", default="it400_g300000_v30")
    ap.add_argument("--variants", nargs="+", default=["1x384", "2x384", "3x384", "1x192", "2x192"])
    ap.add_argument("--settings", nargs="*")
    ap.add_argument("--per-setting", type=int, default=4)
    args = ap.parse_args()
    os.environ["GEOLOC_DATA_DIR"] = str(args.out / "data")
    import numpy as np

    from service.config import get_settings
    from worker.gallery.store import Gallery
    from worker.localize.matching_verification import (
        MatchingConfig,
        TileFeatureCache,
        extract_local_features,
        match_features,
    )
    from worker.pipeline import GalleryTiles, SplatRenderer, _reuse

    gallery = Gallery.open(get_settings())
    tiles = GalleryTiles(gallery)
    gt = json.loads((args.out / "merged" / "test" / "ground_truth.json").read_text())["scenes"]
    cfg = MatchingConfig(min_inliers=15)
    cache = TileFeatureCache(2048)
    count: dict[str, int] = {}
    summary: dict[str, list] = {v: [] for v in args.variants}
    for sid in sorted(gt):
        setting = sid.split(".")[0]
        if args.settings and setting not in args.settings:
            continue
        if count.get(setting, 0) >= args.per_setting:
            continue
        recon = args.out / "work" / sid / args.key / "recon"
        stamp = recon / "pipeline_stamp.json"
        if not stamp.is_file():
            continue
        record, model = _reuse(recon, json.loads(stamp.read_text()))
        if record is None:
            continue
        count[setting] = count.get(setting, 0) + 1
        town = sid.split("_")[0] + "_"
        cands = [t for t in gallery.tile_ids() if t.startswith(town)]
        true = gt[sid]["tile_id"]
        line = [f"{sid:24s}"]
        for v in args.variants:
            f, size = v.split("x")
            f, size = float(f), int(size)
            cam = record.camera
            cam = replace(cam, extent_w=cam.extent_w * f, extent_h=cam.extent_h * f)
            r = SplatRenderer(model, size).render(cam)
            rf = extract_local_features(r.image, r.mask, cfg)
            inl = {}
            for t in cands:
                tf = cache.get(f"{t}@{size}", lambda t=t: tiles.tile_image(t, size), cfg)
                inl[t] = match_features(rf, tf, cfg).inliers
            wrong = max(v2 for t, v2 in inl.items() if t != true)
            line.append(f"{v}: {inl[true]:3d}/{wrong:3d}")
            summary[v].append((setting, inl[true], wrong))
        print("  ".join(line), flush=True)
    print()
    for v, rows in summary.items():
        sep = sum(1 for _, a, b in rows if a > b)
        print(f"{v}: true beats every wrong tile in {sep}/{len(rows)}; median true "
              f"{np.median([a for _, a, _ in rows]):.0f}, median best wrong "
              f"{np.median([b for _, _, b in rows]):.0f}")


if __name__ == "__main__":
    main()
