from __future__ import annotations

import json
from pathlib import Path

import pytest

from worker.datasets import DatasetError, Scene, open_dataset
from worker.evaluate import aggregate, run_scenes, write_report
from worker.result import GeoFix, IterationRecord, LocalizationResult, TileScore


def _touch(p: Path) -> None:
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"\xff\xd8")


def test_university1652_layout(tmp_path: Path) -> None:
    for sid in ("0001", "0002"):
        for n in (10, 2, 1):
            _touch(tmp_path / "test" / "query_drone" / sid / f"image-{n:02d}.jpeg")
        _touch(tmp_path / "test" / "gallery_satellite" / sid / f"{sid}.jpg")
    _touch(tmp_path / "test" / "gallery_satellite" / "9999" / "9999.jpg")  # distractor
    ds = open_dataset(tmp_path, "university1652")
    assert [s.scene_id for s in ds.scenes] == ["0001", "0002"]
    assert [p.name for p in ds.scenes[0].images] == [
        "image-01.jpeg",
        "image-02.jpeg",
        "image-10.jpeg",
    ]
    assert ds.scenes[0].true_tile == "0001"
    assert ds.gallery_dir == tmp_path / "test" / "gallery_satellite"
    assert open_dataset(tmp_path / "test", "university1652").scenes == ds.scenes


def test_sues200_layout_and_heights(tmp_path: Path) -> None:
    for h in (150, 300):
        for n in range(3):
            _touch(tmp_path / "drone-view" / "0007" / str(h) / f"{n}.jpg")
    _touch(tmp_path / "satellite-view" / "0007" / "0.png")
    ds = open_dataset(tmp_path, "sues200", height=150)
    assert len(ds.scenes) == 1 and len(ds.scenes[0].images) == 3
    assert open_dataset(tmp_path, "sues200", height=200).scenes == ()
    with pytest.raises(DatasetError, match="heights"):
        open_dataset(tmp_path, "sues200", height=123)
    with pytest.raises(DatasetError, match="University-1652"):
        open_dataset(tmp_path, "university1652")


def _result(ids: list[str], fix: tuple[float, float] | None) -> LocalizationResult:
    ranking = [TileScore(t, 1.0 - 0.1 * i) for i, t in enumerate(ids)]
    return LocalizationResult(
        mode="full",
        ranking=ranking,
        location=None if fix is None else GeoFix(fix[0], fix[1], 5.0),
        iterations=[IterationRecord(0, list(reversed(ranking))), IterationRecord(1, ranking)],
    )


def test_run_is_resumable_and_metrics_add_up(tmp_path: Path) -> None:
    geo = {"a": (0.0, 0.0), "b": (0.0, 0.001), "c": (0.001, 0.0)}
    scenes = [Scene("s1", (), "a"), Scene("s2", (), "b"), Scene("s3", (), "c")]
    calls: list[str] = []

    def localize(scene: Scene) -> LocalizationResult:
        calls.append(scene.scene_id)
        if scene.scene_id == "s3":
            raise RuntimeError("SfM exploded")
        return _result(["a", "b", "c"], (0.0, 0.0))

    recs = run_scenes(scenes, "full", tmp_path, localize, geo.get)
    assert calls == ["s1", "s2", "s3"]
    assert [r["rank"] for r in recs] == [1, 2, None]
    assert "SfM exploded" in recs[2]["error"]
    # Resume: nothing is recomputed.
    again = run_scenes(scenes, "full", tmp_path, localize, geo.get)
    assert calls == ["s1", "s2", "s3"] and [r["rank"] for r in again] == [1, 2, None]
    m = aggregate(recs)
    assert m["R@1"] == pytest.approx(100 / 3) and m["R@5"] == pytest.approx(200 / 3)
    assert m["AP"] == pytest.approx(100 * (1 + 0.25) / 3)
    assert m["failed"] == 1
    assert m["R@1_per_iteration"] == pytest.approx([0.0, 100 / 3])
    # s2's top tile "a" is ~111 m from its true tile "b"; its fix at (0, 0) likewise.
    assert m["top1_error_m"]["n"] == 2
    assert m["top1_error_m"]["median"] == pytest.approx(111.3 / 2, rel=0.01)
    metrics = write_report(tmp_path, {"full": recs})
    assert (tmp_path / "error_cdf.png").stat().st_size > 1000
    assert (tmp_path / "recall_per_iteration.png").is_file()
    assert "| full | 3 |" in (tmp_path / "metrics.md").read_text()
    assert json.loads((tmp_path / "metrics.json").read_text()) == json.loads(json.dumps(metrics))
