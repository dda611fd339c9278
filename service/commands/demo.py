"""``geoloc demo`` (``make demo``): the whole service on one synthetic scene, end to end.

Generates a small synthetic town (gallery + one drone scene), starts the API and a worker as
subprocesses on the embedded SQLite database and broker under ``<data_dir>/demo``, indexes the
gallery through the admin route, submits the scene's zip, follows the job, prints the result, and
stops what it started — also on Ctrl-C or failure. Exits non-zero when the job does not succeed.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
import uuid
import zipfile
from pathlib import Path
from typing import Any

import click

from service.commands._process import stop_group
from service.config import Settings


def _request(method: str, url: str, body: bytes | None = None,
             headers: dict[str, str] | None = None) -> tuple[int, dict[str, Any]]:
    req = urllib.request.Request(url, data=body, method=method, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            return resp.status, json.loads(resp.read() or b"{}")
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"{}")


def _multipart(zip_path: Path, options: dict[str, Any]) -> tuple[bytes, str]:
    boundary = uuid.uuid4().hex
    parts = [
        f'--{boundary}\r\nContent-Disposition: form-data; name="options"\r\n\r\n'
        f"{json.dumps(options)}\r\n".encode(),
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="scene.zip"\r\n'
        "Content-Type: application/zip\r\n\r\n".encode() + zip_path.read_bytes() + b"\r\n",
        f"--{boundary}--\r\n".encode(),
    ]
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


def _follow(base: str, job_id: str, timeout_s: float) -> dict[str, Any]:
    """Poll the job until it ends; one progress bar (with ETA) per stage on stderr."""
    from tqdm import tqdm

    deadline, state, bar = time.monotonic() + timeout_s, None, None
    try:
        while time.monotonic() < deadline:
            _, job = _request("GET", f"{base}/jobs/{job_id}")
            if job["state"] != state:
                if bar is not None:
                    bar.close()
                state = job["state"]
                bar = tqdm(total=100, desc=f"  {state}", unit="%", file=sys.stderr,
                           bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]"
                           "{postfix}")
            assert bar is not None
            bar.update(max(0.0, round(100 * job["progress"], 1) - bar.n))
            if job.get("iteration") is not None:
                bar.set_postfix_str(f"iteration {job['iteration']}")
            if state in ("succeeded", "failed", "cancelled"):
                return job
            time.sleep(0.5)
    finally:
        if bar is not None:
            bar.close()
    raise click.ClickException(f"job {job_id} did not finish within {timeout_s:.0f} s")


# The demo's scene. SfM on the synthetic orbit needs about 20 views at 256 px
# (bench/reconstruct.py): fewer fail and the job falls back to the single-image path. The job is
# submitted with the default configuration (worker/options.py) and nothing else but the views;
# tests/test_cli.py runs `geoloc demo` on a fresh data folder and asserts the true tile at rank 1.
DEMO_VIEWS = 24
DEMO_SIZE = 256


def demo_synth_config(views: int = DEMO_VIEWS) -> Any:
    from worker.synth import SynthConfig

    return SynthConfig(scenes=1, views=views, size=DEMO_SIZE)


@click.command("demo")
@click.option("--port", default=8765, show_default=True, help="Port of the demo API.")
@click.option("--views", default=DEMO_VIEWS, show_default=True, type=click.IntRange(3, 500),
              help="Drone views of the scene.")
@click.option("--timeout", "timeout_s", default=1800.0, show_default=True,
              help="Seconds to wait for the job.")
@click.pass_obj
def command(settings: Settings, port: int, views: int, timeout_s: float) -> None:
    """Run the main job end to end on a generated synthetic scene."""
    from worker.datasets import open_dataset
    from worker.synth import make_dataset

    root = (settings.data_dir / "demo").resolve()
    shutil.rmtree(root, ignore_errors=True)
    data_dir = root / "data"
    data_dir.mkdir(parents=True)
    click.echo(f"demo directory: {root}")
    click.echo("1/5 generating a synthetic town: gallery and one drone scene ...")
    make_dataset(root / "dataset", demo_synth_config(views))
    ds = open_dataset(root / "dataset", "university1652")
    scene = ds.scenes[0]
    zip_path = root / "scene.zip"
    with zipfile.ZipFile(zip_path, "w") as zf:
        for p in scene.images:
            zf.write(p, p.name)

    token = secrets.token_hex(16)
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env.update(GEOLOC_DATA_DIR=str(data_dir), GEOLOC_ADMIN_TOKEN=token,
               GEOLOC_DEVICE=settings.device, GEOLOC_EXTRACTOR=settings.extractor)
    procs: list[subprocess.Popen[bytes]] = []
    base = f"http://127.0.0.1:{port}"
    try:
        click.echo("2/5 starting the API and a worker (embedded SQLite database and broker) ...")
        for args, log in ((["serve", "--port", str(port)], "api.log"), (["worker"], "worker.log")):
            with open(root / log, "wb") as out:
                procs.append(subprocess.Popen([sys.executable, "-m", "service.cli", *args],
                                              env=env, stdout=out, stderr=subprocess.STDOUT,
                                              start_new_session=True))
        _wait_healthy(base, procs, root)
        auth = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        click.echo("3/5 indexing the gallery (admin route, runs on the worker) ...")
        status, body = _request("POST", f"{base}/admin/gallery/reindex", json.dumps(
            {"path": str(ds.gallery_dir.parent), "layout": "university1652"}).encode(), auth)
        if status != 202:
            raise click.ClickException(f"reindex refused ({status}): {body}")
        index_job = _follow(base, body["id"], timeout_s)
        if index_job["state"] != "succeeded":
            click.echo(f"  gallery indexing failed: {index_job['error']}", err=True)
        _, gallery = _request("GET", f"{base}/gallery")
        click.echo(f"  gallery: {gallery}")
        click.echo(f"4/5 submitting {len(scene.images)} drone views of scene {scene.scene_id} ...")
        payload, ctype = _multipart(zip_path, {"views": views})  # the default configuration
        status, body = _request("POST", f"{base}/jobs", payload, {"Content-Type": ctype})
        if status != 202:
            raise click.ClickException(f"job refused ({status}): {body}")
        job = _follow(base, body["id"], timeout_s)
        click.echo("5/5 result")
        rank = _report(job, scene)
        if job["state"] != "succeeded":
            raise click.ClickException(f"the job {job['state']}: {job['error']} "
                                       f"(logs in {root})")
        if rank != 1:
            raise click.ClickException(
                f"the true tile {scene.true_tile} is at rank {rank or 'none'}, not 1: the "
                f"default configuration missed it on the demo scene (logs in {root})")
    finally:
        for p in procs:
            stop_group(p)


def _wait_healthy(base: str, procs: list[subprocess.Popen[bytes]], root: Path) -> None:
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if any(p.poll() is not None for p in procs):
            raise click.ClickException(f"a demo process exited early; see logs in {root}")
        try:
            if _request("GET", f"{base}/healthz")[0] == 200:
                return
        except (urllib.error.URLError, ConnectionError):
            pass
        time.sleep(0.5)
    raise click.ClickException(f"the API did not become healthy; see {root / 'api.log'}")


def _report(job: dict[str, Any], scene: Any) -> int | None:
    """Print the result; the true tile's rank in the job's ranking (None: not in it)."""
    from worker.geo import distance_m

    click.echo(f"  job {job['id']}: {job['state']}  stage seconds: "
               + ", ".join(f"{k} {v:.1f}" for k, v in job["stage_timings"].items()))
    res = job.get("result")
    if not res:
        return None
    for it in res["iterations"]:
        click.echo(f"  iteration {it['iteration']}: render {it['render_url'] or '-'}")
    for note in res["notes"]:
        click.echo(f"  note: {note}")
    ids = [t["tile_id"] for t in res["ranking"]]
    rank = ids.index(scene.true_tile) + 1 if scene.true_tile in ids else None
    click.echo(f"  top tile {res['top_tile_id']}, score {res['top_score']:.3f}; the true tile "
               f"{scene.true_tile} is at rank {rank or f'> {len(ids)}'}")
    loc = res.get("location")
    if loc:
        unc = "" if loc["uncertainty_m"] is None else f" ± {loc['uncertainty_m']:.1f} m"
        click.echo(f"  location lat {loc['lat']:.6f} lon {loc['lon']:.6f}{unc}")
        if "lat" in scene.truth:
            err = distance_m(scene.truth["lat"], scene.truth["lon"], loc["lat"], loc["lon"])
            click.echo(f"  error of the fix: {err:.1f} m from the true target")
    else:
        click.echo("  no location: the top tile has no geo-reference")
    return rank

