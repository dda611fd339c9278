"""Batch evaluation: one query per scene, resumable, with the paper's metrics and plots.

Per-scene records are written as they finish (``<out>/scenes/<mode>/<scene_id>.json``), so an
interrupted run continues where it stopped and a queue of workers can share one output folder.
Metrics: R@1/5/10 and AP (University-1652's definition, see ``worker.metrics``), the
metre error of the top-1 tile's centre and of our metric fix when ground truth has coordinates,
and R@1 after each refinement iteration.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from worker.datasets import Scene
from worker.geo import distance_m
from worker.metrics import average_precision, rank_of, summarize
from worker.result import LocalizationResult

log = logging.getLogger(__name__)

TileGeo = Callable[[str], "tuple[float, float] | None"]


@dataclass(frozen=True)
class SceneOutcome:
    record: dict[str, Any]
    skipped: bool  # already present from an earlier run


def scene_record(scene: Scene, result: LocalizationResult, tile_geo: TileGeo) -> dict[str, Any]:
    """What we keep per scene: enough to recompute every metric without re-running it."""
    ids = [t.tile_id for t in result.ranking]
    rank = rank_of(scene.true_tile, ids)
    truth = _truth_latlon(scene, tile_geo)
    top1_err = fix_err = None
    if truth is not None and ids:
        top = tile_geo(ids[0])
        if top is not None:
            top1_err = distance_m(*truth, *top)
        if result.location is not None:
            fix_err = distance_m(*truth, result.location.lat, result.location.lon)
    return {
        "scene_id": scene.scene_id,
        "mode": result.mode,
        "true_tile": scene.true_tile,
        "rank": rank,
        "ap": average_precision(rank),
        "iteration_ranks": [
            rank_of(scene.true_tile, [t.tile_id for t in it.ranking]) for it in result.iterations
        ],
        "top1_error_m": top1_err,
        "fix_error_m": fix_err,
        "location": None if result.location is None else vars(result.location),
        "ranking": [[t.tile_id, round(t.score, 6)] for t in result.ranking[:20]],
        "timings": result.timings,
        "notes": result.notes,
    }


def _truth_latlon(scene: Scene, tile_geo: TileGeo) -> tuple[float, float] | None:
    t = scene.truth
    if "lat" in t and "lon" in t:
        return float(t["lat"]), float(t["lon"])
    return tile_geo(scene.true_tile)


def record_path(out_dir: Path, mode: str, scene_id: str) -> Path:
    return out_dir / "scenes" / mode / f"{scene_id}.json"


def run_scenes(
    scenes: Iterable[Scene],
    mode: str,
    out_dir: Path,
    localize: Callable[[Scene], LocalizationResult],
    tile_geo: TileGeo,
    on_done: Callable[[SceneOutcome], Any] | None = None,
) -> list[dict[str, Any]]:
    """Localize every scene not already recorded; returns all records (old and new)."""
    records = []
    for scene in scenes:
        path = record_path(out_dir, mode, scene.scene_id)
        if path.is_file():
            rec, skipped = json.loads(path.read_text()), True
        else:
            t0 = time.perf_counter()
            try:
                result = localize(scene)
                rec = scene_record(scene, result, tile_geo)
            except Exception as exc:  # one bad scene must not end a 701-scene run
                log.exception("scene %s failed", scene.scene_id)
                rec = {
                    "scene_id": scene.scene_id,
                    "mode": mode,
                    "true_tile": scene.true_tile,
                    "rank": None,
                    "ap": 0.0,
                    "iteration_ranks": [],
                    "error": f"{type(exc).__name__}: {exc}",
                }
            rec["seconds"] = time.perf_counter() - t0
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(rec, indent=1))
            os.replace(tmp, path)  # atomic: a killed run never leaves half a record
            skipped = False
        records.append(rec)
        if on_done is not None:
            on_done(SceneOutcome(rec, skipped))
    return records


def aggregate(records: list[dict[str, Any]]) -> dict[str, Any]:
    m: dict[str, Any] = summarize([r.get("rank") for r in records])
    m["failed"] = sum(1 for r in records if "error" in r)
    n_it = max((len(r.get("iteration_ranks", [])) for r in records), default=0)
    m["R@1_per_iteration"] = [
        100.0
        * sum(
            1
            for r in records
            if len(r.get("iteration_ranks", [])) > i
            and r["iteration_ranks"][i] is not None
            and r["iteration_ranks"][i] <= 1
        )
        / max(len(records), 1)
        for i in range(n_it)
    ]
    for key in ("top1_error_m", "fix_error_m"):
        errs = [r[key] for r in records if r.get(key) is not None]
        if errs:
            m[key] = {
                "median": float(np.median(errs)),
                "mean": float(np.mean(errs)),
                "within_25m": 100.0 * float(np.mean(np.asarray(errs) <= 25.0)),
                "n": len(errs),
            }
    secs = [r["seconds"] for r in records if "seconds" in r]
    if secs:
        m["seconds_per_scene"] = float(np.mean(secs))
    return m


def markdown_table(metrics_by_mode: dict[str, dict[str, Any]]) -> str:
    lines = [
        "| mode | queries | R@1 | R@5 | R@10 | AP | top-1 median err (m) | fix median err (m) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for mode, m in metrics_by_mode.items():

        def med(key: str, m: dict[str, Any] = m) -> str:
            return f"{m[key]['median']:.1f}" if key in m else "–"

        lines.append(
            f"| {mode} | {m['queries']} | {m['R@1']:.2f} | {m['R@5']:.2f} | {m['R@10']:.2f} | "
            f"{m['AP']:.2f} | {med('top1_error_m')} | {med('fix_error_m')} |"
        )
    return "\n".join(lines) + "\n"


def write_report(
    out_dir: Path, records_by_mode: dict[str, list[dict[str, Any]]]
) -> dict[str, dict[str, Any]]:
    """metrics.json, metrics.md and the plots (error CDF like the paper's Fig. 8; R@1 per
    iteration)."""
    metrics = {mode: aggregate(recs) for mode, recs in records_by_mode.items()}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out_dir / "metrics.md").write_text(markdown_table(metrics))
    _plots(out_dir, records_by_mode, metrics)
    return metrics


def _plots(
    out_dir: Path,
    records_by_mode: dict[str, list[dict[str, Any]]],
    metrics: dict[str, dict[str, Any]],
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    drew = False
    for mode, recs in records_by_mode.items():
        for key, style in (("top1_error_m", "-"), ("fix_error_m", "--")):
            errs = np.sort([r[key] for r in recs if r.get(key) is not None])
            if len(errs):
                frac = np.arange(1, len(errs) + 1) / len(recs)
                label = f"{mode} ({'top-1 tile' if key == 'top1_error_m' else 'metric fix'})"
                ax.step(errs, 100 * frac, style, where="post", label=label)
                drew = True
    ax.set_xlabel("localization error (m)")
    ax.set_ylabel("queries within error (%)")
    ax.set_title("Error CDF")
    if drew:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "error_cdf.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 4))
    for mode, m in metrics.items():
        per_it = m.get("R@1_per_iteration", [])
        if per_it:
            ax.plot(range(len(per_it)), per_it, marker="o", label=mode)
    ax.set_xlabel("iteration t")
    ax.set_ylabel("R@1 (%)")
    ax.set_title("R@1 per iteration")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "recall_per_iteration.png", dpi=120)
    plt.close(fig)
