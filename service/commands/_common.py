"""What several commands share: the job-option flags derived from ``worker.options`` and the
first-run checks (a database that is migrated, a gallery that is indexed).

Not a command itself (no ``command`` attribute): ``service.cli`` skips it when registering.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import click
from click.core import ParameterSource

from service.config import Settings
from worker.options import PAPER, Option, OptionError, on

F = TypeVar("F", bound=Callable[..., Any])


class NotReady(click.ClickException):
    """The data folder is not set up for this command (exit code 2, like a usage error)."""

    exit_code = 2


class OptionType(click.ParamType):
    """A flag's value parsed from text and checked by the option's own ``Option.check``, so the
    CLI refuses exactly what ``PipelineConfig`` and the API refuse, with the same sentence."""

    def __init__(self, option: Option) -> None:
        self.option = option
        self.name = option.kind

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        o = self.option
        if o.kind == "prior":
            return "LAT,LON,RADIUS_M"
        if o.kind == "floats":
            return "FLOAT[,FLOAT...]"
        base = {"int": "INTEGER", "float": "FLOAT", "str": "TEXT"}[o.kind]
        return "|".join([base, *(str(v) for v in o.special if isinstance(v, str))])

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if not isinstance(value, str):
            return value  # a default, already a value
        o, text = self.option, value.strip()
        parsed: Any = text
        try:
            if o.kind == "prior":
                parts = [p.strip() for p in text.split(",")]
                if len(parts) != 3:
                    self.fail(f"{o.name} must be LAT,LON,RADIUS_M (three numbers), got {text!r}",
                              param, ctx)
                parsed = dict(zip(("lat", "lon", "radius_m"), map(float, parts), strict=True))
            elif o.kind == "floats":
                parsed = [float(p) for p in text.split(",")]
            elif o.kind in ("int", "float") and text not in o.special:
                parsed = int(text) if o.kind == "int" else float(text)
        except ValueError:
            self.fail(f"{o.name} must be {o.bounds_text()}, got {text!r}", param, ctx)
        try:
            o.check(parsed)
        except OptionError as exc:
            self.fail(str(exc), param, ctx)
        return parsed  # "auto" stays "auto": None would read as "not given"


class OptionChoice(click.Choice):
    """click's choice (its metavar and completion) refusing with the option's own sentence,
    the one ``PipelineConfig`` and the API give."""

    def __init__(self, option: Option) -> None:
        super().__init__(option.choices)
        self.option = option

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        try:
            return super().convert(value, param, ctx)
        except click.BadParameter:
            try:
                self.option.check(value)
            except OptionError as exc:
                self.fail(str(exc), param, ctx)
            raise


def _help(o: Option) -> str:
    text = o.help
    if o.kind in ("int", "float", "floats"):
        text += f" Accepts {o.bounds_text()}."
    if o.name in PAPER and PAPER[o.name] != o.default:
        text += f" Paper preset: {PAPER[o.name]}."
    return text


def click_option(o: Option, multiple: bool = False) -> Callable[[F], F]:
    """The flag of one option; its default is the table's."""
    if o.kind == "bool":
        return click.option(f"{o.flag}/--no-{o.flag[2:]}", o.name, default=o.default,
                            show_default=True, help=_help(o))
    ptype: click.ParamType = OptionChoice(o) if o.kind == "choice" else OptionType(o)
    default: Any = (o.default,) if multiple else o.default
    show: bool | str = True if o.default is not None else (o.none_means or False)
    extra = " Repeat it for several." if multiple else ""
    return click.option(o.flag, o.name, type=ptype, default=default, multiple=multiple,
                        show_default=show, help=_help(o) + extra)


def job_options(surface: str, multiple: Iterable[str] = ()) -> Callable[[F], F]:
    """Decorate a command with a flag for every option ``surface`` exposes, in table order;
    the names in ``multiple`` may be repeated (their value is a tuple)."""
    many = set(multiple)

    def decorate(f: F) -> F:
        for o in reversed(on(surface)):  # type: ignore[arg-type]
            f = click_option(o, o.name in many)(f)
        return f

    return decorate


def given_options(ctx: click.Context, surface: str) -> dict[str, Any]:
    """The job options the user set on the command line (or in the environment): the rest
    stays unset, so the preset's values and then the table's defaults apply."""
    out = {}
    for o in on(surface):  # type: ignore[arg-type]
        if ctx.get_parameter_source(o.name) not in (ParameterSource.DEFAULT, None):
            out[o.name] = ctx.params[o.name]
    return out


def ready_gallery(settings: Settings, index_hint: str = "PATH") -> Any:
    """The data folder's gallery, its database migrated first; ``NotReady`` (exit code 2) with
    what to do when nothing is indexed yet or the database cannot be reached."""
    from sqlalchemy.exc import SQLAlchemyError

    from service.db import upgrade_database
    from service.jobs.gallery import open_gallery
    from worker.gallery.files import GalleryError

    try:
        upgrade_database(settings.resolved_database_url)
        gallery = open_gallery(settings)
    except SQLAlchemyError as exc:
        raise NotReady(f"cannot open the database {settings.resolved_database_url}: "
                       f"{type(exc).__name__}: {exc.args[0] if exc.args else exc}") from exc
    except (GalleryError, OSError) as exc:
        raise NotReady(f"cannot open the gallery in {settings.gallery_dir}: {exc}") from exc
    if not len(gallery):
        raise NotReady(no_gallery_message(settings.data_dir, index_hint))
    return gallery


def no_gallery_message(data_dir: Path, index_hint: str = "PATH") -> str:
    return (f"no gallery in `$GEOLOC_DATA_DIR` ({Path(data_dir).resolve()}): index one with "
            f"`geoloc index-gallery {index_hint}`")
