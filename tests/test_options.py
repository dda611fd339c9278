"""Each option is defined once (worker/options.py): the CLI flags, the API's JobOptions and
PipelineConfig expose exactly the table's options, with its defaults and bounds, and refuse the
same values with the same sentence."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, get_type_hints

import click
import pytest
from click.testing import CliRunner
from pydantic import ValidationError

from service.api.schemas import JobOptions
from service.cli import cli
from service.commands import evaluate, localize
from service.commands._common import OptionType, given_options
from worker import options
from worker.options import BY_NAME, OPTIONS, PAPER, PRESETS, OptionError, on, resolve
from worker.pipeline import PipelineConfig

# Each command's own parameters, which are not job options. A flag added to a command and to
# no other surface fails test_cli_flags_are_the_table below unless it is declared here.
OWN_PARAMS = {
    "localize": {"scene", "work_dir", "as_json", "geojson_path"},
    "evaluate": {"dataset_root", "layout", "height", "limit", "out_dir"},
}
COMMANDS = {"localize": localize.command, "evaluate": evaluate.command}


def _params(command: click.Command) -> dict[str, click.Parameter]:
    return {p.name: p for p in command.params if p.name is not None}


def _field_defaults(cls: type) -> dict[str, Any]:
    return {f.name: f.default_factory() if f.default_factory is not dataclasses.MISSING
            else f.default for f in dataclasses.fields(cls)}


def test_pipeline_config_is_the_table() -> None:
    """PipelineConfig's fields are written out (for readers and type checkers): each must be a
    row of OPTIONS, with its default and type, and every row a field (order aside)."""
    fields = _field_defaults(PipelineConfig)
    assert set(fields) == {o.name for o in OPTIONS}
    assert fields == options.DEFAULTS
    hints = get_type_hints(PipelineConfig)
    assert {name: hints[name] for name in fields} == {o.name: o.python_type for o in OPTIONS}
    assert dataclasses.asdict(PipelineConfig.from_options({})) == options.DEFAULTS


@pytest.mark.parametrize("surface", ["localize", "evaluate"])
def test_cli_flags_are_the_table(surface: str) -> None:
    params = _params(COMMANDS[surface])
    exposed = {o.name for o in on(surface)}  # type: ignore[arg-type]
    assert set(params) - OWN_PARAMS[surface] == exposed, "a flag not in worker/options.py"
    assert exposed <= {o.name for o in OPTIONS}
    for o in on(surface):  # type: ignore[arg-type]
        p = params[o.name]
        assert isinstance(p, click.Option) and o.flag in p.opts
        if o.kind == "bool":
            assert p.is_flag and p.default == o.default and p.secondary_opts
            continue
        if surface == "evaluate" and o.name == "mode":
            assert p.multiple and p.default == (o.default,)
        else:
            assert p.default == o.default, o.name
        if o.kind == "choice":
            assert isinstance(p.type, click.Choice) and tuple(p.type.choices) == o.choices
        else:
            assert isinstance(p.type, OptionType) and p.type.option is o


def test_every_api_option_is_a_cli_flag() -> None:
    assert {o.name for o in on("api")} <= {o.name for o in on("localize")}
    assert {o.name for o in on("api")} <= {o.name for o in on("evaluate")}


def test_job_options_schema_is_the_table() -> None:
    schema = JobOptions.model_json_schema()
    props = schema["properties"]
    assert list(props) == [o.name for o in on("api")]
    for o in on("api"):
        prop = props[o.name]
        assert JobOptions.model_fields[o.name].default is None  # not given: preset, default
        if o.kind == "floats":
            assert prop["default"] == list(o.default), o.name
            assert (prop["items"]["minimum"], prop["items"]["maximum"]) == (o.min, o.max)
            assert (prop["minItems"], prop["maxItems"]) == (1, o.max_items)
            continue
        assert prop["default"] == o.default, o.name
        assert prop.get("minimum") == o.min and prop.get("maximum") == o.max, o.name
        if o.kind == "choice":
            enums = [a["enum"] for a in prop["anyOf"] if "enum" in a]
            assert enums == [list(o.choices)], o.name
    assert schema.get("additionalProperties") is False


def test_presets_name_only_table_options_and_valid_values() -> None:
    for name, values in PRESETS.items():
        assert set(values) <= set(BY_NAME), name
        resolve({"preset": name})  # every value passes its option's check
    assert PRESETS["cpu"] == {}, "the cpu preset is the defaults themselves"
    paper = PipelineConfig.from_options({"preset": "paper"})
    assert (paper.interpolation, paper.lambda_s, paper.top_k, paper.min_inliers,
            paper.iterations, paper.render_size, paper.rerank) == (
        0.8, 0.5, 10, 50, 2, 384, "none")
    assert paper.splat_iterations is None and paper.splat_max_gaussians is None  # trainer's
    assert set(PAPER) < set(BY_NAME)


def test_measured_configuration_is_the_default() -> None:
    cfg = PipelineConfig.from_options({})
    assert cfg.preset == "cpu"
    assert (cfg.top_k, cfg.min_inliers, cfg.rerank, cfg.splat_iterations,
            cfg.splat_max_gaussians) == (100, 8, "inliers", 400, 0)  # 0: no Gaussian budget
    assert (cfg.initial, cfg.extent_factors, cfg.margin, cfg.centre_window,
            cfg.drone_candidates, cfg.fallback, cfg.match_clahe, cfg.ground_mosaic,
            cfg.match_mutual, cfg.match_ratio, cfg.match_tile_blur, cfg.match_frame_check,
            cfg.match_guided_k) == (
        "mean", (0.7, 1.0, 1.5, 2.0, 3.0, 4.0), 1.3, 0, True, "rrf", True, True, True, 0.95,
        1.5, True, 10)


def test_explicit_options_win_and_none_is_not_given() -> None:
    cfg = PipelineConfig.from_options({"preset": "paper", "top_k": 30, "min_inliers": None})
    assert (cfg.top_k, cfg.min_inliers) == (30, 50)
    assert PipelineConfig.from_options({"splat_iterations": "auto"}).splat_iterations is None
    with pytest.raises(OptionError, match="unknown option"):
        PipelineConfig.from_options({"top-k": 3})
    with pytest.raises(OptionError, match="preset must be one of cpu, paper"):
        PipelineConfig.from_options({"preset": "fast"})


# --- the same values refused on every surface -------------------------------------------------


def _bad_and_good(o: options.Option) -> tuple[list[Any], list[Any]]:
    """Values the option must refuse and values it must accept."""
    if o.kind == "choice":
        return ["nope", ""], list(o.choices)
    if o.kind == "str":
        return ["", "x" * ((o.max_length or 0) + 1)], ["offline"]
    if o.kind == "bool":
        return [1, "yes"], [True, False]
    if o.kind == "floats":
        assert o.min is not None and o.max is not None and o.max_items
        return ([[], [o.min - 1e-6], [o.max + 1e-6], [1.0] * (o.max_items + 1), [math.nan],
                 [math.inf]], [[o.min], [o.max], [1.0] * o.max_items])
    if o.kind == "prior":
        return ([{"lat": 91.0, "lon": 0.0, "radius_m": 1.0},
                 {"lat": 0.0, "lon": 181.0, "radius_m": 1.0},
                 {"lat": 0.0, "lon": 0.0, "radius_m": 0.0},
                 {"lat": 0.0, "lon": 0.0, "radius_m": -5.0},
                 {"lat": 0.0, "lon": 0.0, "radius_m": math.inf},
                 {"lat": math.nan, "lon": 0.0, "radius_m": 5.0}],
                [{"lat": 30.5, "lon": 114.3, "radius_m": 500.0},
                 {"lat": -90.0, "lon": 180.0, "radius_m": 0.5}])
    assert o.min is not None and o.max is not None, f"{o.name}: numeric options are bounded"
    step = 1 if o.kind == "int" else 1e-6
    bad: list[Any] = [o.min - step, o.max + step]
    if o.kind == "int":
        bad += [2.5, True]
    else:
        bad += [math.nan, math.inf, -math.inf]
    bad = [v for v in bad if v not in o.special]
    return bad, [o.min, o.max, *o.special]


def _cli_args_for(o: options.Option, value: Any) -> list[str] | None:
    """The flag spelling ``value``, or None where a command line cannot spell it."""
    if o.kind == "bool":
        if not isinstance(value, bool):
            return None  # a switch: --x / --no-x
        return [o.flag if value else "--no-" + o.flag[2:]]
    if o.kind == "prior":
        return [o.flag, ",".join(repr(value[k]) for k in ("lat", "lon", "radius_m"))]
    if o.kind == "floats":
        if not value:
            return None  # no empty flag value
        return [o.flag, ",".join(repr(v) for v in value)]
    if isinstance(value, bool) or (o.kind == "int" and isinstance(value, float)):
        return None  # not something a command line can spell differently from an int
    return [o.flag, str(value)]


def _as_stored(o: options.Option, value: Any) -> Any:
    if value == "auto" and "auto" in o.special:  # a number's "auto" is stored as None
        return None
    return tuple(value) if o.kind == "floats" else value


API_OPTIONS = [o for o in on("api")]


@pytest.mark.parametrize("o", API_OPTIONS, ids=lambda o: o.name)
def test_bounds_agree_on_every_surface(o: options.Option, tmp_path: Path) -> None:
    bad, good = _bad_and_good(o)
    for value in bad:
        with pytest.raises(OptionError, match=o.name):
            PipelineConfig.from_options({o.name: value})
        with pytest.raises(ValidationError, match=o.name):
            JobOptions.model_validate({o.name: value})
        flag = _cli_args_for(o, value)
        if flag is None:
            continue
        for surface in ("localize", "evaluate"):
            args = _cli_args(surface, tmp_path) + flag
            with pytest.raises(click.BadParameter) as info:
                COMMANDS[surface].make_context(surface, args)
            assert info.value.exit_code == 2 and o.name in info.value.format_message()
    for value in good:
        cfg = PipelineConfig.from_options({o.name: value})
        assert getattr(cfg, o.name) == _as_stored(o, value)
        assert JobOptions.model_validate({o.name: value}).model_dump()[o.name] == value
        flag = _cli_args_for(o, value)
        assert flag is not None, f"{o.name}: an accepted value the command line cannot spell"
        for surface in ("localize", "evaluate"):
            args = _cli_args(surface, tmp_path) + flag
            ctx = COMMANDS[surface].make_context(surface, args)
            given = given_options(ctx, surface)
            expected = (value,) if (surface, o.name) == ("evaluate", "mode") else value
            assert given[o.name] == expected
            if surface == "localize":
                assert getattr(PipelineConfig.from_options(given), o.name) == getattr(cfg, o.name)


def _cli_args(surface: str, tmp_path: Path) -> list[str]:
    if surface == "localize":
        return [str(tmp_path)]
    return [str(tmp_path), "--layout", "university1652", "--out", str(tmp_path / "out")]


def test_flags_left_out_are_not_given(tmp_path: Path) -> None:
    ctx = localize.command.make_context("localize", [str(tmp_path), "--preset", "paper"])
    assert given_options(ctx, "localize") == {"preset": "paper"}  # so the preset's K = 10 holds
    ctx = localize.command.make_context("localize", [str(tmp_path), "--top-k", "100"])
    assert given_options(ctx, "localize") == {"top_k": 100}  # explicit, even when the default


def test_cli_refuses_with_exit_code_2_and_the_reason(tmp_path: Path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("GEOLOC_DATA_DIR", str(tmp_path / "data"))
    for args, reason in (
        (["--min-inliers", "0"], "min_inliers must be 4..10000, got 0"),
        (["--splat-iterations", "0"], "splat_iterations must be 1..30000"),
        (["--splat-max-gaussians", "10"], "or 0 (no budget)"),
        (["--prior", "30,114,inf"], "prior.radius_m must be a finite number"),
        (["--prior", "30,114"], "prior must be LAT,LON,RADIUS_M"),
        (["--interpolation", "nan"], "interpolation must be 0..1"),
    ):
        result = CliRunner().invoke(cli, ["localize", str(tmp_path), *args])
        assert result.exit_code == 2, result.output
        assert reason in result.output
        assert not isinstance(result.exception, Exception) or isinstance(
            result.exception, SystemExit)


def test_version_prints_the_package_version() -> None:
    from importlib.metadata import version

    result = CliRunner().invoke(cli, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"geoloc {version('geoloc')}"


def test_stage_defaults_are_the_option_table() -> None:
    # One source of defaults: a stage config built without arguments behaves as a job with no
    # options, so a new call site cannot silently get the paper's values.
    from dataclasses import fields

    from worker.localize.matching_verification import MatchingConfig
    from worker.localize.refinement import RefinementConfig

    job = PipelineConfig.from_options({}).refinement()
    stage = RefinementConfig()
    for f in fields(RefinementConfig):
        assert getattr(stage, f.name) == getattr(job, f.name), f.name
    for f in fields(MatchingConfig):
        assert getattr(stage.matching, f.name) == getattr(job.matching, f.name), f.name
    # and every matching option of the table reaches the stage under its own name
    names = {f.name for f in fields(MatchingConfig)}
    for o in OPTIONS:
        if o.name.startswith("match_"):
            assert o.name.removeprefix("match_") in names, o.name
