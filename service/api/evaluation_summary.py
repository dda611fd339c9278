"""An evaluation's progress and metrics, derived from its scene rows when it is read."""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from datetime import datetime
from typing import Any

from service.crud.jobs import naive_utc
from service.models.base import utcnow
from service.models.evaluations import (
    SCENE_FAILED,
    SCENE_PENDING,
    SCENE_RUNNING,
    SCENE_SUCCEEDED,
    Evaluation,
    EvaluationScene,
)
from worker.metrics import summarize as retrieval_summary


def summarize(ev: Evaluation, now: datetime | None = None) -> dict[str, Any]:
    """Progress, ETA and metrics of the finished scenes (R@K and AP in percent, as the paper)."""
    counts = {k: 0 for k in (SCENE_PENDING, SCENE_RUNNING, SCENE_SUCCEEDED, SCENE_FAILED)}
    for sc in ev.scenes:
        counts[sc.state] = counts.get(sc.state, 0) + 1
    done = [sc for sc in ev.scenes if sc.state == SCENE_SUCCEEDED]
    errors = [sc.error_m for sc in done if sc.error_m is not None]
    metrics: dict[str, Any] = dict(retrieval_summary([sc.rank for sc in done]))
    metrics["error_m_mean"] = sum(errors) / len(errors) if errors else None
    metrics["error_m_median"] = statistics.median(errors) if errors else None
    total = len(ev.scenes)
    finished = counts[SCENE_SUCCEEDED] + counts[SCENE_FAILED]
    return {"scenes": total, "counts": counts,
            "progress": finished / total if total else 0.0, "metrics": metrics,
            "eta": estimate_eta(ev.scenes, now or utcnow()),
            "r1_per_iteration": iteration_recall(done)}


def scene_seconds(sc: EvaluationScene, end: datetime | None = None) -> float | None:
    """Seconds from the scene's last claim to ``end`` (default: its finish); None if either
    time is unknown (rows stored before revision 0006 have no start)."""
    end = end or sc.finished_at
    if sc.started_at is None or end is None:
        return None
    return max((naive_utc(end) - naive_utc(sc.started_at)).total_seconds(), 0.0)


def estimate_eta(scenes: Sequence[EvaluationScene], now: datetime) -> dict[str, Any]:
    """Seconds until the last scene should finish, from the scene times measured so far.

    Estimate: every scene still to run is assumed to take the mean measured time of the
    finished ones (succeeded or failed: failures hold a worker too); a running scene has
    that mean less its elapsed time left (never below zero). That work is divided over the
    workers in use now, counted as the scenes running now (each worker process, one per
    Celery concurrency slot, runs one scene at a time; an idle worker does not speed the run
    up, a dead one's scene counts until the reaper releases it), and is never shorter than
    the longest running scene's own remainder. Unknown (None) before any scene has a
    measured time, or while scenes wait and none runs.
    """
    times = [t for sc in scenes if sc.state in (SCENE_SUCCEEDED, SCENE_FAILED)
             if (t := scene_seconds(sc)) is not None]
    running = [sc for sc in scenes if sc.state == SCENE_RUNNING]
    pending = sum(1 for sc in scenes if sc.state == SCENE_PENDING)
    mean = sum(times) / len(times) if times else None
    out: dict[str, Any] = {"seconds": None, "scene_seconds_mean": mean,
                           "timed_scenes": len(times), "workers": len(running)}
    if scenes and not running and not pending:
        out["seconds"] = 0.0
    elif mean is not None and running:
        left = [max(mean - (scene_seconds(sc, now) or 0.0), 0.0) for sc in running]
        out["seconds"] = max((pending * mean + sum(left)) / len(running), max(left))
    return out


def iteration_recall(done: Sequence[EvaluationScene]) -> dict[str, Any]:
    """R@1 in percent after each refinement iteration (T=0 first) and of the final ranking,
    over the succeeded scenes whose per-iteration ranks are stored; ``unknown`` counts those
    without (stored before revision 0006). A scene with fewer iterations than others (one
    that fell back to the drone images' own ranking, say) keeps its last rank at later T."""
    known = [sc for sc in done if sc.iteration_ranks]
    per_scene = [list(sc.iteration_ranks or []) for sc in known]
    n_it = max((len(ranks) for ranks in per_scene), default=0)

    def r1(ranks: list[int | None]) -> float:
        return 100.0 * sum(1 for r in ranks if r is not None and r <= 1) / len(ranks)

    values = [r1([ranks[min(t, len(ranks) - 1)] for ranks in per_scene]) for t in range(n_it)]
    return {"scenes": len(known), "unknown": len(done) - len(known), "values": values,
            "final": r1([sc.rank for sc in known]) if known else None}


def duration_text(seconds: float | None) -> str:
    """A duration as a person reads it: '45 s', '2 min 30 s', '3 h 05 min'; '–' if unknown."""
    if seconds is None:
        return "–"
    s = round(seconds)
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"
