"""Queue under load (#26): 1000 queued jobs and 8 workers; the API keeps answering.

Starts a PostgreSQL cluster and a Redis server of its own (bench/evaluate_chaos.py's), indexes
a tiny synthetic gallery, starts ``geoloc serve`` and ``--workers`` ``geoloc worker``
processes (``--idle``, as docker-compose.yml runs them beside the API), and over HTTP:

1. submits ``--jobs`` localization jobs of one tiny scene (mode ``single``: retrieval only, so
   the workers get through them);
2. polls job states open-loop at ``--rate`` req/s and walks every page of ``GET /jobs`` again
   and again for ``--duration`` s with the jobs queued and no worker yet (the API alone, for
   comparison on a shared machine); the same again after step 3, while the workers run them;
3. with the workers started, cancels the ``--cancel`` newest (still queued) jobs at once, all
   DELETEs in flight together, and checks that every one reads cancelled, then again once the
   queue is drained (and that none of them ever ran);
4. waits for the rest to finish.

Prints submit and status-poll p50/p99, p99 of each ``GET /jobs`` page, how long the cancel
took, the jobs by state at the end, the maximum RSS of the API and of each worker (sampled
every second) and the count of 5xx answers. Exits 1 on a 5xx, a job not cancelled, or jobs
not finished within ``--timeout``.

    python bench/queue_load.py [--jobs 1000] [--workers 8] [--cancel 500]
"""

from __future__ import annotations

import argparse
import asyncio
import importlib.util
import io
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import zipfile
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

# Run as a script, this file's folder comes first on sys.path, where bench/service.py shadows
# the ``service`` package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

JOB_OPTIONS = {"mode": "single", "views": 4, "top_k": 5}
PAGE = 50


def _bench_module(name: str) -> Any:
    """Another bench script, loaded as ``bench_<name>`` (bench/service.py's own name would
    shadow the package)."""
    key = f"bench_{name}"
    spec = importlib.util.spec_from_file_location(key, Path(__file__).with_name(f"{name}.py"))
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[key] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


class RssSampler(threading.Thread):
    """Max resident memory (MiB) of each watched process tree, sampled every second."""

    def __init__(self, pids: dict[str, int]) -> None:
        super().__init__(daemon=True)
        self.pids, self.stop = pids, threading.Event()
        self.last: dict[str, float] = {}
        self.peak: dict[str, float] = defaultdict(float)

    @staticmethod
    def tree_rss(pid: int) -> float:
        total, todo = 0.0, [pid]
        while todo:
            p = todo.pop()
            try:
                for line in Path(f"/proc/{p}/status").read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        total += int(line.split()[1]) / 1024
                for t in Path(f"/proc/{p}/task").iterdir():
                    todo += [int(k) for k in (t / "children").read_text().split()]
            except (FileNotFoundError, ProcessLookupError):
                continue
        return total

    def run(self) -> None:
        while not self.stop.wait(1.0):
            for name, pid in list(self.pids.items()):
                rss = self.tree_rss(pid)
                self.last[name] = rss
                self.peak[name] = max(self.peak[name], rss)


class Client:
    """HTTP on keep-alive connections, every answer's status counted. A request that meets a
    connection the server has just closed (uvicorn drops keep-alive connections idle for 5 s,
    a race every pooling client meets) is sent once more on a new one, as browsers do, and
    counted apart."""

    def __init__(self, base: str, token: str) -> None:
        import httpx

        self.http = httpx.AsyncClient(base_url=base, timeout=60.0,
                                      headers={"Authorization": f"Bearer {token}"},
                                      limits=httpx.Limits(max_connections=64))
        self.statuses: Counter[int] = Counter()
        self.resent = 0

    async def call(self, method: str, path: str, **kw: Any) -> tuple[int, Any, float]:
        import httpx

        t0 = time.perf_counter()
        try:
            r = await self.http.request(method, path, **kw)
        except (httpx.ReadError, httpx.RemoteProtocolError, httpx.WriteError):
            self.resent += 1
            r = await self.http.request(method, path, **kw)
        dt = time.perf_counter() - t0
        self.statuses[r.status_code] += 1
        body = r.json() if r.content and r.headers.get("content-type", "").startswith(
            "application/json") else None
        return r.status_code, body, dt


def _q(values: list[float]) -> str:
    if len(values) < 2:
        return "n/a"
    q = statistics.quantiles(values, n=100)
    return f"p50 {1000 * statistics.median(values):.1f} ms, p99 {1000 * q[98]:.1f} ms"


async def _submit(c: Client, zip_bytes: bytes, n: int) -> tuple[list[str], list[float]]:
    ids: list[str] = []
    lat: list[float] = []
    sem = asyncio.Semaphore(8)

    async def one() -> None:
        async with sem:
            status, body, dt = await c.call(
                "POST", "/jobs", files={"file": ("s.zip", zip_bytes, "application/zip")},
                data={"options": json.dumps(JOB_OPTIONS)})
            lat.append(dt)
            if status == 202:
                ids.append(body["id"])

    await asyncio.gather(*(one() for _ in range(n)))
    return ids, lat


async def _poll_states(c: Client, ids: list[str], rate: float, duration: float) -> list[float]:
    lat: list[float] = []
    rng = random.Random(0)

    async def one(job_id: str) -> None:
        status, _, dt = await c.call("GET", f"/jobs/{job_id}/state")
        if status == 200:
            lat.append(dt)

    tasks, start = [], time.perf_counter()
    for i in range(int(rate * duration)):  # open loop: requests leave on schedule
        delay = start + i / rate - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(rng.choice(ids))))
    await asyncio.gather(*tasks)
    return lat


async def _walk_pages(c: Client, duration: float) -> dict[int, list[float]]:
    """Every page of GET /jobs, first to last, again and again: latency per page."""
    per_page: dict[int, list[float]] = defaultdict(list)
    end = time.perf_counter() + duration
    while time.perf_counter() < end:
        offset, total = 0, 1
        while offset < total:
            status, body, dt = await c.call("GET", f"/jobs?limit={PAGE}&offset={offset}")
            if status != 200:
                break
            per_page[offset // PAGE].append(dt)
            total = body["total"]
            offset += PAGE
    return per_page


async def _states(c: Client, ids: list[str]) -> dict[str, dict[str, Any]]:
    sem = asyncio.Semaphore(16)

    async def one(job_id: str) -> tuple[str, Any]:
        async with sem:
            return job_id, (await c.call("GET", f"/jobs/{job_id}/state"))[1]

    return dict(await asyncio.gather(*(one(j) for j in ids)))


async def _cancel(c: Client, ids: list[str], n: int) -> dict[str, Any]:
    """The ``n`` newest jobs, cancelled at once (all DELETEs in flight together) while the
    workers run the oldest: the queue is first in, first out, so these are still queued (a
    finished job's DELETE would remove it instead; the answers and states show either)."""
    newest = ids[-n:]
    t0 = time.perf_counter()
    answers = await asyncio.gather(*(c.call("DELETE", f"/jobs/{j}") for j in newest))
    took = time.perf_counter() - t0
    after = await _states(c, newest)
    return {"ids": newest, "took": took, "codes": Counter(a[0] for a in answers),
            "cancelled": sum((s or {}).get("state") == "cancelled" for s in after.values())}


async def _drain(c: Client, ids: list[str], timeout_s: float) -> Counter[str]:
    deadline = time.perf_counter() + timeout_s
    while True:
        states = Counter((s or {}).get("state", "gone") for s in
                         (await _states(c, ids)).values())
        if states.keys() <= {"succeeded", "failed", "cancelled"} or \
                time.perf_counter() > deadline:
            return states
        await asyncio.sleep(5.0)


async def _window(c: Client, ids: list[str], args: argparse.Namespace) -> dict[str, Any]:
    """Status polls and page walks together for ``--duration`` seconds, and the API's CPU
    seconds per request over them (what the API itself spends, whatever the machine's other
    load does to the latency)."""
    load0, cpu0, n0 = _loadavg(), _cpu_s(args.api_pid), sum(c.statuses.values())
    polls, pages = await asyncio.gather(_poll_states(c, ids, args.rate, args.duration),
                                        _walk_pages(c, args.duration))
    per_request = (_cpu_s(args.api_pid) - cpu0) / max(sum(c.statuses.values()) - n0, 1)
    return {"polls": polls, "pages": pages, "load": f"{load0} -> {_loadavg()}",
            "cpu_ms": 1000 * per_request}


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return sum(int(f) for f in fields[11:13]) / os.sysconf("SC_CLK_TCK")


def _loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


async def _load(base: str, token: str, zip_bytes: bytes, args: argparse.Namespace,
                start_workers: Any) -> dict[str, Any]:
    """Submit, measure with the queue full and no worker, start the workers, measure again,
    cancel, drain."""
    c = Client(base, token)
    try:
        t0 = time.perf_counter()
        ids, submit_lat = await _submit(c, zip_bytes, args.jobs)
        submit_s = time.perf_counter() - t0
        quiet = await _window(c, ids, args)
        start_workers()
        await asyncio.sleep(args.settle)  # the workers start and take the oldest jobs
        cancel = await _cancel(c, ids, args.cancel)
        busy = await _window(c, ids[: len(ids) - args.cancel], args)
        end = await _drain(c, ids, args.timeout)
        late = await _states(c, cancel["ids"])
        still = sum((s or {}).get("state") == "cancelled" and not s.get("attempts")
                    for s in late.values())
        return {"ids": ids, "submit_lat": submit_lat, "submit_s": submit_s, "quiet": quiet,
                "busy": busy, "cancel": cancel, "end": end, "still_cancelled": still,
                "statuses": c.statuses, "resent": c.resent,
                "drain_s": time.perf_counter() - t0}
    finally:
        await c.http.aclose()


def _tiny_scene(tmp: Path) -> tuple[Path, bytes]:
    """A one-scene synthetic town: its gallery folder and the scene as an upload zip."""
    from worker.datasets import open_dataset
    from worker.synth import SynthConfig, make_dataset

    make_dataset(tmp / "ds", SynthConfig(scenes=1, views=4, size=96, distractors=5, seed=3))
    ds = open_dataset(tmp / "ds", "university1652")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in ds.scenes[0].images:
            zf.write(p, p.name)
    return ds.gallery_dir.parent, buf.getvalue()


def _serve(tmp: Path, env: dict[str, str], port: int) -> subprocess.Popen[bytes]:
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
                            env=env, stdout=open(tmp / "serve.log", "wb"),  # noqa: SIM115
                            stderr=subprocess.STDOUT, start_new_session=True)
    _bench_module("service")._wait_healthy(f"http://127.0.0.1:{port}", proc)
    return proc


def _workers(tmp: Path, env: dict[str, str], n: int) -> list[subprocess.Popen[bytes]]:
    return [subprocess.Popen(
        [sys.executable, "-m", "service.cli", "worker", "--workers-on-host", str(n), "--idle"],
        env=env, stdout=open(tmp / f"worker-{i}.log", "wb"),  # noqa: SIM115
        stderr=subprocess.STDOUT, start_new_session=True) for i in range(n)]


def _print_window(name: str, w: dict[str, Any], args: argparse.Namespace) -> None:
    pages = w["pages"]

    def p99(v: list[float]) -> float:
        return statistics.quantiles(v, n=100)[98] if len(v) > 1 else v[0]

    worst = max((p99(v), p) for p, v in pages.items())
    print(f"  {name} (load average {w['load']}; API CPU {w['cpu_ms']:.1f} ms/request):")
    print(f"    status polls GET /jobs/{{id}}/state ({len(w['polls'])} at {args.rate:.0f} "
          f"req/s): {_q(w['polls'])}, max {1000 * max(w['polls']):.1f} ms")
    print(f"    GET /jobs?limit={PAGE}: {len(pages)} pages walked "
          f"{min(len(v) for v in pages.values())}+ times; p99 per page (ms): " + ", ".join(
              f"{p}:{1000 * p99(v):.0f}" for p, v in sorted(pages.items()))
          + f"; worst page {worst[1]}: {1000 * worst[0]:.0f} ms")


def _report(r: dict[str, Any], rss: RssSampler, args: argparse.Namespace) -> bool:
    print(f"{args.jobs} jobs ({JOB_OPTIONS}), {args.workers} workers (--idle), "
          f"{os.cpu_count()} cores")
    print(f"  submitted {len(r['ids'])} in {r['submit_s']:.1f} s: POST /jobs {_q(r['submit_lat'])}")
    _print_window(f"{args.jobs} jobs queued, no worker yet", r["quiet"], args)
    _print_window(f"{args.workers} workers running them", r["busy"], args)
    cancel = r["cancel"]
    print(f"  cancelled {len(cancel['ids'])} queued jobs at once in {cancel['took']:.2f} s "
          f"(answers {dict(cancel['codes'])}); {cancel['cancelled']} read cancelled at once, "
          f"{r['still_cancelled']} still cancelled and never run at the end")
    print(f"  jobs at the end ({r['drain_s']:.0f} s after the first submit): {dict(r['end'])}")
    print("  max RSS over the run, MiB (last sample in brackets): " + ", ".join(
        f"{name} {rss.peak[name]:.0f} ({rss.last.get(name, 0):.0f})" for name in rss.pids))
    errors = sum(n for code, n in r["statuses"].items() if code >= 500)
    print(f"  answers by status: {dict(sorted(r['statuses'].items()))}; 5xx: {errors}; "
          f"requests sent again after the server closed an idle keep-alive connection: "
          f"{r['resent']}")
    n = len(cancel["ids"])
    return (errors == 0 and n == args.cancel and cancel["cancelled"] == n
            and r["still_cancelled"] == n
            and r["end"].keys() <= {"succeeded", "failed", "cancelled"})


def main() -> None:
    from service.commands._process import stop_group

    args = _parser().parse_args()
    chaos = _bench_module("evaluate_chaos")
    tmp = Path(tempfile.mkdtemp(prefix="geoloc-load-"))
    redis, pg = chaos.Redis(tmp / "redis"), chaos.Postgres(
        Path(tempfile.mkdtemp(prefix="geoloc-load-pg-")))
    procs: list[subprocess.Popen[bytes]] = []
    ok = False
    try:
        redis.start()
        pg.start()
        pg.sql('CREATE DATABASE "load"')
        gallery, zip_bytes = _tiny_scene(tmp)
        token = uuid.uuid4().hex
        env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
        env.update(GEOLOC_DATA_DIR=str(tmp / "data"), GEOLOC_DATABASE_URL=pg.url("load"),
                   GEOLOC_BROKER_URL=redis.url, GEOLOC_ADMIN_TOKEN=token)
        subprocess.run([sys.executable, "-m", "service.cli", "-q", "index-gallery",
                        str(gallery), "--layout", "university1652"], env=env, check=True,
                       stdout=subprocess.DEVNULL)
        procs = [_serve(tmp, env, args.port)]
        args.api_pid = procs[0].pid
        rss = RssSampler({"API": procs[0].pid})
        rss.start()

        def start_workers() -> None:
            procs.extend(_workers(tmp, env, args.workers))
            rss.pids.update({f"worker{i}": p.pid for i, p in enumerate(procs[1:])})

        res = asyncio.run(_load(f"http://127.0.0.1:{args.port}", token, zip_bytes, args,
                                start_workers))
        rss.stop.set()
        ok = _report(res, rss, args)
    finally:
        for p in procs:
            stop_group(p, grace_s=20)
        redis.stop()
        pg.stop()
        print(f"  logs in {tmp}" if not ok else "", end="")
    sys.exit(0 if ok else 1)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=1000)
    ap.add_argument("--workers", type=int, default=8)
    ap.add_argument("--cancel", type=int, default=500)
    ap.add_argument("--rate", type=float, default=50.0, help="status polls per second")
    ap.add_argument("--duration", type=float, default=30.0, help="seconds of polls and pages")
    ap.add_argument("--timeout", type=float, default=1800.0,
                    help="seconds to wait for the jobs left after the cancel")
    ap.add_argument("--settle", type=float, default=15.0,
                    help="seconds between starting the workers and the cancel")
    ap.add_argument("--port", type=int, default=8797)
    return ap


if __name__ == "__main__":
    main()
