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
from typing import Any

# `python bench/x.py` puts bench/ first on sys.path, where bench/service.py would shadow the
# `service` package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]

LAT_STEP = 0.05  # degrees between towns (~5.5 km)


def _merge(out: Path, towns: list[tuple[str, Path]], slots: list[int] | None = None) -> Path:
    """One University-1652 test split of several generated towns, placed LAT_STEP apart so one
    gallery holds every town's tiles and metre errors stay honest. ``slots`` fixes each town's
    LAT_STEP multiple (default: its position), so a subset lands where the whole set would."""
    merged = out / "merged" / "test"
    shutil.rmtree(merged, ignore_errors=True)  # a subset merged before is merged again
    rows, truth = [], {}
    for k, (pre, src) in enumerate(towns):
        i = k if slots is None else slots[k]
        gt = json.loads((src / "test" / "ground_truth.json").read_text())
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


def build(out: Path, seeds: list[int], per_town: int, distractors: int, views: int) -> Path:
    from worker.synth import SynthConfig, make_dataset

    merged = out / "merged" / "test"
    if (merged / "ground_truth.json").is_file():
        return merged
    towns = []
    for seed in seeds:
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
        towns.append((f"s{seed}_", src))
    return _merge(out, towns)


def build_suite(out: Path, seed_set: str, settings: list[str]) -> Path:
    """The towns of ``settings`` x every seed of ``seed_set``, merged into one split. Only
    those towns are built; each keeps the latitude slot it has in the whole suite."""
    from worker.synth import make_dataset
    from worker.synth.suite import SEED_SETS, setting

    merged = out / "merged" / "test"
    truth = merged / "ground_truth.json"
    have = set()
    if truth.is_file():
        have = {sid.split("_")[0] for sid in json.loads(truth.read_text())["scenes"]}
    wanted = {f"{n}.{s}" for n in settings for s in SEED_SETS[seed_set]}
    if have >= wanted:
        return merged
    all_names = [f"{n}.{s}" for n in _suite_order() for s in SEED_SETS[seed_set]]
    towns, slots = [], []
    for town in [t for t in all_names if t in wanted | have]:
        name, seed = town.split(".")
        src = out / "towns" / f"{name}-{seed}"
        if not (src / "test" / "ground_truth.json").is_file():
            t = time.perf_counter()
            make_dataset(src, setting(name, int(seed)))
            print(f"town {name} seed {seed}: {time.perf_counter() - t:.0f} s", flush=True)
        towns.append((f"{town}_", src))
        slots.append(all_names.index(town))  # the LAT_STEP slot it has in the whole suite
    return _merge(out, towns, slots)


SUITE_RUNS = {
    "mean": {"mode": "mean"},
    "render": {"mode": "render"},
    "full": {"mode": "full"},
    "full_no_mosaic": {"mode": "full", "ground_mosaic": False},
    # The paper's values on the same 400-step splats as the default (its own 2000-step training
    # would triple the suite's time without changing what it verifies; --run to override).
    "full_paper": {"mode": "full", "preset": "paper", "splat_iterations": 400,
                   "splat_max_gaussians": 0},
}


def _suite_table(records: dict[str, list[dict]], settings: list[str]) -> str:
    """R@1 / R@5 / AP / median fix error per setting and pooled, one block per run."""
    import numpy as np

    from worker.evaluate import aggregate

    def row(label: str, recs: list[dict]) -> str:
        m = aggregate(recs)
        right = [r["fix_error_m"] for r in recs if r.get("rank") == 1 and r.get("fix_error_m")]
        fix = m.get("fix_error_m", {}).get("median")
        return (
            f"| {label} | {m['queries']} | {m['R@1']:.1f} | {m['R@5']:.1f} | {m['AP']:.1f} | "
            + (f"{fix:.1f}" if fix is not None else "–")
            + " | "
            + (f"{float(np.median(right)):.1f}" if right else "–")
            + f" | {m['failed']} |"
        )

    lines = []
    for run, recs in records.items():
        lines += [
            f"\n**{run}**\n",
            "| setting | queries | R@1 | R@5 | AP | median fix err (m) | "
            "median fix err, top-1 right (m) | failed |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for name in settings:
            sub = [r for r in recs if r["scene_id"].split(".")[0] == name]
            if sub:
                lines.append(row(name, sub))
        lines.append(row("**pooled**", recs))
    return "\n".join(lines) + "\n"


def _setting_gallery(out: Path, merged: Path, name: str, seed_set: str, extra: int) -> Path:
    """The gallery of one setting: its towns' tiles only (one satellite source per gallery,
    as in a real deployment; mixing sources would make a source's style a retrieval cue), plus
    ``extra`` distractors per town so the gallery outgrows the K verified candidates."""
    import cv2

    from worker.synth.dataset import extra_distractors
    from worker.synth.geometry import xy_to_latlon
    from worker.synth.suite import SEED_SETS, setting

    root = out / "galleries" / name / "test"
    if (root / "gallery_satellite.csv").is_file():
        return root
    shutil.rmtree(root, ignore_errors=True)  # a run stopped half-way through copying
    with open(merged / "gallery_satellite.csv", newline="") as f:
        rows = list(csv.reader(f))
    keep = [r for r in rows[1:] if r[0].split(".")[0] == name]
    for r in keep:
        shutil.copytree(merged / "gallery_satellite" / r[0], root / "gallery_satellite" / r[0])
    towns = [f"{n}.{s}" for n in [name] for s in SEED_SETS[seed_set]]
    all_names = [f"{n}.{s}" for n in _suite_order() for s in SEED_SETS[seed_set]]
    for town in towns:
        i = all_names.index(town)  # the town's LAT_STEP slot in the merged split
        cfg = setting(name, int(town.split(".")[1]))
        for t in extra_distractors(cfg, extra):
            tid = f"{town}_{t.tile_id}"
            d = root / "gallery_satellite" / tid
            d.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(d / f"{tid}.jpg"), t.image[..., ::-1],
                        [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])  # fmt: skip
            lat, lon = xy_to_latlon(*t.center_xy)
            keep.append([tid, f"{lat + i * LAT_STEP:.8f}", f"{lon:.8f}", f"{t.extent_m:.3f}"])
    with open(root / "gallery_satellite.csv", "w", newline="") as f:
        csv.writer(f).writerows([rows[0], *keep])
    return root


def _suite_order() -> list[str]:
    from worker.synth.suite import SETTINGS

    return list(SETTINGS)


def run_suite(args: argparse.Namespace) -> None:
    from worker.synth.suite import SETTINGS

    settings = args.settings or list(SETTINGS)
    out = args.out / args.seed_set
    out.mkdir(parents=True, exist_ok=True)
    from service.config import Settings
    from service.db import upgrade_database
    from service.jobs.gallery import index_gallery, open_gallery
    from worker.datasets import open_dataset
    from worker.evaluate import run_scenes
    from worker.pipeline import PipelineConfig, localize_scene

    merged = build_suite(out, args.seed_set, settings)
    ds = open_dataset(merged.parent, "university1652")
    runs = dict(SUITE_RUNS)
    for spec in args.run or []:
        name, _, js = spec.partition("=")
        runs[name] = json.loads(js)
    if args.only:
        runs = {k: v for k, v in runs.items() if k in args.only}
    records: dict[str, list[dict]] = {name: [] for name in runs}
    for setting in settings:
        cfg = Settings(data_dir=out / "data" / setting)
        cfg.data_dir.mkdir(parents=True, exist_ok=True)
        upgrade_database(cfg.resolved_database_url)
        if not len(open_gallery(cfg)):
            folder = _setting_gallery(out, merged, setting, args.seed_set, args.extra_distractors)
            index_gallery(folder, "university1652", settings=cfg)
        gallery = open_gallery(cfg)
        extractor = gallery.load_extractor()
        scenes = [s for s in ds.scenes if s.scene_id.split(".")[0] == setting]
        print(f"{setting}: {len(scenes)} scenes, {len(gallery)} tiles", flush=True)

        def tile_geo(tid: str, gallery: Any = gallery) -> tuple[float, float] | None:
            m = gallery.metadata(tid)
            return None if m.get("lat") is None else (m["lat"], m["lon"])

        for name, opts in runs.items():
            t = time.perf_counter()

            def localize(scene, opts=opts, gallery=gallery, extractor=extractor):  # type: ignore[no-untyped-def]
                return localize_scene(
                    scene.images[0].parent,
                    out / "work" / scene.scene_id / _work_key(opts),
                    PipelineConfig.from_options(opts),
                    gallery=gallery,
                    extractor=extractor,
                )

            recs = run_scenes(scenes, name, out / "eval" / setting, localize, tile_geo)
            records[name] += recs
            print(f"  {name}: {(time.perf_counter() - t) / len(scenes):.1f} s/scene", flush=True)
    table = _suite_table(records, settings)
    (out / "suite.md").write_text(table)
    print(table)


def _work_key(opts: dict) -> str:
    """Runs that train the same splats share a work folder (the pipeline stamp reuses them)."""
    from worker.pipeline import PipelineConfig

    cfg = PipelineConfig.from_options({**opts, "mode": "full"})
    return f"it{cfg.splat_iterations}_g{cfg.splat_max_gaussians}_v{cfg.views}"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--suite", action="store_true",
                    help="the harder benchmark family of worker/synth/suite.py")  # fmt: skip
    ap.add_argument("--seed-set", default="report", choices=["dev", "report"])
    ap.add_argument("--settings", nargs="*", help="suite settings (default: all)")
    ap.add_argument("--run", action="append",
                    help="extra suite run NAME={json options}")  # fmt: skip
    ap.add_argument("--only", nargs="*", help="suite runs to do (default: all)")
    ap.add_argument("--extra-distractors", type=int, default=40,
                    help="suite: more distractor tiles per town")  # fmt: skip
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
    return ap


def _mode_runs(args: argparse.Namespace) -> list[tuple[str, dict]]:
    """(name, options) of each run of the mode table: the modes, and the full mode at every
    K and N_m, with and without the inlier re-ranking."""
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
    return runs


def main() -> None:
    args = _parser().parse_args()
    if args.suite:
        run_suite(args)
        return

    args.out.mkdir(parents=True, exist_ok=True)
    os.environ["GEOLOC_DATA_DIR"] = str(args.out / "data")
    from service.config import get_settings
    from service.db import upgrade_database
    from service.jobs.gallery import index_gallery, open_gallery
    from worker.datasets import open_dataset
    from worker.evaluate import run_scenes, write_report
    from worker.pipeline import PipelineConfig, localize_scene

    merged = build(args.out, args.seeds, args.scenes_per_town, args.distractors, args.views)
    settings = get_settings()
    upgrade_database(settings.resolved_database_url)
    index_gallery(merged, "university1652", settings=settings)
    gallery = open_gallery(settings)
    extractor = gallery.load_extractor()
    ds = open_dataset(merged.parent, "university1652")
    print(f"{len(ds.scenes)} scenes, {len(gallery)} tiles, towns {args.seeds}", flush=True)

    def tile_geo(tid: str) -> tuple[float, float] | None:
        m = gallery.metadata(tid)
        return None if m.get("lat") is None else (m["lat"], m["lon"])

    records, secs = {}, {}
    for name, opts in _mode_runs(args):
        opts = {**opts, "views": args.views, "splat_iterations": args.splat_iterations,
                "splat_max_gaussians": args.splat_max_gaussians}  # fmt: skip
        t = time.perf_counter()

        def localize(scene, opts=opts):  # type: ignore[no-untyped-def]
            return localize_scene(
                scene.images[0].parent,
                args.out / "work" / scene.scene_id,
                PipelineConfig.from_options(opts),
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
