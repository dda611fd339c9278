"""An evaluation's progress and metrics, derived from its scene rows when it is read."""

from __future__ import annotations

import statistics
from typing import Any

from service.models.evaluations import (
    SCENE_FAILED,
    SCENE_PENDING,
    SCENE_RUNNING,
    SCENE_SUCCEEDED,
    Evaluation,
)
from worker.metrics import summarize as retrieval_summary


def summarize(ev: Evaluation) -> dict[str, Any]:
    """Progress and metrics of the finished scenes (R@K and AP in percent, as the paper)."""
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
            "progress": finished / total if total else 0.0, "metrics": metrics}
