"""End-to-end localization of one synthetic scene: time per stage against the 3-minute target.

30 drone views at 256 px, a 50-tile gallery (1 true tile + 49 distractors), the offline
extractor, T=2 refinement. The baseline in the same run is the `mean` mode (no reconstruction),
so the ratio shows what the rendering pipeline costs on top of plain retrieval.

    python bench/localize.py [--views 30] [--tiles 50] [--splat-iterations N] [--seed 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

# `python bench/x.py` puts bench/ first on sys.path, where bench/service.py would shadow the
# `service` package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=30)
    ap.add_argument("--tiles", type=int, default=50)
    ap.add_argument("--splat-iterations", type=int, default=None)
    ap.add_argument("--preset", choices=["paper", "cpu"], default="cpu")
    ap.add_argument("--seed", type=int, default=5)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="geoloc-bench-") as tmp:
        root = Path(tmp)
        os.environ["GEOLOC_DATA_DIR"] = str(root / "data")
        from service.config import get_settings
        from service.db import upgrade_database
        from service.jobs.gallery import index_gallery, open_gallery
        from worker.pipeline import PipelineConfig, localize_scene
        from worker.synth import SynthConfig, make_dataset

        settings = get_settings()
        upgrade_database(settings.resolved_database_url)
        t = time.perf_counter()
        cfg = SynthConfig(
            scenes=1, views=args.views, size=256, distractors=args.tiles - 1, seed=args.seed
        )
        data = make_dataset(root / "ds", cfg)
        synth_s = time.perf_counter() - t
        t = time.perf_counter()
        index_gallery(root / "ds" / "test", "university1652", settings=settings)
        index_s = time.perf_counter() - t
        gallery = open_gallery(settings)
        extractor = gallery.load_extractor()
        scene = data.scenes[0]
        images = root / "ds" / "test" / "query_drone" / scene.scene_id

        rows = []
        for mode in ("mean", "full"):
            opts = {"mode": mode, "views": args.views, "preset": args.preset}
            if args.splat_iterations:
                opts["splat_iterations"] = args.splat_iterations
            t = time.perf_counter()
            res = localize_scene(
                images, root / "work" / mode, PipelineConfig.from_options(opts),
                gallery=gallery, extractor=extractor,
            )
            total = time.perf_counter() - t
            rank = next(
                (i + 1 for i, r in enumerate(res.ranking) if r.tile_id == scene.scene_id), None
            )
            rows.append((mode, total, res.timings, rank, res.notes))

    print(
        f"preset {args.preset}; synthetic scene: {args.views} views x 256 px, {args.tiles} tiles "
        f"(synth {synth_s:.1f} s, indexing {index_s:.1f} s)"
    )
    print("| mode | total s | reconstruct s | train s | retrieve s | true tile rank |")
    print("| --- | --- | --- | --- | --- | --- |")
    for mode, total, tm, rank, _ in rows:
        print(
            f"| {mode} | {total:.1f} | {tm.get('reconstruct_s', 0):.1f} | "
            f"{tm.get('train_s', 0):.1f} | {tm.get('retrieve_s', 0):.1f} | {rank} |"
        )
    full, base = rows[1][1], rows[0][1]
    print(
        f"full / mean time ratio: {full / base:.1f}x; target: full <= 180 s "
        f"({'met' if full <= 180 else 'NOT met'})"
    )
    for mode, *_, notes in rows:
        for n in notes:
            print(f"note ({mode}): {n}")


if __name__ == "__main__":
    main()
