"""Status-poll latency of the API: GET /jobs/{id} at a fixed rate while a worker runs the job.

Starts `geoloc serve` and `geoloc worker` as subprocesses (in a temp dir: embedded SQLite and
broker, or the database / broker you pass), indexes a small synthetic gallery, submits one real
localization job (the demo's scene) and, once a worker runs it, polls its status open-loop at
RATE req/s for DURATION s. Prints p50/p99/max, whether the job ran during the whole window, the
CPU seconds of the load generator, the API and the worker over the window, the machine load,
and the target (p99 <= 20 ms at 200 req/s) met or not.

The load generator is one asyncio thread on keep-alive connections (a pool that grows when
every connection is busy), so its own CPU stays small; it is printed, so that a saturated
client is not mistaken for a slow server.

    python bench/service.py [--rate 200] [--duration 20] [--path /jobs/{id}]
    python bench/service.py --database-url postgresql+psycopg://postgres@127.0.0.1:5432/test
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
import zipfile
from pathlib import Path
from typing import Any

# Run as a script, this file's folder comes first on sys.path and its name shadows the
# ``service`` package it measures.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

TARGET_P99_MS = 20.0
TARGET_RATE = 200.0
RUNNING = ("reconstructing", "training", "retrieving")


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process and its reaped children (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")


def _tree_cpu_s(pid: int) -> float:
    """CPU seconds of a process and all its live descendants (the worker forks its pool)."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            total += _cpu_s(p)
            for t in Path(f"/proc/{p}/task").iterdir():
                kids = (t / "children").read_text().split()
                todo += [int(k) for k in kids]
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


async def _get(pool: asyncio.Queue[Any], port: int, path: str) -> tuple[int, bytes]:
    """One GET on an idle keep-alive connection (a new one when none is idle)."""
    try:
        reader, writer = pool.get_nowait()
    except asyncio.QueueEmpty:
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
    try:
        writer.write(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n".encode())
        head = await reader.readuntil(b"\r\n\r\n")
        status = int(head.split(b" ", 2)[1])
        length = 0
        for line in head.split(b"\r\n"):
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":", 1)[1])
        body = await reader.readexactly(length)
    except BaseException:
        writer.close()
        raise
    pool.put_nowait((reader, writer))
    return status, body


async def _poll(port: int, path: str, rate: float, duration: float) -> dict[str, Any]:
    pool: asyncio.Queue[Any] = asyncio.Queue()
    lat: list[float] = []
    errors = [0]

    async def one() -> None:
        t0 = time.perf_counter()
        try:
            status, _ = await asyncio.wait_for(_get(pool, port, path), 10)
            ok = status == 200
        except (TimeoutError, OSError, asyncio.IncompleteReadError):
            ok = False
        if ok:
            lat.append(time.perf_counter() - t0)
        else:
            errors[0] += 1

    n = int(rate * duration)
    tasks = []
    cpu0, start = time.process_time(), time.perf_counter()
    for i in range(n):  # open loop: requests leave on schedule, not after the last one
        delay = start + i / rate - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one()))
    await asyncio.gather(*tasks)
    wall = time.perf_counter() - start
    while not pool.empty():
        pool.get_nowait()[1].close()
    return {"lat": lat, "errors": errors[0], "wall": wall,
            "client_cpu": time.process_time() - cpu0}


def _prepare_database(url: str | None) -> tuple[str | None, Any]:
    """A fresh PostgreSQL database beside the one named (dropped afterwards), or None (SQLite)."""
    if url is None or not url.startswith("postgresql"):
        return url, None
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"geoloc_bench_{uuid.uuid4().hex[:8]}"
    admin = create_engine(make_url(url), isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return make_url(url).set(database=name).render_as_string(hide_password=False), drop


def main() -> None:
    from service.commands._process import stop_group
    from service.commands.demo import _multipart, _request, demo_synth_config
    from worker.datasets import open_dataset
    from worker.synth import make_dataset

    args = _parser().parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="geoloc-bench-"))
    token = uuid.uuid4().hex
    db_url, drop_db = _prepare_database(args.database_url)
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env.update(GEOLOC_DATA_DIR=str(tmp / "data"), GEOLOC_ADMIN_TOKEN=token)
    if db_url:
        env["GEOLOC_DATABASE_URL"] = db_url
    if args.broker_url:
        env["GEOLOC_BROKER_URL"] = args.broker_url
    make_dataset(tmp / "dataset", demo_synth_config())
    ds = open_dataset(tmp / "dataset", "university1652")
    zip_path = tmp / "scene.zip"
    with zipfile.ZipFile(zip_path, "w") as zf:
        for p in ds.scenes[0].images:
            zf.write(p, p.name)
    base = f"http://127.0.0.1:{args.port}"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        # One after the other: both run the migrations on start, and two racing on a fresh
        # database collide ("table already exists").
        nice = ["--nice", str(args.worker_nice)] if args.worker_nice else []
        nice += ["--idle"] if args.worker_idle else []
        for cmd in (["serve", "--port", str(args.port)], ["worker", *nice]):
            log = open(tmp / f"{cmd[0]}.log", "wb")  # noqa: SIM115 - lives as long as the process
            procs.append(subprocess.Popen([sys.executable, "-m", "service.cli", *cmd], env=env,
                                          stdout=log, stderr=subprocess.STDOUT,
                                          start_new_session=True))
            if cmd[0] == "serve":
                _wait_healthy(base, procs[0])
        auth = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        status, body = _request("POST", f"{base}/admin/gallery/reindex", json.dumps(
            {"path": str(ds.gallery_dir.parent), "layout": "university1652"}).encode(), auth)
        assert status == 202, body
        _wait(base, body["id"], lambda j: j["state"] in ("succeeded", "failed"), 600)
        payload, ctype = _multipart(zip_path, {"views": 24})
        status, body = _request("POST", f"{base}/jobs", payload, {"Content-Type": ctype})
        assert status == 202, body
        job_id = body["id"]
        _wait(base, job_id, lambda j: j["state"] != "queued", 120)
        path = args.path.format(id=job_id)
        api_pid, worker_pid = procs[0].pid, procs[1].pid
        before = (_cpu_s(api_pid), _tree_cpu_s(worker_pid), _load())
        state0 = _request("GET", f"{base}/jobs/{job_id}")[1]["state"]
        res = asyncio.run(_poll(args.port, path, args.rate, args.duration))
        state1 = _request("GET", f"{base}/jobs/{job_id}")[1]["state"]
        _print_report(args, res, state0, state1, _cpu_s(api_pid) - before[0],
                      _tree_cpu_s(worker_pid) - before[1], before[2])
    finally:
        for p in procs:
            stop_group(p)
        if drop_db is not None:
            drop_db()


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, default=TARGET_RATE)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--port", type=int, default=8799)
    ap.add_argument("--path", default="/jobs/{id}",
                    help="what is polled; {id} is the job (the viewer polls /jobs/{id}/state)")
    ap.add_argument("--database-url", default=None, help="default: embedded SQLite")
    ap.add_argument("--broker-url", default=None, help="default: embedded SQLite broker")
    ap.add_argument("--worker-nice", type=int, default=10,
                    help="`geoloc worker --nice`: API and worker share this machine")
    ap.add_argument("--worker-idle", action=argparse.BooleanOptionalAction, default=True,
                    help="`geoloc worker --idle` (SCHED_IDLE) as well as the nice level: what "
                         "docker-compose.yml runs, the API and database share the machine")
    return ap


def _print_report(args: argparse.Namespace, res: dict, state0: str, state1: str,
                  api_cpu: float, worker_cpu: float, load_before: object) -> None:
    """Latency quantiles, the job's state at both ends, CPU per process, the target met."""
    lat, wall = res["lat"], res["wall"]
    q = statistics.quantiles(lat, n=100)
    p99 = 1000 * q[98]
    print(f"status poll GET {args.path}: {len(lat)} ok, {res['errors']} errors in "
          f"{wall:.1f} s ({len(lat) / wall:.0f} req/s, offered {args.rate:.0f})")
    print(f"  p50 {1000 * statistics.median(lat):.1f} ms   p99 {p99:.1f} ms   "
          f"max {1000 * max(lat):.1f} ms")
    print(f"  database: {args.database_url or 'embedded SQLite'}; broker: "
          f"{args.broker_url or 'embedded SQLite'}; worker nice {args.worker_nice}"
          f"{', SCHED_IDLE' if args.worker_idle else ''}")
    ran = state0 in RUNNING and state1 in RUNNING
    print(f"  job {state0} -> {state1} over the window"
          f"{'' if ran else ' (NOT running the whole window: the load was lighter)'}")
    print(f"  CPU s over the window ({wall:.1f} s wall, 2 cores = {2 * wall:.0f} CPU s): "
          f"load generator {res['client_cpu']:.1f}, API {api_cpu:.1f} "
          f"({1000 * api_cpu / max(len(lat), 1):.2f} ms/request), worker {worker_cpu:.1f}")
    print(f"  load average before {load_before}, after {_load()}")
    met = p99 <= TARGET_P99_MS and len(lat) / wall >= 0.95 * TARGET_RATE and ran \
        and res["errors"] == 0
    print(f"  target p99 <= {TARGET_P99_MS:.0f} ms at {TARGET_RATE:.0f} req/s with the job "
          f"running: {'met' if met else 'NOT met'}")


def _wait_healthy(base: str, proc: subprocess.Popen[bytes]) -> None:
    from service.commands.demo import _request

    for _ in range(360):
        if proc.poll() is not None:
            raise SystemExit("the API exited on start (see serve.log in the bench's temp dir)")
        try:
            if _request("GET", f"{base}/healthz")[0] == 200:
                return
        except OSError:
            pass
        time.sleep(0.25)
    raise SystemExit("the API did not become healthy")


def _wait(base: str, job_id: str, done: Any, timeout_s: float) -> dict[str, Any]:
    from service.commands.demo import _request

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        job = _request("GET", f"{base}/jobs/{job_id}")[1]
        if done(job):
            return job
        time.sleep(0.2)
    raise SystemExit(f"job {job_id} did not get there within {timeout_s:.0f} s")


if __name__ == "__main__":
    main()
