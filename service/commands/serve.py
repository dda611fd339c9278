"""``geoloc serve``: migrate the database, then serve the API with uvicorn."""

from __future__ import annotations

import click

from service.config import Settings


@click.command("serve")
@click.option("--host", default="127.0.0.1", show_default=True)
@click.option("--port", default=8000, show_default=True, type=int)
@click.pass_obj
def command(settings: Settings, host: str, port: int) -> None:
    """Serve the HTTP API (runs `alembic upgrade head` first)."""
    import uvicorn

    from service.api.main import create_app
    from service.db import upgrade_database

    upgrade_database(settings.resolved_database_url)
    settings.jobs_dir.mkdir(parents=True, exist_ok=True)
    uvicorn.run(create_app(settings), host=host, port=port, log_level="info")
