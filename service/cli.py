"""The ``geoloc`` command. Sub-commands are thin: they read settings and call pipeline stages."""

from __future__ import annotations

import importlib
import pkgutil
import sys

import click
from pydantic import ValidationError

from service.config import Settings, get_settings


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.pass_context
def cli(ctx: click.Context) -> None:
    """Training-free UAV-to-satellite geo-localization by iterative rendering."""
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
