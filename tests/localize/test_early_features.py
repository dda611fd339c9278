"""The drone images' features extracted beside SfM give what extracting them afterwards gives."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pytest

from worker.localize.run import MODE_PLANS, PipelineError, Run, read_rgb
from worker.localize.run_config import PipelineConfig
from worker.localize.steps import EarlyDroneFeatures, drone_features


class MeanColour:
    """A tiny deterministic extractor: each image's mean colour, unit norm; records the threads
    it ran on."""

    def __init__(self, fail: bool = False) -> None:
        self.threads: list[str] = []
        self.images = 0
        self.fail = fail

    def extract(self, images: Sequence[np.ndarray]) -> np.ndarray:
        self.threads.append(threading.current_thread().name)
        self.images += len(images)
        if self.fail:
            raise PipelineError("extractor failed")
        rows = np.array([im.reshape(-1, 3).mean(0) + 1.0 for im in images], np.float32)
        return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def _images(folder: Path, n: int) -> list[Path]:
    folder.mkdir()
    rng = np.random.default_rng(0)
    paths = []
    for k in range(n):
        p = folder / f"{k:04d}.png"
        cv2.imwrite(str(p), rng.integers(0, 255, (16, 16, 3), dtype=np.uint8))
        paths.append(p)
    return paths


def _run(tmp_path: Path, **options: object) -> Run:
    cfg = PipelineConfig.from_options({"mode": "full", **options})
    return Run(cfg, MODE_PLANS[cfg.mode], tmp_path, lambda *_: None, "cpu")


def test_early_rows_of_the_registered_images_give_the_same_mean(tmp_path: Path) -> None:
    images = _images(tmp_path / "images", 6)
    registered = [images[k] for k in (0, 2, 3, 5)]  # SfM left two out
    run = _run(tmp_path)
    early_ex = MeanColour()
    with EarlyDroneFeatures(run, early_ex) as early:
        early.start(images)
        q_early, mean_early = drone_features(run, early_ex, registered, early)
    assert early_ex.threads and early_ex.threads[0].startswith("drone-features")
    assert early_ex.images == 6  # every ingested image once, none again afterwards
    assert "drone_features_beside_sfm_s" in run.timings
    late_ex = MeanColour()
    q_late, mean_late = drone_features(_run(tmp_path), late_ex, registered)
    assert late_ex.images == 4
    assert mean_early is not None and mean_late is not None
    np.testing.assert_allclose(mean_early, mean_late, rtol=1e-6)
    np.testing.assert_allclose(q_early, q_late, rtol=1e-6)  # initial "mean": f_0 is the mean


def test_images_not_extracted_early_are_extracted_then(tmp_path: Path) -> None:
    images = _images(tmp_path / "images", 4)
    other = _images(tmp_path / "other", 2)
    run = _run(tmp_path)
    ex = MeanColour()
    with EarlyDroneFeatures(run, ex) as early:
        early.start(images)
        assert early.rows(other) is None
        _, mean = drone_features(run, ex, other, early)
    assert ex.images == 4 + 2 and mean is not None


def test_nothing_runs_early_when_no_mean_is_needed(tmp_path: Path) -> None:
    images = _images(tmp_path / "images", 3)
    run = _run(tmp_path, initial="single", drone_candidates=False, fallback="fused")
    ex = MeanColour()
    with EarlyDroneFeatures(run, ex) as early:
        early.start(images)
        query, mean = drone_features(run, ex, images, early)
    assert mean is None and ex.images == 1  # f_0 alone, as before


def test_an_early_failure_is_raised_where_the_features_are_needed(tmp_path: Path) -> None:
    images = _images(tmp_path / "images", 3)
    run = _run(tmp_path)
    with EarlyDroneFeatures(run, MeanColour(fail=True)) as early:
        early.start(images)
        with pytest.raises(PipelineError, match="extractor failed"):
            drone_features(run, MeanColour(), images, early)


def test_a_single_image_f0_is_taken_from_the_rows_already_extracted(tmp_path: Path) -> None:
    images = _images(tmp_path / "images", 5)
    run = _run(tmp_path, initial="single")  # the drone candidates still need the mean
    ex = MeanColour()
    query, mean = drone_features(run, ex, images)
    assert mean is not None and ex.images == 5  # not a sixth extraction for f_0
    f0 = int(np.random.default_rng(run.cfg.seed).integers(len(images)))
    alone = MeanColour().extract([read_rgb(images[f0])])[0]
    np.testing.assert_allclose(query, alone, rtol=1e-6)
