"""``geoloc localize SCENE_DIR_OR_ZIP``: localize one scene against the indexed gallery.

Every job option is a flag (``service.commands._common.job_options``, from the one table in
``worker.options``); the flags below it are this command's own.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

import click

from service.commands._common import given_options, job_options, ready_gallery
from service.config import Settings


class ProgressReport:
    """The pipeline's ``progress(stage, fraction, detail)`` on stderr: one line when a stage
    starts, one tqdm bar with an ETA over the splat training steps; nothing when ``quiet``."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self.stage: str | None = None
        self.bar: Any = None
        self.iteration: int | None = None

    def __call__(self, stage: str, fraction: float, detail: dict) -> None:
        if self.quiet:
            return
        if stage != self.stage:
            self.close()
            self.stage, self.iteration = stage, None
            if stage != "training":
                click.echo(f"{stage} ...", err=True)
        if stage == "training":
            self._training(fraction, detail)
        elif "iteration" in detail and detail["iteration"] != self.iteration:
            self.iteration = detail["iteration"]
            click.echo(f"  iteration {self.iteration}", err=True)

    def _training(self, fraction: float, detail: dict) -> None:
        from tqdm import tqdm

        if self.bar is None:
            total = detail.get("iterations")
            self.bar = tqdm(total=total, desc="training splats", unit="step", file=sys.stderr,
                            dynamic_ncols=True)
        if "iteration" in detail:
            self.bar.update(max(0, detail["iteration"] - self.bar.n))
            self.bar.set_postfix(loss=f"{detail['loss']:.4f}", gaussians=detail["gaussians"],
                                 refresh=False)
        if fraction >= 1.0 and self.bar.total:
            self.bar.update(self.bar.total - self.bar.n)  # closed when the next stage starts

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


@click.command("localize")
@click.argument("scene", type=click.Path(exists=True, path_type=Path))
@job_options("localize")
@click.option(
    "--work-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=None,
    help="Run folder for the artefacts (default: ./geoloc-runs/<scene>/).",
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@click.option(
    "--geojson", "geojson_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
    help="Also write the fix and ranked tiles as an RFC 7946 GeoJSON file.",
)
@click.pass_context
def command(
    ctx: click.Context,
    scene: Path,
    work_dir: Path | None,
    as_json: bool,
    geojson_path: Path | None,
    **_: Any,  # the job options, read with given_options
) -> None:
    """Localize the drone images of SCENE (a folder or a zip) in GEOLOC_DATA_DIR's gallery."""
    from worker.pipeline import PipelineConfig, localize_scene

    settings: Settings = ctx.obj
    options = given_options(ctx, "localize")
    gallery = ready_gallery(settings)
    quiet = bool(ctx.find_root().meta.get("geoloc.quiet"))
    # A run folder that outlives the command: every path printed below exists afterwards.
    work_dir = (work_dir or Path("geoloc-runs") / _run_name(scene)).resolve()
    progress = ProgressReport(quiet)
    try:  # a project error ends the command as one line (service.cli)
        extractor = gallery.load_extractor(settings.resolved_device, settings.weights)
        result = localize_scene(
            scene, work_dir, PipelineConfig.from_options(options), progress, gallery=gallery,
            extractor=extractor, device=settings.resolved_device,
        )
    finally:
        progress.close()
    result = _annotate(result, gallery, options, work_dir, geojson_path)
    (work_dir / "result.json").write_text(json.dumps(result.to_json(), indent=1) + "\n")
    out = result.to_json()
    out["work_dir"] = str(work_dir)
    if as_json:
        json.dump(out, sys.stdout)
        sys.stdout.write("\n")
    else:
        print_result(result, work_dir)


def print_result(result: Any, work_dir: Path) -> None:
    click.echo(f"mode {result.mode}; top tiles:")
    for t in result.ranking[:5]:
        click.echo(f"  {t.tile_id}  {t.score:.4f}")
    if result.location is not None:
        loc = result.location
        unc = "" if loc.uncertainty_m is None else f" ± {loc.uncertainty_m:.1f} m"
        click.echo(f"location: {loc.lat:.6f}, {loc.lon:.6f}{unc}")
    for note in result.notes:
        click.echo(f"note: {note}")
    click.echo(f"run folder: {work_dir} (result.json, renders/, matches/, recon/)")


def _run_name(scene: Path) -> str:
    name = scene.resolve().stem if scene.is_file() else scene.resolve().name
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name).lstrip(".") or "scene"


def _annotate(result, gallery, options, work_dir: Path, geojson_path: Path | None):  # type: ignore[no-untyped-def]
    """Ranked tiles with their coordinates and what produced the result (the match pictures
    are the pipeline's own); the GeoJSON file written when asked for."""
    from dataclasses import asdict

    from worker.geojson import feature_collection
    from worker.pipeline import GalleryTiles, PipelineConfig
    from worker.result import with_provenance, with_tile_geo

    cfg = PipelineConfig.from_options(options)
    result = with_tile_geo(result, GalleryTiles(gallery).georef)
    result = with_provenance(result, asdict(cfg), gallery.extractor_id)
    if geojson_path is not None:
        try:
            geojson_path.write_text(json.dumps(feature_collection(result), indent=1) + "\n")
        except OSError as exc:
            raise click.ClickException(f"cannot write {geojson_path}: {exc}") from exc
        click.echo(f"geojson: {geojson_path}", err=True)
    return result
