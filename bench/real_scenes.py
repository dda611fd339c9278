"""Real drone scenes ranked among hundreds of real satellite tiles: rank, inliers, fix, time.

Takes a folder in University-1652 layout (``test/query_drone/<id>/*.jpeg`` and
``test/gallery_satellite/<id>/<id>.jpg``, or ``query_drone``/``gallery_satellite`` directly) and
a folder of geo-referenced maps listed by corner coordinates (the `wildnav` ``map.csv`` format),
cuts the maps into distractor tiles, indexes them with the scene tiles into one gallery and
localizes every scene with each run's options. Research data stays where the user keeps it;
everything this writes goes under ``--out``.

    python bench/real_scenes.py /tmp/u1652/dev --distractor-maps /tmp/u1652/wildnav \\
        --out /tmp/u1652/run [--run NAME='{"json": "options"}' ...] [--scenes 1516 1517]

University-1652 publishes no tile coordinates: each scene tile is placed at its own made-up
position (1 km apart, far from the maps) with ``--tile-extent-m`` as its side, so the fix error
is the distance from the tile centre (the dataset cuts tiles around the building the drone
orbits), in metres at that assumed extent and as a fraction of the tile's side. Per scene it
prints the true tile's rank, its most verified inliers over the run against the best wrong
tile's, the fix error and the stage times; reconstructions and splats are reused between runs.
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

# `python bench/x.py` puts bench/ first on sys.path, where bench/service.py would shadow the
# `service` package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

PLACEHOLDER_LAT, PLACEHOLDER_LON = -45.0, 170.0  # open sea, far from every map we cut
DEFAULT_RUNS = {"full": {"mode": "full"}, "mean": {"mode": "mean"}}


def build_gallery_folder(dataset: Path, maps_csv: Path, out: Path, extents: list[float],
                         stride: float, tile_px: int, tile_extent_m: float) -> Path:
    """``out/tiles`` (folder layout) with ``tiles.csv``: the dataset's tiles at placeholder
    positions, the maps cut into tiles of each extent every ``stride`` x extent."""
    import cv2

    from worker.datasets import open_dataset
    from worker.gallery.map_tiles import cut_map, read_corner_csv
    from worker.geo import offset_to_latlon

    folder = out / "tiles"
    if (folder / "tiles.csv").is_file():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    ds = open_dataset(dataset, "university1652")
    rows = []
    for i, tile_dir in enumerate(sorted(p for p in ds.gallery_dir.iterdir() if p.is_dir())):
        src = next(p for p in tile_dir.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        shutil.copy(src, folder / f"{tile_dir.name}{src.suffix.lower()}")
        lat, lon = offset_to_latlon(PLACEHOLDER_LAT, PLACEHOLDER_LON, 1000.0 * i, 0.0)
        rows.append([tile_dir.name, lat, lon, tile_extent_m])
    for m in read_corner_csv(maps_csv):
        if not m.path.is_file():  # a clone without its LFS images lacks some
            print(f"skipping {m.path.name}: not found", flush=True)
            continue
        for extent in extents:
            for t in cut_map(m, extent, stride * extent, tile_px):
                cv2.imwrite(str(folder / f"{t.tile_id}.jpg"), t.image[..., ::-1],
                            [cv2.IMWRITE_JPEG_QUALITY, 92])
                rows.append([t.tile_id, t.lat, t.lon, t.extent_m])
    tmp = folder / "tiles.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["tile_id", "lat", "lon", "extent_m"])
        w.writerows(rows)
    tmp.rename(folder / "tiles.csv")
    return folder


def scene_row(scene: Any, result: Any, seconds: float, gallery: Any) -> dict[str, Any]:
    """Rank, verified inliers (true vs best wrong, most over every iteration), fix error."""
    from worker.geo import distance_m
    from worker.metrics import rank_of

    best: dict[str, int] = {}
    for it in result.iterations:
        for tid, n in it.inliers.items():
            best[tid] = max(best.get(tid, 0), int(n))
    wrong = max((n for t, n in best.items() if t != scene.true_tile), default=0)
    wrong_tile = max((t for t in best if t != scene.true_tile), key=best.get, default=None)
    meta = gallery.metadata(scene.true_tile)
    err = frac = None
    if result.location is not None and meta.get("lat") is not None:
        err = distance_m(meta["lat"], meta["lon"], result.location.lat, result.location.lon)
        frac = err / meta["extent_m"]
    return {
        "scene": scene.scene_id,
        "rank": rank_of(scene.true_tile, [t.tile_id for t in result.ranking]),
        "true_inliers": best.get(scene.true_tile, 0),
        "wrong_inliers": wrong,
        "wrong_tile": wrong_tile,
        "fix_error_m": err,
        "fix_error_frac": frac,
        # a fix from a verified alignment has a small uncertainty; a tile centre half the side
        "fix_uncertainty_m": None if result.location is None else result.location.uncertainty_m,
        "seconds": seconds,
        "timings": {k: round(v, 1) for k, v in result.timings.items()},
        "notes": result.notes,
    }


def _print_rows(name: str, rows: list[dict[str, Any]]) -> None:
    print(f"\n### {name}\n")
    print("| scene | rank | true inliers | best wrong (tile) | ratio | fix error m (of side) "
          "| ± m | s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        ratio = r["true_inliers"] / max(r["wrong_inliers"], 1)
        fix = ("–" if r["fix_error_m"] is None
               else f"{r['fix_error_m']:.1f} ({r['fix_error_frac']:.3f})")
        print(f"| {r['scene']} | {r['rank']} | {r['true_inliers']} | {r['wrong_inliers']} "
              f"({r['wrong_tile']}) | {ratio:.1f} | {fix} | {r.get('fix_uncertainty_m') or 0:.0f} "
              f"| {r['seconds']:.0f} |")
    for r in rows:
        print(f"  {r['scene']}: {r['timings']}")
    sys.stdout.flush()


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path, help="folder in University-1652 layout")
    ap.add_argument("--distractor-maps", type=Path, required=True,
                    help="folder with map.csv (wildnav format) and its map images")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--run", action="append", default=[], help="NAME={json options}")
    ap.add_argument("--scenes", nargs="*", help="scene ids (default: all)")
    ap.add_argument("--views", type=int, default=50)
    ap.add_argument("--tile-extent-m", type=float, default=150.0,
                    help="assumed side of a dataset tile (it publishes none)")
    ap.add_argument("--map-extents", type=float, nargs="+", default=[80.0, 110.0],
                    help="sides of the distractor tiles cut from the maps (m)")
    ap.add_argument("--map-stride", type=float, default=0.35,
                    help="distractor grid stride as a fraction of the side")
    return ap


def main() -> None:
    args = _parser().parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from service.config import Settings
    from service.db import upgrade_database
    from service.jobs.gallery import index_gallery, open_gallery
    from worker.datasets import open_dataset
    from worker.pipeline import PipelineConfig, localize_scene

    folder = build_gallery_folder(args.dataset, args.distractor_maps / "map.csv", args.out,
                                  args.map_extents, args.map_stride, 512, args.tile_extent_m)
    cfg = Settings(data_dir=args.out / "data")
    cfg.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade_database(cfg.resolved_database_url)
    if not len(open_gallery(cfg)):
        index_gallery(folder, "folder", settings=cfg)
    gallery = open_gallery(cfg)
    extractor = gallery.load_extractor()
    scenes = [s for s in open_dataset(args.dataset, "university1652").scenes
              if not args.scenes or s.scene_id in args.scenes]
    print(f"{len(scenes)} scenes among {len(gallery)} tiles", flush=True)
    runs = {name: opts for name, opts in DEFAULT_RUNS.items() if not args.run}
    for spec in args.run:
        name, _, js = spec.partition("=")
        runs[name] = json.loads(js)
    for name, opts in runs.items():
        opts = {"views": args.views, **opts}
        rows = []
        for scene in scenes:
            t0 = time.perf_counter()
            result = localize_scene(scene.images[0].parent,
                                    args.out / "work" / scene.scene_id / f"v{opts['views']}",
                                    PipelineConfig.from_options(opts), gallery=gallery,
                                    extractor=extractor)
            rows.append(scene_row(scene, result, time.perf_counter() - t0, gallery))
            print(f"{name} {scene.scene_id}: {json.dumps(rows[-1])}", flush=True)
        (args.out / f"{name}.json").write_text(json.dumps(rows, indent=1))
        _print_rows(name, rows)


if __name__ == "__main__":
    main()
