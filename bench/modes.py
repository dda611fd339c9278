"""The paper's ablation (Table III) and the choice of K on our synthetic benchmark.

Several towns (seeds not used anywhere else in tests or tuning), a few drone scenes each, one
gallery of every town's true and distractor tiles (towns are placed ~5.5 km apart in latitude so
metre errors stay honest). Every scene is localized in each mode; reconstructions and splats are
trained once per scene and reused by the other modes and K values (pipeline stamp).

    python bench/modes.py --out /tmp/geoloc-modes [--seeds 101 102 103 104 105]
        [--scenes-per-town 3] [--views 30] [--splat-iterations 1000] [--ks 10 25 50 100]
        [--min-inliers 50 15]
Prints a markdown table (R@1, R@5, R@10, AP, metre errors, seconds per scene) per mode.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import sys
import time
from pathlib import Path

# `python bench/x.py` puts bench/ first on sys.path, where bench/service.py would shadow the
# `service` package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

LAT_STEP = 0.05  # degrees between towns (~5.5 km)


def build(out: Path, seeds: list[int], per_town: int, distractors: int, views: int) -> Path:
    from worker.synth import SynthConfig, make_dataset

    merged = out / "merged" / "test"
    if (merged / "ground_truth.json").is_file():
        return merged
    rows, truth = [], {}
    for i, seed in enumerate(seeds):
        src = out / "towns" / str(seed)
        for n in range(per_town, 0, -1):  # a small town may fit fewer separated targets
            try:
                cfg = SynthConfig(
                    scenes=n, views=views, size=256, distractors=distractors, seed=seed
                )
                make_dataset(src, cfg)
                break
            except ValueError as exc:
                print(f"town {seed}: {exc}; trying {n - 1} scenes", flush=True)
        gt = json.loads((src / "test" / "ground_truth.json").read_text())
        pre = f"s{seed}_"
        for tid, t in gt["tiles"].items():
            d = merged / "gallery_satellite" / (pre + tid)
            d.mkdir(parents=True, exist_ok=True)
            shutil.copy(
                src / "test" / "gallery_satellite" / tid / f"{tid}.jpg", d / f"{pre + tid}.jpg"
            )
            rows.append([pre + tid, t["lat"] + i * LAT_STEP, t["lon"], t["extent_m"]])
        for sid, sc in gt["scenes"].items():
            shutil.copytree(
                src / "test" / "query_drone" / sid, merged / "query_drone" / (pre + sid)
            )
            lat, lon = sc["target_latlon"]
            truth[pre + sid] = {
                "tile_id": pre + sc["tile_id"],
                "target_latlon": [lat + i * LAT_STEP, lon],
            }
    with open(merged / "gallery_satellite.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["tile_id", "lat", "lon", "extent_m"])
        w.writerows(rows)
    (merged / "ground_truth.json").write_text(json.dumps({"scenes": truth}, indent=1))
    return merged


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument(
        "--seeds", type=int, nargs="+", default=[101, 102, 103, 104, 105, 106, 107, 108]
    )
    ap.add_argument("--scenes-per-town", type=int, default=3)
    ap.add_argument("--distractors", type=int, default=6)
    ap.add_argument("--views", type=int, default=30)
    ap.add_argument("--splat-iterations", type=int, default=1000)
    ap.add_argument("--splat-max-gaussians", type=int, default=None,
                    help="Gaussian budget (default: the trainer's per-pixel one)")  # fmt: skip
    ap.add_argument("--modes", nargs="+", default=["single", "mean", "render", "full"])
    ap.add_argument(
        "--ks",
        type=int,
        nargs="*",
        default=[10, 25, 50, 100],
        help="K values for the full mode (first one is the 'full' row)",
    )
    ap.add_argument(
        "--min-inliers",
        type=int,
        nargs="+",
        default=[50],
        help="N_m values for the full mode (the paper's is 50)",
    )
    args = ap.parse_args()

    args.out.mkdir(parents=True, exist_ok=True)
    os.environ["GEOLOC_DATA_DIR"] = str(args.out / "data")
    from service.config import get_settings
    from service.db import upgrade_database
    from worker.datasets import open_dataset
    from worker.evaluate import run_scenes, write_report
    from worker.gallery.indexing import index_gallery
    from worker.gallery.store import Gallery
    from worker.pipeline import localize_scene

    merged = build(args.out, args.seeds, args.scenes_per_town, args.distractors, args.views)
    settings = get_settings()
    upgrade_database(settings.resolved_database_url)
    index_gallery(merged, "university1652", settings=settings)
    gallery = Gallery.open(settings)
    extractor = gallery.load_extractor()
    ds = open_dataset(merged.parent, "university1652")
    print(f"{len(ds.scenes)} scenes, {len(gallery)} tiles, towns {args.seeds}", flush=True)

    def tile_geo(tid: str) -> tuple[float, float] | None:
        m = gallery.metadata(tid)
        return None if m.get("lat") is None else (m["lat"], m["lon"])

    runs: list[tuple[str, dict]] = []
    for mode in args.modes:
        if mode == "full":
            for nm in args.min_inliers:
                for k in args.ks:
                    base = f"full_K{k}" + ("" if nm == 50 else f"_Nm{nm}")
                    opts = {"mode": "full", "top_k": k, "min_inliers": nm}
                    runs.append((base, opts))
                    runs.append((f"{base}_rerank", {**opts, "rerank": "inliers"}))
        else:
            runs.append((mode, {"mode": mode}))
    records, secs = {}, {}
    for name, opts in runs:
        opts = {**opts, "views": args.views, "splat_iterations": args.splat_iterations,
                "splat_max_gaussians": args.splat_max_gaussians}  # fmt: skip
        t = time.perf_counter()

        def localize(scene, opts=opts):  # type: ignore[no-untyped-def]
            return localize_scene(
                scene.images[0].parent,
                args.out / "work" / scene.scene_id,
                opts,
                gallery=gallery,
                extractor=extractor,
            )

        records[name] = run_scenes(ds.scenes, name, args.out / "eval", localize, tile_geo)
        secs[name] = (time.perf_counter() - t) / len(ds.scenes)
        print(
            f"{name}: done, {secs[name]:.1f} s/scene (this run; reused work is cheaper)", flush=True
        )
    metrics = write_report(args.out / "eval", records)
    print((args.out / "eval" / "metrics.md").read_text())
    print("| run | retrieval s/scene (wall, this run) | failed |")
    print("| --- | --- | --- |")
    for name in records:
        print(f"| {name} | {secs[name]:.1f} | {metrics[name]['failed']} |")


if __name__ == "__main__":
    main()
