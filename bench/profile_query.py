"""Where one query's time goes: every stage and sub-stage of ``localize_scene``, and how many
candidates ever came close to verifying.

    python bench/profile_query.py --setting base --seed 301 --out /tmp/prof
    python bench/profile_query.py --scene DATASET/test/query_drone/1516 \
        --data-dir /tmp/u1652/run/data --views 50 --out /tmp/prof      # a real building

``--setting`` generates one scene of a suite setting (worker/synth/suite.py) with its gallery
(the setting's tiles plus 40 distractors, as the suite has); ``--scene`` takes drone images and
an indexed gallery (``--data-dir``, e.g. what bench/real_scenes.py built). The query runs once
under cProfile from scratch (SfM and training included unless ``--reuse``); sub-stage times are
the profiler's cumulative wall times of the functions that do each step, so they nest (a
stage's sub-stages add up to less than it) and Python-heavy steps carry some profiler overhead.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import pstats
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

# (label, file suffix, function name): the functions that do each sub-stage.
SUBSTAGES: list[tuple[str, str, str]] = [
    ("SfM: feature extraction", "worker/sfm.py", "_extract"),
    ("SfM: matching", "worker/sfm.py", "_match"),
    ("SfM: mapping", "worker/sfm.py", "_map"),
    ("training", "worker/splat/trainer.py", "_train"),
    ("  render + loss + backward", "worker/splat/trainer.py", "_render_loss"),
    ("  densify and prune", "worker/splat/density.py", "densify_and_prune"),
    ("  rasterizer forward (projection + compositing)", "worker/splat/_cpu.py", "forward"),
    ("  rasterizer backward", "worker/splat/_cpu.py", "backward"),
    ("drone images' global features", "worker/localize/steps.py", "drone_features"),
    ("T=0 state (renders, mosaics, e_0, retrieval)", "worker/localize/steps.py", "initial_state"),
    ("  splat renders (all)", "worker/localize/adapters.py", "render"),
    ("  ground mosaic renders (all)", "worker/ground_mosaic.py", "render"),
    ("refinement (T iterations)", "worker/localize/refinement.py", "refine"),
    ("verification (all calls)", "worker/localize/refinement.py", "verify_candidates"),
    ("  local features, renders and tiles", "worker/localize/matching_verification.py",
     "extract_local_features"),
    ("  tile features (cache misses, incl. reading)", "worker/localize/matching_verification.py",
     "get"),
    ("  tile images read + resized", "worker/localize/adapters.py", "tile_image"),
    ("  descriptor kNN (render -> tile)", "worker/localize/nearest.py", "nearest_neighbours"),
    ("  ratio test + mutual check (tile -> render pass)",
     "worker/localize/matching_verification.py", "_good_matches"),
    ("  RANSAC", "worker/localize/matching_verification.py", "_ransac"),
    ("  guided matching", "worker/localize/matching_verification.py", "_guided_pairs"),
    ("final re-rank", "worker/localize/final_ranking.py", "rerank_by_inliers"),
]


def substage_times(stats: pstats.Stats) -> list[tuple[str, float, int]]:
    """(label, cumulative seconds, calls) per sub-stage."""
    table: dict[Any, Any] = stats.stats  # type: ignore[attr-defined]
    out = []
    for label, suffix, func in SUBSTAGES:
        ct, calls = 0.0, 0
        for (path, _line, name), (_cc, nc, _tt, cum, _callers) in table.items():
            if name == func and path.replace("\\", "/").endswith(suffix):
                ct += cum
                calls += nc
        out.append((label, ct, calls))
    return out


def candidate_shares(result: Any, n_m: int) -> list[str]:
    """Per iteration: candidates verified, and how many came within reach of N_m."""
    lines = []
    for it in result.iterations:
        inl = list(it.inliers.values())
        if not inl:
            continue
        n = len(inl)
        lines.append(
            f"| {it.iteration} | {n} | {sum(v >= n_m for v in inl)} | "
            f"{sum(v >= n_m / 2 for v in inl)} | {sum(v >= 4 for v in inl)} | {max(inl)} |"
        )
    return lines


def _synth_query(args: argparse.Namespace) -> tuple[Path, Any]:
    """One scene of a suite setting and its gallery (the setting's tiles + 40 distractors)."""
    import cv2

    from service.config import Settings
    from service.db import upgrade_database
    from service.jobs.gallery import index_gallery, open_gallery
    from worker.synth import make_dataset
    from worker.synth.dataset import extra_distractors
    from worker.synth.geometry import xy_to_latlon
    from worker.synth.suite import setting

    cfg = replace(setting(args.setting, args.seed), scenes=1)
    if args.size:
        cfg = replace(cfg, size=args.size)
    if args.views:
        cfg = replace(cfg, views=args.views)
    root = args.out / f"{args.setting}-{args.seed}-{cfg.size}px-{cfg.views}v"
    data = root / "dataset"
    if not (data / "test" / "ground_truth.json").is_file():
        make_dataset(data, cfg)
        rows = [(data / "test" / "gallery_satellite.csv").read_text().rstrip("\n")]
        for t in extra_distractors(cfg, 40):
            d = data / "test" / "gallery_satellite" / t.tile_id
            d.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / f"{t.tile_id}.jpg"), t.image[..., ::-1])
            lat, lon = xy_to_latlon(*t.center_xy)
            rows.append(f"{t.tile_id},{lat:.8f},{lon:.8f},{t.extent_m:.3f}")
        (data / "test" / "gallery_satellite.csv").write_text("\n".join(rows) + "\n")
    settings = Settings(data_dir=root / "data")
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    upgrade_database(settings.resolved_database_url)
    if not len(open_gallery(settings)):
        index_gallery(data, "university1652", settings=settings)
    scene = next((data / "test" / "query_drone").iterdir())
    return scene, open_gallery(settings)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--setting", help="a suite setting (worker/synth/suite.py)")
    src.add_argument("--scene", type=Path, help="a folder of drone images")
    ap.add_argument("--seed", type=int, default=301, help="--setting: the town seed")
    ap.add_argument("--data-dir", type=Path, help="--scene: an indexed gallery's data folder")
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--size", type=int, default=None,
                    help="--setting: drone image side in px (default: the setting's)")
    ap.add_argument("--run", default="{}", help="job options as JSON (default: the defaults)")
    ap.add_argument("--reuse", action="store_true", help="keep an earlier run's SfM and splats")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()

    from service.config import Settings
    from service.jobs.gallery import open_gallery
    from worker.pipeline import PipelineConfig, localize_scene

    if args.setting:
        scene, gallery = _synth_query(args)
        name = scene.parent.parent.parent.parent.name
    else:
        if args.data_dir is None:
            ap.error("--scene needs --data-dir (an indexed gallery)")
        scene, gallery = args.scene, open_gallery(Settings(data_dir=args.data_dir))
        name = args.scene.name
    if not len(gallery):
        sys.exit(f"no gallery in {args.data_dir}: index one first")
    opts = {**json.loads(args.run), **({"views": args.views} if args.views else {})}
    cfg = PipelineConfig.from_options(opts)
    work = args.out / "work" / name
    if not args.reuse:
        shutil.rmtree(work, ignore_errors=True)
    extractor = gallery.load_extractor()
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    result = localize_scene(scene, work, cfg, gallery=gallery, extractor=extractor)
    prof.disable()
    wall = time.perf_counter() - t0
    stats = pstats.Stats(prof)
    print(f"\n{name}: {len(gallery)} tiles, options {opts or 'defaults'}, wall {wall:.1f} s "
          f"(under cProfile), top tile {result.ranking[0].tile_id if result.ranking else '-'}")
    print("\n| stage (pipeline timings) | s |\n| --- | --- |")
    for k, v in result.timings.items():
        print(f"| {k} | {v:.1f} |")
    print("\n| sub-stage (cumulative, nested) | s | calls |\n| --- | --- | --- |")
    for label, ct, calls in substage_times(stats):
        if calls:
            print(f"| {label} | {ct:.1f} | {calls} |")
    n_m = cfg.min_inliers
    print(f"\n| iteration | candidates verified | >= N_m={n_m} | >= N_m/2 | >= 4 | most |")
    print("| --- | --- | --- | --- | --- | --- |")
    print("\n".join(candidate_shares(result, n_m)))
    args.out.mkdir(parents=True, exist_ok=True)
    stats.dump_stats(str(args.out / f"{name}.prof"))


if __name__ == "__main__":
    main()
