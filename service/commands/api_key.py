"""``geoloc api-key``: create, list and revoke the API keys of /jobs clients.

A key is printed once, at creation; the database keeps only its SHA-256. Keys are required by
the API when GEOLOC_REQUIRE_API_KEYS is on (the default in production).
"""

from __future__ import annotations

import click

from service.config import Settings


@click.group("api-key")
def command() -> None:
    """Create, list and revoke API keys (Authorization: Bearer <key> on /jobs)."""


def _url(settings: Settings) -> str:
    from service.db import upgrade_database

    url = settings.resolved_database_url
    upgrade_database(url)
    return url


@command.command("create")
@click.argument("name")
@click.pass_obj
def create(settings: Settings, name: str) -> None:
    """Create a key for client NAME and print it (the only time it is shown)."""
    from service.crud.clients import create_client
    from service.db import session_scope

    name = name.strip()
    if not name or len(name) > 100:
        raise click.BadParameter("NAME must be 1 to 100 characters", param_hint="NAME")
    try:
        with session_scope(_url(settings)) as s:
            client, key = create_client(session=s, name=name)
            client_id = client.id
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(key)
    click.echo(f"# client {name!r} (id {client_id}): store this key now, it is not kept; "
               "send it as 'Authorization: Bearer <key>'", err=True)


@command.command("list")
@click.pass_obj
def list_keys(settings: Settings) -> None:
    """List clients: id, name, key prefix, created, revoked."""
    from service.crud.clients import list_clients
    from service.db import session_scope

    with session_scope(_url(settings)) as s:
        rows = [(c.id, c.name, c.key_prefix, c.created_at, c.revoked_at)
                for c in list_clients(session=s)]
    if not rows:
        click.echo("no API clients", err=True)
    for cid, name, prefix, created, revoked in rows:
        state = f"revoked {revoked:%Y-%m-%d %H:%M}" if revoked else "active"
        click.echo(f"{cid}\t{name}\t{prefix}…\t{created:%Y-%m-%d %H:%M}\t{state}")


@command.command("revoke")
@click.argument("name")
@click.pass_obj
def revoke(settings: Settings, name: str) -> None:
    """Revoke the key of client NAME: its requests get 401 from now on (its jobs stay)."""
    from service.crud.clients import revoke_client
    from service.db import session_scope

    with session_scope(_url(settings)) as s:
        found = revoke_client(session=s, name=name)
    if not found:
        raise click.ClickException(f"no active API client named {name!r}")
    click.echo(f"revoked {name!r}")
