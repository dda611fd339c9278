"""``geoloc synth``: write a synthetic University-1652-style test split."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("synth")
@click.argument("out_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--scenes", default=1, show_default=True, help="Drone scenes (targets).")
@click.option("--seed", default=0, show_default=True, help="Town seed (deterministic output).")
@click.option("--views", default=54, show_default=True, help="Drone views per scene.")
@click.option("--size", default=256, show_default=True, help="Drone image side, pixels.")
@click.option("--sat-size", default=None, type=int, help="Satellite tile side (default: --size).")
@click.option("--distractors", default=8, show_default=True, help="Extra gallery tiles.")
def command(
    out_dir: Path, scenes: int, seed: int, views: int, size: int, sat_size: int | None,
    distractors: int,
) -> None:
    """Generate a procedural town, drone orbits and a satellite gallery under OUT_DIR/test."""
    import logging

    from worker.synth import SynthConfig, make_dataset

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        cfg = SynthConfig(
            scenes=scenes, seed=seed, views=views, size=size, sat_size=sat_size,
            distractors=distractors,
        )
        data = make_dataset(out_dir, cfg)
    except ValueError as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(
        f"{len(data.scenes)} scenes x {views} views, {len(data.tiles)} tiles -> "
        f"{out_dir / 'test'}"
    )
