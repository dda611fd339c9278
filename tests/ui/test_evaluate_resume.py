"""`geoloc evaluate` resumes into an --out folder only with the settings that wrote it."""

from __future__ import annotations

import json
from pathlib import Path

import click
import pytest

from service.commands.evaluate import _effective, _refuse_other_options


def _run(**options: object) -> dict:
    base = {"views": 50, "iterations": 2, "fusion": "both", "preset": "paper"}
    return {"dataset_root": "/d", "layout": "sues200", "height": None, "extractor_id": "x",
            "options": _effective({**base, **options})}


def test_same_settings_resume_other_settings_are_refused(tmp_path: Path) -> None:
    out = tmp_path / "out"
    _refuse_other_options(out, _run())
    assert json.loads((out / "run.json").read_text())["options"]["min_inliers"] == 50
    _refuse_other_options(out, _run())  # same again: resumes
    _refuse_other_options(out, _run(top_k=None))  # unset is the preset's value: the same
    with pytest.raises(click.ClickException) as exc:
        _refuse_other_options(out, _run(views=20, preset="cpu"))
    msg = exc.value.message
    assert "views: 50 then, 20 now" in msg and "preset: 'paper' then, 'cpu' now" in msg
    assert "min_inliers: 50 then, 8 now" in msg  # the preset's effective values too
    other = {**_run(), "extractor_id": "y"}
    with pytest.raises(click.ClickException, match="extractor_id: 'x' then, 'y' now"):
        _refuse_other_options(out, other)


def test_unreadable_run_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "run.json").write_text("{")
    with pytest.raises(click.ClickException, match="unreadable"):
        _refuse_other_options(tmp_path, _run())
