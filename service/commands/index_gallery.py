"""``geoloc index-gallery``: add a folder of satellite tiles, or GeoTIFF maps cut into tiles, to
the retrieval gallery."""

from __future__ import annotations

from pathlib import Path

import click

from service.config import Settings

GEOTIFF_SUFFIXES = (".tif", ".tiff")


@click.command("index-gallery")
@click.argument("paths", nargs=-1, required=True, type=click.Path(path_type=Path))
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
@click.option("--tile-extent-m", type=click.FloatRange(min=1.0), default=200.0, show_default=True,
              help="GeoTIFF input: side of the tiles cut from the map, in metres.")
@click.option("--tile-stride-m", type=click.FloatRange(min=1.0), default=None,
              help="GeoTIFF input: distance between tile centres (default: half the side).")
@click.option("--tile-px", type=click.IntRange(64, 4096), default=512, show_default=True,
              help="GeoTIFF input: tile image size in pixels.")
@click.pass_obj
def command(
    settings: Settings,
    paths: tuple[Path, ...],
    layout: str | None,
    csv_path: Path | None,
    extractor: str | None,
    weights: Path | None,
    tile_extent_m: float,
    tile_stride_m: float | None,
    tile_px: int,
) -> None:
    """Extract features of the tiles under PATH and add the new ones to the gallery.

    PATH is a folder of tiles, or one or more GeoTIFF maps (any CRS): these are reprojected to
    WGS 84 and cut into overlapping north-up tiles on a regular grid (kept under the data
    folder's gallery/map_tiles/), each with its centre and extent.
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
    path = _tile_folder(paths, settings, tile_extent_m, tile_stride_m, tile_px)
    if path != paths[0]:
        layout, csv_path = "folder", None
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


def _tile_folder(paths: tuple[Path, ...], settings: Settings, extent_m: float,
                 stride_m: float | None, tile_px: int) -> Path:
    """The folder to index: the one given, or the tiles cut from the GeoTIFFs given."""
    from tqdm import tqdm

    from worker.gallery.map_tiles import cut_geotiffs

    maps = [p for p in paths if p.suffix.lower() in GEOTIFF_SUFFIXES]
    if not maps:
        if len(paths) > 1:
            raise click.UsageError("give one tile folder, or one or more GeoTIFF files")
        return paths[0]
    if len(maps) != len(paths):
        raise click.UsageError("give either one tile folder or GeoTIFF files, not both")
    for m in maps:
        if not m.is_file():
            raise click.UsageError(f"{m}: no such GeoTIFF file")
    out = settings.gallery_dir / "map_tiles"
    with tqdm(unit="tile", desc="cut maps") as bar:
        cut_geotiffs(maps, out, extent_m, stride_m or extent_m / 2, tile_px, bar.update)
    return out
