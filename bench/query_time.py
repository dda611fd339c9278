"""One query's wall time with today's defaults against the previous release's, same scenes,
same run: the issue's "a full query in 30 seconds on 2 cores".

    python bench/query_time.py --setting base --seeds 301 302 --size 512 --views 24 \\
        --out /tmp/qtime

Each seed's scene (one scene of the suite setting, drawn at ``--size`` px with ``--views``
images, and its gallery: the setting's tiles plus 40 distractors, as bench/profile_query.py
builds them) is localized from scratch (SfM, training, retrieval) once per configuration,
the configurations interleaved per scene so machine load hits them alike. ``previous`` is the
release before the speed work: COLMAP's guided matching always on, splats trained on the full
working images, the verification kNN's tile -> render pass by numpy's argmax over axis 0, the
numba compositing kernels; ``no-extensions`` is today's defaults without the C++ extensions
(numba compositing and projection, numpy's neighbour passes): what an install without a C++
compiler runs;
``last-release`` is today's code as the release before this one ran it: every survivor of an
iteration rendered and fused (``fusion_k`` 0) and the drone images' features extracted after
SfM, not beside it; ``all-pairs`` is today's defaults with SfM matching every image pair, as
the release before this one did at up to 40 views (``sfm_pairs`` exhaustive); ``avx2`` is
today's defaults with the compositing kernels in AVX2, as on a CPU without AVX-512 (and as the
release before this one ran everywhere).
``every-extent`` is today's defaults with T=0 verified on every extent (``extent_stop`` 0), as
before stop 39.
Prints per scene and configuration the stage times, the true tile's rank and verified inliers
and the fix error, then the median wall time of each and their ratio.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).parent.resolve()]


def _profile_query() -> Any:
    spec = importlib.util.spec_from_file_location(
        "profile_query", Path(__file__).with_name("profile_query.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@contextmanager
def previous_release() -> Iterator[None]:
    """The code paths the speed work replaced, restored for the duration."""
    import worker.localize.nearest as nn
    import worker.pipeline as pipeline
    from worker.sfm import SfMConfig

    column_argmax, sfm_config = nn.column_argmax, pipeline.SfMConfig

    def guided_always(**kw: Any) -> SfMConfig:
        return SfMConfig(guided_matching="always", **kw)

    nn.column_argmax = lambda sim: sim.argmax(axis=0)
    pipeline.SfMConfig = guided_always  # type: ignore[assignment, misc]
    try:
        with no_extensions():
            yield
    finally:
        nn.column_argmax, pipeline.SfMConfig = column_argmax, sfm_config


@contextmanager
def no_extensions() -> Iterator[None]:
    """The numba rasterizer kernels and numpy's neighbour passes, as without a compiler."""
    import worker.localize.nearest as nn
    from worker.splat import _cpu

    compositing, nearest = _cpu.COMPOSITING, nn._nearest
    _cpu.COMPOSITING, nn._nearest = "numba", None
    try:
        yield
    finally:
        _cpu.COMPOSITING, nn._nearest = compositing, nearest


@contextmanager
def avx2_only() -> Iterator[None]:
    """The compiled compositing kernels in AVX2, as on a CPU without AVX-512."""
    from worker.splat import _cpu

    compositing = _cpu.COMPOSITING
    _cpu.COMPOSITING = "avx2"
    try:
        yield
    finally:
        _cpu.COMPOSITING = compositing


@contextmanager
def last_release() -> Iterator[None]:
    """The drone images' features extracted after SfM (no early extraction)."""
    from worker.localize import steps

    start = steps.EarlyDroneFeatures.start
    steps.EarlyDroneFeatures.start = lambda self, images: None  # type: ignore[method-assign]
    try:
        yield
    finally:
        steps.EarlyDroneFeatures.start = start  # type: ignore[method-assign]


CONFIGS: dict[str, tuple[dict[str, Any], Callable[[], Any] | None]] = {
    "previous": ({"splat_train_size": 0}, previous_release),
    "no-extensions": ({}, no_extensions),
    "avx2": ({}, avx2_only),
    "last-release": ({"fusion_k": 0}, last_release),
    "all-pairs": ({"sfm_pairs": "exhaustive"}, None),
    "every-extent": ({"extent_stop": 0}, None),
    "today": ({}, None),
}


def warm_up() -> None:
    """Compile the numba kernels (training's pinhole passes, the ortho renders) before any
    timed run: on disk their cache is per source path, so a fresh checkout compiles once and
    the first configuration timed would pay for it."""
    import numpy as np
    import torch

    from worker.splat import TrainConfig, TrainView, intrinsics, look_at, rasterize, train
    from worker.splat.model import GaussianModel

    rng = np.random.default_rng(0)
    init = GaussianModel.from_points(rng.normal(size=(200, 3)), rng.random((200, 3)))
    view = TrainView(rng.random((32, 32, 3), dtype=np.float32),
                     look_at(torch.tensor([0.0, -4.0, 3.0]), torch.zeros(3)),
                     intrinsics(30.0, 30.0, 16.0, 16.0), 32, 32)
    for compositing in (no_extensions, nullcontext):  # both compositing kernels
        with compositing():
            model = train([view], init, TrainConfig(iterations=3))
            with torch.no_grad():
                rasterize(model.means, model.quats, torch.exp(model.log_scales),
                          torch.sigmoid(model.logit_opacities), model.sh_dc[:, 0],
                          look_at(torch.tensor([0.0, 0.0, 5.0]), torch.zeros(3),
                                  torch.tensor([0.0, 1.0, 0.0])),
                          torch.diag(torch.tensor([8.0, 8.0, 1.0])), 32, 32,
                          camera_model="ortho")


def run_one(scene: Path, gallery: Any, work: Path, opts: dict[str, Any],
            context: Callable[[], Any] | None) -> tuple[float, Any]:
    import shutil

    from worker.pipeline import PipelineConfig, localize_scene

    shutil.rmtree(work, ignore_errors=True)
    cfg = PipelineConfig.from_options(opts)
    with (context or nullcontext)():
        t0 = time.perf_counter()
        result = localize_scene(scene, work, cfg, gallery=gallery,
                                extractor=gallery.load_extractor())
        return time.perf_counter() - t0, result


def describe(result: Any, truth: dict[str, Any]) -> tuple[int | None, int, float | None]:
    from worker.geo import distance_m
    from worker.metrics import rank_of

    tid = truth["tile_id"]
    rank = rank_of(tid, [t.tile_id for t in result.ranking])
    inliers = max((it.inliers.get(tid, 0) for it in result.iterations), default=0)
    err = None
    if result.location is not None:
        lat, lon = truth["target_latlon"]
        err = distance_m(result.location.lat, result.location.lon, lat, lon)
    return rank, inliers, err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setting", default="base")
    ap.add_argument("--seeds", type=int, nargs="+", default=[301, 302])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, default=24)
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    pq = _profile_query()
    warm_up()
    walls: dict[str, list[float]] = {c: [] for c in args.configs}
    print("| scene | config | wall s | SfM s | training s | retrieval s | rank | true tile's "
          "inliers | fix error m |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for seed in args.seeds:
        ns = argparse.Namespace(setting=args.setting, seed=seed, size=args.size,
                                views=args.views, out=args.out)
        scene, gallery = pq._synth_query(ns)
        truth_file = scene.parent.parent / "ground_truth.json"
        truth = json.loads(truth_file.read_text())["scenes"][scene.name]
        for name in args.configs:
            opts, context = CONFIGS[name]
            wall, result = run_one(scene, gallery, args.out / "work" / f"{seed}-{name}",
                                   {**opts, "views": args.views}, context)
            walls[name].append(wall)
            rank, inl, err = describe(result, truth)
            t = result.timings
            print(f"| {args.setting}-{seed} | {name} | {wall:.1f} | {t.get('reconstruct_s', 0):.1f}"
                  f" | {t.get('train_s', 0):.1f} | {t.get('retrieve_s', 0):.1f} | {rank} | {inl}"
                  f" | {'-' if err is None else f'{err:.1f}'} |", flush=True)
    med = {n: statistics.median(v) for n, v in walls.items()}
    print("\n| config | median wall s |\n| --- | --- |")
    for n, v in med.items():
        print(f"| {n} | {v:.1f} |")
    for base in ("previous", "no-extensions", "last-release", "all-pairs"):
        if base in med and "today" in med:
            print(f"| ratio ({base} / today) | {med[base] / med['today']:.2f}x |")


if __name__ == "__main__":
    main()
