"""``geoloc index-gallery``: add a folder of satellite tiles to the retrieval gallery."""

from __future__ import annotations

from pathlib import Path

import click

from service.config import Settings


@click.command("index-gallery")
@click.argument("path", type=click.Path(path_type=Path))
@click.option(
    "--layout",
    type=click.Choice(["university1652", "sues200", "folder"]),
    default=None,
    help="Dataset layout; detected from the folder when omitted.",
)
@click.option(
    "--csv",
    "csv_path",
    type=click.Path(path_type=Path),
    default=None,
    help="tile_id,lat,lon,extent_m[,rotation] geo-reference (default: found next to the tiles).",
)
@click.option("--extractor", default=None, help="Feature extractor (default: GEOLOC_EXTRACTOR).")
@click.option(
    "--weights",
    type=click.Path(path_type=Path),
    default=None,
    help="Local DINOv2 checkpoint file or directory (default: GEOLOC_WEIGHTS).",
)
@click.pass_obj
def command(
    settings: Settings,
    path: Path,
    layout: str | None,
    csv_path: Path | None,
    extractor: str | None,
    weights: Path | None,
) -> None:
    """Extract features of the tiles under PATH and add the new ones to the gallery.

    Already-indexed tiles are skipped, so re-running after an interruption or with more tiles
    is safe. Bad CSV rows and unreadable images are reported and skipped.
    """
    from tqdm import tqdm

    from service.db import upgrade_database
    from service.jobs.gallery import index_gallery
    from worker.gallery.ingest import scan_gallery

    if settings is None:  # invoked outside the `geoloc` group
        from service.config import get_settings

        settings = get_settings()
    # Input, gallery and extractor errors end the command as one line (service.cli).
    total = len(scan_gallery(path, layout, csv_path).tiles)  # type: ignore[arg-type]
    upgrade_database(settings.resolved_database_url)
    with tqdm(total=total, unit="tile", desc="index-gallery") as bar:
        summary = index_gallery(
            path,
            layout,  # type: ignore[arg-type]
            csv_path,
            extractor,
            settings,
            weights=weights,
            progress=bar.update,
        )
        bar.update(total - bar.n)  # skipped tiles count as done
    for line in summary.lines():
        click.echo(line)
