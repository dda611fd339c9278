"""``geoloc evaluate DATASET_ROOT``: the paper's benchmark protocol on a local dataset."""

from __future__ import annotations

from pathlib import Path

import click

from service.config import Settings


@click.command("evaluate")
@click.argument("dataset_root", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--layout", type=click.Choice(["university1652", "sues200"]), required=True)
@click.option("--views", type=int, default=50, show_default=True, help="N_v per scene.")
@click.option(
    "--height",
    type=click.Choice(["150", "200", "250", "300"]),
    default=None,
    help="SUES-200 flight height (default 300).",
)
@click.option(
    "--mode",
    "modes",
    multiple=True,
    type=click.Choice(["single", "mean", "render", "full"]),
    default=("full",),
    show_default=True,
    help="Repeat to evaluate several modes.",
)
@click.option("--iterations", type=int, default=2, show_default=True)
@click.option("--fusion", type=click.Choice(["none", "self", "cross", "both"]), default="both")
@click.option("--preset", type=click.Choice(["paper", "cpu"]), default="paper", show_default=True)
@click.option("--top-k", type=int, default=None, help="K (preset's).")
@click.option("--min-inliers", type=int, default=None, help="N_m (preset's).")
@click.option("--splat-iterations", type=int, default=None)
@click.option(
    "--splat-max-gaussians", type=int, default=None,
    help="3DGS Gaussian budget (default: 0.4 per training pixel).",
)
@click.option("--limit", type=int, default=None, help="Only the first N scenes.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True)
@click.pass_obj
def command(
    settings: Settings,
    dataset_root: Path,
    layout: str,
    views: int,
    height: str | None,
    modes: tuple[str, ...],
    iterations: int,
    fusion: str,
    preset: str,
    top_k: int | None,
    min_inliers: int | None,
    splat_iterations: int | None,
    splat_max_gaussians: int | None,
    limit: int | None,
    out_dir: Path,
) -> None:
    """Localize every scene (resumable) and write metrics.json, metrics.md and plots to --out."""
    from tqdm import tqdm

    from worker.datasets import DatasetError, open_dataset
    from worker.evaluate import run_scenes, write_report
    from worker.gallery.store import Gallery
    from worker.pipeline import localize_scene

    try:
        ds = open_dataset(dataset_root, layout, int(height) if height else None)  # type: ignore[arg-type]
    except DatasetError as exc:
        raise click.ClickException(str(exc)) from exc
    scenes = list(ds.scenes[:limit] if limit else ds.scenes)
    if not scenes:
        raise click.ClickException(f"no scenes found under {dataset_root}")
    gallery = Gallery.open(settings)
    if not len(gallery):
        raise click.ClickException(
            f"no gallery indexed in {settings.gallery_dir}: run "
            f"`geoloc index-gallery {ds.gallery_dir.parent}` first"
        )
    missing = sorted({s.true_tile for s in scenes} - set(gallery.tile_ids()))
    if missing:
        click.echo(
            f"warning: {len(missing)} true tiles are not in the gallery, e.g. {missing[:3]}",
            err=True,
        )
    extractor = gallery.load_extractor(settings.resolved_device, settings.weights)

    def tile_geo(tile_id: str) -> tuple[float, float] | None:
        if tile_id not in gallery:
            return None
        m = gallery.metadata(tile_id)
        return None if m.get("lat") is None else (m["lat"], m["lon"])

    _refuse_other_options(out_dir, {
        "dataset_root": str(dataset_root.resolve()), "layout": layout, "height": height,
        "extractor_id": gallery.extractor_id, "options": _effective({
            "views": views, "iterations": iterations, "fusion": fusion, "preset": preset,
            "splat_iterations": splat_iterations, "splat_max_gaussians": splat_max_gaussians,
            "top_k": top_k, "min_inliers": min_inliers}),
    })
    records = {}
    for mode in modes:
        options = {
            "views": views,
            "iterations": iterations,
            "mode": mode,
            "fusion": fusion,
            "preset": preset,
            "splat_iterations": splat_iterations,
            "splat_max_gaussians": splat_max_gaussians,
            # Unset (None) options are dropped by PipelineConfig: the preset's values stay.
            "top_k": top_k,
            "min_inliers": min_inliers,
        }
        bar = tqdm(total=len(scenes), desc=mode, unit="scene")

        def localize(scene, options=options):  # type: ignore[no-untyped-def]
            # One work dir per scene: modes after the first reuse its reconstruction and splats.
            work = out_dir / "work" / scene.scene_id
            return localize_scene(
                scene.images[0].parent, work, options, gallery=gallery, extractor=extractor
            )

        def done(outcome, bar=bar):  # type: ignore[no-untyped-def]
            bar.update(1)
            r = outcome.record
            bar.set_postfix(rank=r.get("rank"), skipped=outcome.skipped)

        records[mode] = run_scenes(scenes, mode, out_dir, localize, tile_geo, done)
        bar.close()
    metrics = write_report(out_dir, records)
    click.echo((out_dir / "metrics.md").read_text())
    failed = sum(m["failed"] for m in metrics.values())
    if failed:
        click.echo(f"{failed} scene(s) failed; see {out_dir / 'scenes'}", err=True)


RUN_FILE = "run.json"


def _effective(options: dict) -> dict:
    """Every pipeline setting the records depend on (the preset's values filled in)."""
    from dataclasses import asdict

    from worker.pipeline import PipelineConfig

    try:
        cfg = asdict(PipelineConfig.from_options(options))
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    cfg.pop("mode")  # one folder holds several modes: each has its own records
    return cfg


def _refuse_other_options(out_dir: Path, run: dict) -> None:
    """Resuming into ``out_dir`` reuses its per-scene records: only with the same dataset,
    gallery extractor and options. The first run writes them to ``run.json``."""
    import json

    path = out_dir / RUN_FILE
    if path.is_file():
        try:
            before = json.loads(path.read_text())
        except ValueError as exc:
            raise click.ClickException(f"{path} is unreadable ({exc}): use another --out") from exc
        a, b = _flat(before), _flat(run)
        diff = [f"{k}: {a.get(k)!r} then, {b.get(k)!r} now" for k in sorted(set(a) | set(b))
                if a.get(k) != b.get(k)]
        if diff:
            raise click.ClickException(
                f"--out {out_dir} holds records written with other settings ({'; '.join(diff)}); "
                "resume with the same settings or choose another --out"
            )
        return
    out_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(run, indent=1) + "\n")


def _flat(run: dict) -> dict:
    return {**{k: v for k, v in run.items() if k != "options"}, **(run.get("options") or {})}
