"""``geoloc weights``: fetch DINOv2 release checkpoints into the data folder and list them."""

from __future__ import annotations

import click

from service.config import Settings


def _settings(settings: Settings | None) -> Settings:
    if settings is None:  # invoked outside the `geoloc` group
        from service.config import get_settings

        return get_settings()
    return settings


@click.group("weights")
def command() -> None:
    """DINOv2 checkpoints in GEOLOC_DATA_DIR/weights, verified (size, SHA-256) on every load."""


@command.command("fetch")
@click.argument("name")
@click.option("--url", default=None, help="Mirror URL (http(s):// or file://), not the release.")
@click.option(
    "--sha256",
    default=None,
    help="Expected SHA-256 (64 hex digits); a file that does not match is refused and removed.",
)
@click.option("--force", is_flag=True, help="Download again even if a verified copy is present.")
@click.option("--timeout", type=float, default=60.0, show_default=True, help="Network timeout (s).")
@click.pass_obj
def fetch_command(
    settings: Settings | None,
    name: str,
    url: str | None,
    sha256: str | None,
    force: bool,
    timeout: float,
) -> None:
    """Download the DINOv2 release checkpoint NAME (e.g. dinov2_vitb14, dinov2_vits14_reg).

    An interrupted download is resumed by running the same command again. The release publishes
    no checksums: the recorded SHA-256 is the one computed from the bytes received, unless
    --sha256 pins one.
    """
    from tqdm import tqdm

    from worker.features import ExtractorError
    from worker.features.weights_store import canonical_name, fetch, release_url

    settings = _settings(settings)
    bar: tqdm | None = None

    def progress(done: int, total: int | None) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=total, initial=done, unit="B", unit_scale=True, desc=name)
        bar.update(done - bar.n)

    try:
        canonical = canonical_name(name)
        src = url or release_url(canonical)
        click.echo(f"{canonical}: {src}", err=True)
        try:
            rec, fetched = fetch(
                canonical, settings.weights_dir, url, sha256, force, progress, timeout
            )
        finally:
            if bar is not None:
                bar.close()
    except ExtractorError as exc:
        raise click.ClickException(str(exc)) from exc
    how = "pinned with --sha256" if rec.pinned else "computed from the download"
    state = "fetched" if fetched else "already present, verified"
    click.echo(f"{rec.name}: {state}: {rec.path}")
    click.echo(f"  size {rec.size} bytes, sha256 {rec.sha256} ({how})")
    click.echo(f"  use it with GEOLOC_EXTRACTOR={rec.name} (or --extractor {rec.name})")


@command.command("list")
@click.pass_obj
def list_command(settings: Settings | None) -> None:
    """Show which checkpoints are present and verified (hashes every present file).

    Exits 1 when a present file fails verification (changed, or without its record).
    """
    from worker.features.weights_store import list_weights

    settings = _settings(settings)
    click.echo(f"# {settings.weights_dir}")
    bad = False
    for st in list_weights(settings.weights_dir):
        click.echo(f"{st.name:<20} {st.state:<10} {st.detail}")
        bad |= st.state in ("changed", "unrecorded")
    if bad:
        raise SystemExit(1)
