"""What the evaluation page and GET /evaluations/{id} tell a person following a run: scene
counts, an ETA from the measured scene times, R@1 so far and R@1 per refinement iteration."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api.evaluation_summary import duration_text, estimate_eta, summarize
from service.config import Settings
from service.crud import evaluations as eval_crud
from service.db import session_scope
from service.models.evaluations import Evaluation, EvaluationScene

NOW = datetime(2026, 12, 17, 12, 0, tzinfo=UTC)


def _scene(state: str, *, took_s: float | None = None, running_for_s: float | None = None,
           rank: int | None = None, iteration_ranks: list[int | None] | None = None,
           ) -> EvaluationScene:
    """A scene row as the workers leave it: a finished one took ``took_s`` from its claim."""
    sc = EvaluationScene(scene_id="s", images_dir="/d", true_tile_id="t", truth={},
                         state=state, attempts=1, rank=rank, ap=None,
                         iteration_ranks=iteration_ranks)
    if took_s is not None:
        sc.finished_at = NOW - timedelta(minutes=5)
        sc.started_at = sc.finished_at - timedelta(seconds=took_s)
    if running_for_s is not None:
        sc.started_at = NOW - timedelta(seconds=running_for_s)
    return sc


def _evaluation(scenes: list[EvaluationScene]) -> Evaluation:
    return Evaluation(id="e", key="k", dataset_path="/d", layout="sues200", options={},
                      state="running", scenes=scenes)


def test_counts_and_r1_so_far() -> None:
    ev = _evaluation([_scene("succeeded", rank=1), _scene("succeeded", rank=4),
                      _scene("failed"), _scene("running", running_for_s=1),
                      _scene("pending"), _scene("pending")])
    s = summarize(ev, NOW)
    assert s["counts"] == {"pending": 2, "running": 1, "succeeded": 2, "failed": 1}
    assert s["progress"] == pytest.approx(3 / 6)
    assert s["metrics"]["R@1"] == 50.0 and s["metrics"]["R@5"] == 100.0
    assert s["metrics"]["queries"] == 2  # failed scenes are not queries


def test_eta_spreads_the_work_left_over_the_running_scenes() -> None:
    finished = [_scene("succeeded", took_s=60), _scene("failed", took_s=120)]  # mean 90 s
    pending = [_scene("pending") for _ in range(3)]
    one = estimate_eta([*finished, *pending, _scene("running", running_for_s=30)], NOW)
    # 3 queued x 90 s + 60 s left of the running scene, one worker
    assert one == {"seconds": pytest.approx(330.0), "scene_seconds_mean": 90.0,
                   "timed_scenes": 2, "workers": 1}
    two = estimate_eta([*finished, *pending, _scene("running", running_for_s=30),
                        _scene("running", running_for_s=100)], NOW)
    # the overdue scene counts as nearly done (0 s left); two workers share 330 s
    assert two["seconds"] == pytest.approx(165.0) and two["workers"] == 2


def test_eta_at_the_tail_is_the_longest_running_scene() -> None:
    scenes = [_scene("succeeded", took_s=90), _scene("running", running_for_s=10),
              _scene("running", running_for_s=80)]
    # (80 + 10) / 2 workers would be 45 s, but one scene alone still needs 80 s
    assert estimate_eta(scenes, NOW)["seconds"] == pytest.approx(80.0)


def test_eta_unknown_without_a_measured_scene_or_a_running_one() -> None:
    # rows stored before start times were kept have no measured time
    old = [_scene("succeeded", rank=1), _scene("running", running_for_s=5), _scene("pending")]
    assert estimate_eta(old, NOW)["seconds"] is None
    stalled = [_scene("succeeded", took_s=60), _scene("pending")]  # no worker on it
    assert estimate_eta(stalled, NOW) == {"seconds": None, "scene_seconds_mean": 60.0,
                                          "timed_scenes": 1, "workers": 0}
    assert estimate_eta([_scene("succeeded", took_s=60)], NOW)["seconds"] == 0.0
    assert estimate_eta([], NOW)["seconds"] is None  # still planning


def test_r1_per_iteration_over_the_scenes_that_stored_it() -> None:
    ev = _evaluation([
        _scene("succeeded", rank=1, iteration_ranks=[2, 1, 1]),
        _scene("succeeded", rank=1, iteration_ranks=[1, 1, 1]),
        _scene("succeeded", rank=2, iteration_ranks=[None, 3, 2]),  # missed at T=0
        _scene("succeeded", rank=1, iteration_ranks=[1]),  # fell back to T=0 only
        _scene("succeeded", rank=5),  # stored before per-iteration ranks: unknown
        _scene("failed"), _scene("pending"),
    ])
    per_it = summarize(ev, NOW)["r1_per_iteration"]
    assert per_it["scenes"] == 4 and per_it["unknown"] == 1
    assert per_it["values"] == [50.0, 75.0, 75.0]  # the fallback keeps its T=0 rank
    assert per_it["final"] == 75.0
    assert summarize(ev, NOW)["metrics"]["R@1"] == 60.0  # so far: every succeeded scene


def test_r1_per_iteration_unknown_for_old_rows_only() -> None:
    ev = _evaluation([_scene("succeeded", rank=1), _scene("running", running_for_s=1)])
    assert summarize(ev, NOW)["r1_per_iteration"] == {"scenes": 0, "unknown": 1,
                                                      "values": [], "final": None}


def test_duration_text() -> None:
    assert [duration_text(s) for s in (None, 0, 44.6, 150, 3600 * 3 + 300)] == [
        "–", "0 s", "45 s", "2 min 30 s", "3 h 05 min"]


def _stored_result() -> dict[str, Any]:
    """What a worker stores for a scene: the harness's record of a two-iteration result whose
    true tile t1 climbs from rank 3 at T=0 to rank 1."""
    from service.jobs.runner import scene_outcome
    from worker.datasets import Scene
    from worker.evaluate import scene_record
    from worker.result import IterationRecord, LocalizationResult, TileScore

    def ranking(*ids: str) -> list[TileScore]:
        return [TileScore(t, 1.0 - 0.1 * i) for i, t in enumerate(ids)]

    result = LocalizationResult(
        "full", ranking("t1", "t2", "t3"), None,
        [IterationRecord(0, ranking("t2", "t3", "t1")), IterationRecord(1, ranking("t2", "t1")),
         IterationRecord(2, ranking("t1", "t2"))])
    rec = scene_record(Scene("s1", (), "t1"), result, lambda _tile: None)
    return scene_outcome(rec)


def test_scene_outcome_keeps_every_iterations_rank() -> None:
    out = _stored_result()
    assert out["iteration_ranks"] == [3, 2, 1] and out["rank"] == 1


def _store_evaluation(url: str) -> str:
    """Three scenes: one finished through claim_scene / finish_scene as a worker does, one
    running, one queued."""
    with session_scope(url) as s:
        ev, _ = eval_crud.get_or_create_evaluation(session=s, dataset_path="/d",
                                                   layout="sues200", options={})
        eval_crud.add_scenes(session=s, evaluation_id=ev.id, scenes=[
            eval_crud.SceneRow(f"s{i}", "/d", "t1", {}) for i in range(3)])
        ev_id = ev.id
        pks = eval_crud.unfinished_scene_ids(session=s, evaluation_id=ev_id)
    for pk in pks[:2]:
        with session_scope(url) as s:
            claim = eval_crud.claim_scene(session=s, scene_pk=pk,
                                          stale_after=timedelta(seconds=60))
        if pk == pks[0]:
            assert claim is not None
            with session_scope(url) as s:
                eval_crud.finish_scene(session=s, claim=claim, **_stored_result())
    return ev_id


def test_get_evaluation_reports_progress_and_iterations(client: TestClient,
                                                        settings: Settings) -> None:
    ev_id = _store_evaluation(settings.resolved_database_url)
    r = client.get(f"/evaluations/{ev_id}", headers={"Authorization": "Bearer s3cret"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["counts"] == {"pending": 1, "running": 1, "succeeded": 1, "failed": 0}
    assert body["metrics"]["R@1"] == 100.0
    assert body["r1_per_iteration"] == {"scenes": 1, "unknown": 0,
                                        "values": [0.0, 0.0, 100.0], "final": 100.0}
    eta = body["eta"]
    assert eta["timed_scenes"] == 1 and eta["workers"] == 1
    # the finished scene took well under a second here, so one queued scene is left to run
    assert 0.0 <= eta["scene_seconds_mean"] < 5 and 0.0 <= eta["seconds"] < 10
    done, running, queued = body["scene_results"]
    assert done["iteration_ranks"] == [3, 2, 1] and done["started_at"] is not None
    assert done["finished_at"] >= done["started_at"]
    assert running["iteration_ranks"] is None and running["started_at"] is not None
    assert running["finished_at"] is None
    assert queued["started_at"] is None and queued["state"] == "pending"
