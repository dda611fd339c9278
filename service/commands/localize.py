"""``geoloc localize SCENE_DIR_OR_ZIP``: localize one scene against the indexed gallery."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import click

from service.config import Settings


def _progress(stage: str, fraction: float, detail: dict) -> None:
    extra = f" iteration {detail['iteration']}" if "iteration" in detail else ""
    click.echo(f"  {stage:<15}{extra:<13} {100 * fraction:5.1f}%", err=True)


@click.command("localize")
@click.argument("scene", type=click.Path(exists=True, path_type=Path))
@click.option("--views", type=int, default=50, show_default=True, help="N_v, sampled evenly.")
@click.option("--iterations", type=int, default=2, show_default=True, help="T.")
@click.option(
    "--mode",
    type=click.Choice(["single", "mean", "render", "full"]),
    default="full",
    show_default=True,
)
@click.option(
    "--fusion",
    type=click.Choice(["none", "self", "cross", "both"]),
    default="both",
    show_default=True,
)
@click.option(
    "--preset",
    type=click.Choice(["paper", "cpu"]),
    default="paper",
    show_default=True,
    help="paper: the paper's K/N_m; cpu: measured for CPU-trained splats.",
)
@click.option("--top-k", type=int, default=None, help="K candidates verified (preset's).")
@click.option("--min-inliers", type=int, default=None, help="N_m (preset's).")
@click.option("--splat-iterations", type=int, default=None, help="3DGS steps (default: measured).")
@click.option(
    "--splat-max-gaussians", type=int, default=None,
    help="3DGS Gaussian budget (default: 0.4 per training pixel).",
)
@click.option(
    "--work-dir",
    type=click.Path(path_type=Path),
    default=None,
    help="Run folder for the artefacts (default: ./geoloc-runs/<scene>/).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option(
    "--geojson", "geojson_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
    help="Also write the fix and ranked tiles as an RFC 7946 GeoJSON file.",
)
@click.pass_obj
def command(
    settings: Settings,
    scene: Path,
    views: int,
    iterations: int,
    mode: str,
    fusion: str,
    preset: str,
    top_k: int | None,
    min_inliers: int | None,
    splat_iterations: int | None,
    splat_max_gaussians: int | None,
    work_dir: Path | None,
    as_json: bool,
    geojson_path: Path | None,
) -> None:
    """Localize the drone images of SCENE (a folder or a zip) in GEOLOC_DATA_DIR's gallery."""
    from worker.gallery.store import Gallery
    from worker.pipeline import PipelineError, localize_scene

    gallery = Gallery.open(settings)
    if not len(gallery):
        raise click.ClickException(
            f"no gallery indexed in {settings.gallery_dir}: run `geoloc index-gallery` first"
        )
    options = {
        "preset": preset,
        "views": views,
        "iterations": iterations,
        "mode": mode,
        "fusion": fusion,
        "splat_iterations": splat_iterations,
        "splat_max_gaussians": splat_max_gaussians,
        # Unset (None) options are dropped by PipelineConfig: the preset's values stay.
        "top_k": top_k,
        "min_inliers": min_inliers,
    }
    # A run folder that outlives the command: every path printed below exists afterwards.
    work_dir = (work_dir or Path("geoloc-runs") / _run_name(scene)).resolve()
    try:
        extractor = gallery.load_extractor(settings.resolved_device, settings.weights)
        result = localize_scene(
            scene, work_dir, options, _progress, gallery=gallery, extractor=extractor
        )
    except (PipelineError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    result = _annotate(result, gallery, options, work_dir, geojson_path)
    (work_dir / "result.json").write_text(json.dumps(result.to_json(), indent=1) + "\n")
    out = result.to_json()
    out["work_dir"] = str(work_dir)
    if as_json:
        json.dump(out, sys.stdout)
        sys.stdout.write("\n")
    else:
        click.echo(f"mode {result.mode}; top tiles:")
        for t in result.ranking[:5]:
            click.echo(f"  {t.tile_id}  {t.score:.4f}")
        if result.location is not None:
            loc = result.location
            click.echo(f"location: {loc.lat:.6f}, {loc.lon:.6f} ± {loc.uncertainty_m:.1f} m")
        for note in result.notes:
            click.echo(f"note: {note}")
        click.echo(f"run folder: {work_dir} (result.json, renders/, matches/, recon/)")


def _run_name(scene: Path) -> str:
    name = scene.resolve().stem if scene.is_file() else scene.resolve().name
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name).lstrip(".") or "scene"


def _annotate(result, gallery, options, work_dir: Path, geojson_path: Path | None):  # type: ignore[no-untyped-def]
    """Ranked tiles with their coordinates, what produced the result, match pictures in the run
    folder; the GeoJSON file written when asked for."""
    from dataclasses import asdict

    from worker.geojson import feature_collection
    from worker.localize.match_picture import add_match_pictures
    from worker.localize.matching_verification import MatchingConfig
    from worker.pipeline import GalleryTiles, PipelineConfig
    from worker.result import with_provenance, with_tile_geo

    cfg = PipelineConfig.from_options(options)
    result = with_tile_geo(result, GalleryTiles(gallery).georef)
    result = with_provenance(result, asdict(cfg), gallery.extractor_id)
    wanted = {t.tile_id for it in result.iterations for t in it.ranking[:3]}
    result = add_match_pictures(
        result, work_dir, {t: gallery.image_path(t) for t in wanted if t in gallery},
        MatchingConfig(min_inliers=cfg.min_inliers),
    )
    if geojson_path is not None:
        try:
            geojson_path.write_text(json.dumps(feature_collection(result), indent=1) + "\n")
        except OSError as exc:
            raise click.ClickException(f"cannot write {geojson_path}: {exc}") from exc
        click.echo(f"geojson: {geojson_path}", err=True)
    return result
