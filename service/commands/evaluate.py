"""``geoloc evaluate DATASET_ROOT``: the paper's benchmark protocol on a local dataset."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from service.commands._common import given_options, job_options, ready_gallery
from service.config import Settings


@click.command("evaluate")
@click.argument("dataset_root", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--layout", type=click.Choice(["university1652", "sues200"]), required=True)
@click.option(
    "--height",
    type=click.Choice(["150", "200", "250", "300"]),
    default=None,
    help="SUES-200 flight height (default 300).",
)
@job_options("evaluate", multiple=("mode",))
@click.option("--limit", type=click.IntRange(min=1), default=None, help="Only the first N scenes.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True)
@click.pass_context
def command(
    ctx: click.Context,
    dataset_root: Path,
    layout: str,
    height: str | None,
    mode: tuple[str, ...],
    limit: int | None,
    out_dir: Path,
    **_: Any,
) -> None:
    """Localize every scene (resumable) and write metrics.json, metrics.md and plots to --out."""
    from tqdm import tqdm

    from worker.datasets import DatasetError, open_dataset
    from worker.evaluate import run_scenes, write_report
    from worker.pipeline import PipelineConfig, localize_scene

    settings: Settings = ctx.obj
    given = given_options(ctx, "evaluate")
    given.pop("mode", None)
    try:
        ds = open_dataset(dataset_root, layout, int(height) if height else None)  # type: ignore[arg-type]
    except DatasetError as exc:
        ready_gallery(settings)  # a fresh data folder: say that first
        raise click.ClickException(str(exc)) from exc
    gallery = ready_gallery(settings, str(ds.gallery_dir.parent))
    scenes = list(ds.scenes[:limit] if limit else ds.scenes)
    if not scenes:
        raise click.ClickException(f"no scenes found under {dataset_root}")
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
        "extractor_id": gallery.extractor_id, "options": _effective(given),
    })
    records = {}
    for m in dict.fromkeys(mode):  # each mode once, in the order given
        # Options left unset stay unset: the preset's values, then the defaults, apply.
        options = {**given, "mode": m}
        try:
            cfg = PipelineConfig.from_options(options)
        except ValueError as exc:  # before any scene runs, not once per scene
            raise click.BadParameter(str(exc)) from exc
        bar = tqdm(total=len(scenes), desc=m, unit="scene")

        def localize(scene, cfg=cfg):  # type: ignore[no-untyped-def]
            # One work dir per scene: modes after the first reuse its reconstruction and splats.
            work = out_dir / "work" / scene.scene_id
            return localize_scene(
                scene.images[0].parent, work, cfg, gallery=gallery, extractor=extractor,
                device=settings.resolved_device,
            )

        def done(outcome, bar=bar):  # type: ignore[no-untyped-def]
            bar.update(1)
            r = outcome.record
            bar.set_postfix(rank=r.get("rank"), skipped=outcome.skipped)

        records[m] = run_scenes(scenes, m, out_dir, localize, tile_geo, done)
        bar.close()
    metrics = write_report(out_dir, records)
    click.echo((out_dir / "metrics.md").read_text())
    failed = sum(m["failed"] for m in metrics.values())
    if failed:
        click.echo(f"{failed} scene(s) failed; see {out_dir / 'scenes'}", err=True)


RUN_FILE = "run.json"


def _effective(options: dict) -> dict:
    """Every pipeline setting the records depend on (the preset's values filled in)."""
    import json
    from dataclasses import asdict

    from worker.pipeline import PipelineConfig

    try:
        cfg = asdict(PipelineConfig.from_options(options))
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from exc
    cfg.pop("mode")  # one folder holds several modes: each has its own records
    return json.loads(json.dumps(cfg))  # as run.json reads back (tuples are lists there)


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
