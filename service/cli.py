"""The ``geoloc`` command. Sub-commands are thin: they read settings and call pipeline stages."""

from __future__ import annotations

import importlib
import logging
import os
import pkgutil
import sys
from importlib.metadata import PackageNotFoundError, version

import click
from pydantic import ValidationError

from service.config import Settings, get_settings


def package_version() -> str:
    try:
        return version("geoloc")
    except PackageNotFoundError:  # run from a checkout that was never installed
        return "unknown (not installed)"


def configure_logging(verbose: int, quiet: bool) -> None:
    """Log records to stderr: warnings by default, -v info, -vv debug, --quiet errors only."""
    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[
        min(verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr, force=True)


class _Group(click.Group):
    """Any project error ends the command with its one-line message and the exit code of
    :data:`worker.errors.CODES`, never a traceback."""

    def invoke(self, ctx: click.Context) -> object:
        from worker.errors import GeolocError, exit_code

        try:
            return super().invoke(ctx)
        except GeolocError as exc:
            error = click.ClickException(str(exc))
            error.exit_code = exit_code(exc)
            raise error from exc


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_version(), "--version", prog_name="geoloc",
                      message="%(prog)s %(version)s")
@click.option("-v", "--verbose", count=True,
              help="More log output on stderr (-v info, -vv debug).")
@click.option("-q", "--quiet", is_flag=True,
              help="Only errors on stderr: no progress bars, no warnings.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: bool) -> None:
    """Training-free UAV-to-satellite geo-localization by iterative rendering."""
    if verbose and quiet:
        raise click.UsageError("--verbose and --quiet exclude each other")
    configure_logging(verbose, quiet)
    ctx.meta["geoloc.quiet"] = quiet
    if quiet:
        os.environ["TQDM_DISABLE"] = "1"  # every command's progress bars
    try:
        ctx.obj = get_settings()
    except ValidationError as exc:
        raise click.ClickException(f"invalid GEOLOC_ settings:\n{exc}") from exc


@cli.command("config")
@click.pass_obj
def show_config(settings: Settings) -> None:
    """Print the effective settings (secrets masked)."""
    for name, value in settings.model_dump().items():
        if name == "admin_token" and value:
            value = "***"
        click.echo(f"GEOLOC_{name.upper()}={value if value is not None else ''}")
    click.echo(f"# database: {settings.resolved_database_url}")
    click.echo(f"# broker:   {settings.resolved_broker_url}")


def _register_commands() -> None:
    import service.commands

    for info in sorted(pkgutil.iter_modules(service.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"service.commands.{info.name}")
        command = getattr(module, "command", None)
        if isinstance(command, click.Command):
            cli.add_command(command)


_register_commands()


def main() -> None:
    sys.exit(cli.main(standalone_mode=True))


if __name__ == "__main__":
    main()
