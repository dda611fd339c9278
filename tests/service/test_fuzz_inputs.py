"""Fuzzed input, property-based (issue 26 item 3): uploads, the multipart form, job options and
evaluation folders from the strategies of ``fuzz_strategies``, run by ``fuzz_harness``.

Property of every case: the API never answers 5xx, every refusal is a 4xx with a reason in the
body, and where the API accepts a case, the step a worker runs first on it (claim, images from
SQL, config, ingest; for evaluations ``plan_evaluation`` and the first scenes' ingest and score
record) either succeeds or fails with one of the project's own errors, stored and shown by the
API. A few hundred cases here; ``bench/fuzz_inputs.py`` runs ten thousand. Each bug the fuzzing
found is kept below as an ``@example`` (or a plain test) that failed before its fix.
"""

from __future__ import annotations

import os
import shutil
import struct
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from fuzz_harness import Harness, Outcome
from fuzz_strategies import (
    Entry,
    EvaluationCase,
    FormCase,
    Member,
    OptionsCase,
    Raw,
    UploadCase,
    build_zip,
    encoded_image,
    evaluation_cases,
    form_cases,
    options_cases,
    to_json,
    upload_cases,
)
from hypothesis import HealthCheck, example, given, settings

from worker.images import read_image, write_image
from worker.ingest import ingest_images

# Derandomized: the suite draws the same cases on every run (the bench varies the seed).
FUZZ = settings(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
IMG = encoded_image(".jpg", 24, 24, 3, 5)
GOOD = [Member(f"views/{i}.jpg", encoded_image(".jpg", 24, 24, 3, i)) for i in range(3)]


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Harness]:
    # On a RAM disk where there is one: each case commits to SQLite several times, and a disk's
    # flushes made the module twice as slow.
    shm = Path("/dev/shm")
    root = Path(tempfile.mkdtemp(prefix="geoloc-fuzz-", dir=shm)) if shm.is_dir() else (
        tmp_path_factory.mktemp("fuzz"))
    try:
        with Harness(root) as h:
            yield h
    finally:
        shutil.rmtree(root, ignore_errors=True)


def holds(h: Harness, category: str, case: object) -> Outcome:
    out = h.run(category, case)
    assert not out.failed, "\n".join(out.problems)
    return out


# --- regressions: the cases that failed before their fix ------------------------------------


def _corrupt_bzip2_zip() -> bytes:
    """Three good images, the first one's bzip2 stream garbled: bz2 raises OSError on it."""
    raw = bytearray(build_zip([Member(m.name, m.data, method=zipfile.ZIP_BZIP2) for m in GOOD]))
    name_len, extra_len = struct.unpack_from("<HH", raw, 26)
    start = 30 + name_len + extra_len
    raw[start + 10:start + 40] = bytes(30)
    return bytes(raw)


BZIP2_CORRUPT = UploadCase(_corrupt_bzip2_zip())  # was 503 "could not store the upload"
OVERFLOWING = [  # float() of these raised OverflowError: 500, and the upload left on disk
    OptionsCase(to_json({"interpolation": 10**400})),
    OptionsCase(to_json({"prior": {"lat": 30, "lon": 114, "radius_m": 10**400}})),
    OptionsCase(to_json({"extent_factors": [1.0, -(10**400)]})),
]
LONE_SURROGATE_OPTION = OptionsCase(to_json({"extractor": "\udc80"}))  # GET /jobs/{id} 500'd


def _evaluation(entries: list[Entry], path: str = "{case}", layout: str = "university1652",
                **body: object) -> EvaluationCase:
    return EvaluationCase(tuple(entries), layout,
                          {"dataset_path": path, "layout": layout, **body})


def _scene(name: str | bytes, image: str | bytes = "image-01.jpeg") -> list[Entry]:
    return [Entry(("query_drone", name, image), data=IMG), Entry(("gallery_satellite",), "dir")]


def _truth(text: bytes) -> Entry:
    return Entry(("ground_truth.json",), data=text)


EVALUATION_REGRESSIONS = [
    # A 422 that echoes a NaN or a lone surrogate could not be rendered: 500.
    EvaluationCase((), "university1652", Raw('{"dataset_path": NaN, "layout": "sues200"}')),
    _evaluation([], path="\udc80"),
    _evaluation([], path="\ud800"),
    # A dataset path that is a symbolic link loop: RuntimeError, 500.
    _evaluation([Entry(("loop",), "symlink", target="loop")], path="{case}/loop"),
    # A scene folder named in raw bytes: plan_evaluation raised storing it (stuck planning).
    _evaluation(_scene(b"\xff\xfe0001")),
    # An image named in raw bytes: cv2.imread crashed the worker process (SIGSEGV).
    _evaluation(_scene("0001", b"\xff\xfe.jpg")),
    # A 254-byte file name: ingest's working copy went past 255 bytes, OSError.
    _evaluation(_scene("0001", "b" * 250 + ".jpg")),
    # Ground-truth records of the wrong shape: TypeError / ValueError in the dataset reader.
    _evaluation([*_scene("0001"), _truth(b'{"scenes": {"0001": 42}}')]),
    _evaluation([*_scene("0001"), _truth(b'{"0001": {"target_latlon": 5}}')]),
    _evaluation([*_scene("0001"), _truth(b'{"0001": {"target_latlon": [1, 2, 3]}}')]),
    _evaluation([*_scene("0001"), _truth(b'{"0001": {"lat": "north", "lon": 1}}')]),
    _evaluation([*_scene("0001"), _truth(b'{"0001": {"lat": NaN, "lon": 1}}')]),
    # Ids past the String(200) columns: PostgreSQL refused the insert (stuck planning).
    _evaluation(_scene("y" * 201)),
    _evaluation([*_scene("0001"), _truth(b'{"0001": {"tile_id": "' + b"t" * 300 + b'"}}')]),
]


# --- the properties ---------------------------------------------------------------------------


@settings(FUZZ, max_examples=70)
@example(case=BZIP2_CORRUPT)
@given(case=upload_cases())
@pytest.mark.filterwarnings("ignore:Duplicate name")
def test_uploads(harness: Harness, case: UploadCase) -> None:
    holds(harness, "uploads", case)


@settings(FUZZ, max_examples=30)
@given(case=form_cases())
def test_multipart_forms(harness: Harness, case: FormCase) -> None:
    holds(harness, "forms", case)


def examples(cases: list[object]) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """One ``@example(case=...)`` per case."""

    def wrap(test: Callable[..., None]) -> Callable[..., None]:
        for c in cases:
            test = example(case=c)(test)
        return test

    return wrap


@settings(FUZZ, max_examples=80)
@examples([*OVERFLOWING, LONE_SURROGATE_OPTION])
@given(case=options_cases())
def test_job_options(harness: Harness, case: OptionsCase) -> None:
    holds(harness, "options", case)


@settings(FUZZ, max_examples=60)
@examples(EVALUATION_REGRESSIONS)
@given(case=evaluation_cases())
def test_evaluation_folders(harness: Harness, case: EvaluationCase) -> None:
    holds(harness, "evaluations", case)


# --- what the regressions must give, beyond "no 5xx, no crash" -------------------------------


def test_regressions_are_refused_with_their_reason(harness: Harness) -> None:
    assert holds(harness, "uploads", BZIP2_CORRUPT).reason.startswith("422 corrupt zip member")
    for case in OVERFLOWING:
        assert "must be" in holds(harness, "options", case).reason
    assert "extractor must be" in holds(harness, "options", LONE_SURROGATE_OPTION).reason
    reasons = [holds(harness, "evaluations", c).reason for c in EVALUATION_REGRESSIONS]
    assert reasons[1:4] == ["422 dataset_path must be UTF-8 text"] * 2 + [
        "422 dataset_path cannot be resolved (a symbolic link loop?)"]
    assert "is not named in UTF-8" in reasons[4]
    assert reasons[5:7] == ["", ""]  # both scenes ingest: the odd names are read and kept
    assert all("ground_truth.json" in r for r in reasons[7:12]), reasons[7:12]
    assert "has 201 characters" in reasons[12] and "has 300 characters" in reasons[13]


def test_images_named_in_raw_bytes_are_read_and_written(tmp_path: Path) -> None:
    """OpenCV's imread/imwrite crash the process on such a path; ingest must read the file."""
    folder = tmp_path / "scene"
    folder.mkdir()
    raw = os.path.join(os.fsencode(folder), b"\xff\xfe.jpg")
    with open(raw, "wb") as f:
        f.write(IMG)
    name = os.fsdecode(raw)
    assert read_image(name).shape == (24, 24, 3)
    assert write_image(name + ".png", read_image(name)) and read_image(name + ".png") is not None
    result = ingest_images(folder, tmp_path / "work")
    assert len(result.images) == 2 and result.source_names[0] == Path(name).name
