"""Batch evaluation under faults (#26): an evaluation of generated tiny scenes through the real
queue while workers are SIGKILLed, Redis and PostgreSQL are restarted and one scene's work
folder is unwritable; the results must equal an undisturbed run's.

Starts a PostgreSQL cluster and a Redis server of its own on free loopback ports (restarting
the machine's shared ones would break whatever else uses them), generates ``--scenes``
synthetic scenes (worker.synth, University-1652 layout) and indexes their gallery once. Then:

1. an undisturbed run: ``--workers`` ``geoloc worker`` processes (``--concurrency 1``) plan
   and evaluate every scene (the evaluation row as POST /evaluations makes it, the plan task
   sent to Celery over Redis);
2. the same run under faults: a random worker SIGKILLed (process group) and restarted every
   ``--kill-every`` seconds, Redis restarted once (it keeps nothing on disk, as this machine's
   and CI's: every queued message is lost) once a quarter of the scenes are done, PostgreSQL
   restarted once (``pg_ctl restart -m fast``: every connection dropped) at half, and one
   scene's work folder made read-only before it runs (workers run without the capabilities
   that let root write there anyway).

Checks, printed: every scene has exactly one row and a result (the read-only one: failed with
its reason after exactly one retry); per-scene ranks, AP and errors and the aggregate
metrics equal the undisturbed run's (over the scenes both ran); no evaluation, scene or job
left planning, pending or running; and the time lost (disturbed minus undisturbed wall time).
Exits 1 when a check fails.

    python bench/evaluate_chaos.py [--scenes 60] [--workers 4] [--kill-every 60 180]
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Run as a script, this file's folder comes first on sys.path, where bench/service.py shadows
# the ``service`` package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

# A scene takes a few seconds: the real pipeline (SfM, splats, retrieval, verification), small.
SCENE_OPTIONS: dict[str, Any] = {"views": 12, "iterations": 1, "splat_iterations": 30,
                                 "render_size": 128, "work_size": 160, "top_k": 10}
# Root writes into a read-only folder anyway; without these capabilities it cannot.
DROP_CAPS = ["setpriv", "--inh-caps=-dac_override,-fowner",
             "--bounding-set=-dac_override,-fowner", "--"]
PG_BIN = Path("/usr/lib/postgresql")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _as_postgres(cmd: list[str]) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *cmd] if os.geteuid() == 0 else cmd


class Redis:
    """A redis-server of the bench's own, without persistence."""

    def __init__(self, folder: Path) -> None:
        self.folder, self.port = folder, _free_port()
        folder.mkdir(parents=True)
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        self.proc = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--appendonly", "no", "--dir", str(self.folder)],
            stdout=open(self.folder / "redis.log", "ab"), stderr=subprocess.STDOUT)  # noqa: SIM115
        import redis

        for _ in range(100):
            try:
                redis.Redis.from_url(self.url).ping()
                return
            except redis.ConnectionError:
                time.sleep(0.1)
        raise SystemExit("the bench's redis-server did not start")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=30)

    def restart(self) -> None:
        self.stop()
        self.start()


class Postgres:
    """A PostgreSQL cluster of the bench's own (trust auth on loopback)."""

    def __init__(self, folder: Path) -> None:
        self.folder, self.port = folder, _free_port()
        folder.mkdir(parents=True, exist_ok=True)
        if os.geteuid() == 0:
            shutil.chown(folder, "postgres", "postgres")
        self.bin = max(PG_BIN.glob("*/bin"))
        self.data = folder / "data"

    def url(self, db: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{db}"

    def _ctl(self, *args: str) -> None:
        subprocess.run(_as_postgres([str(self.bin / "pg_ctl"), "-D", str(self.data), "-w",
                                     *args]), check=True, stdout=subprocess.DEVNULL)

    def start(self) -> None:
        subprocess.run(_as_postgres([str(self.bin / "initdb"), "-D", str(self.data), "-U",
                                     "postgres", "--auth=trust", "--no-sync"]),
                       check=True, stdout=subprocess.DEVNULL)
        self._ctl("-l", str(self.folder / "pg.log"), "-o",
                  f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1", "start")

    def restart(self) -> None:
        self._ctl("-m", "fast", "restart")

    def stop(self) -> None:
        self._ctl("-m", "immediate", "stop")

    def sql(self, statement: str) -> None:
        from sqlalchemy import create_engine, text

        engine = create_engine(self.url(), isolation_level="AUTOCOMMIT")
        with engine.connect() as c:
            c.execute(text(statement))
        engine.dispose()


class Workers:
    """``geoloc worker`` processes, one per slot, each in its own process group."""

    def __init__(self, n: int, env: dict[str, str], queue: str, logs: Path,
                 drop_caps: bool) -> None:
        self.n, self.env, self.queue, self.logs = n, env, queue, logs
        self.prefix = DROP_CAPS if drop_caps and os.geteuid() == 0 else []
        self.procs: list[subprocess.Popen[bytes]] = []
        self.started = 0
        logs.mkdir(parents=True, exist_ok=True)

    def _spawn(self) -> subprocess.Popen[bytes]:
        log = open(self.logs / f"worker-{self.started}.log", "wb")  # noqa: SIM115
        self.started += 1
        return subprocess.Popen(
            [*self.prefix, sys.executable, "-m", "service.cli", "worker", "--queues",
             self.queue, "--workers-on-host", str(self.n), "--concurrency", "1",
             "--loglevel", "INFO"],
            env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def start_all(self) -> None:
        self.procs = [self._spawn() for _ in range(self.n)]
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            logs = [(self.logs / f"worker-{i}.log").read_text(errors="replace")
                    for i in range(self.n)]
            if all(" ready." in text for text in logs):
                return
            if any(p.poll() is not None for p in self.procs):
                raise SystemExit(f"a worker exited on start; see {self.logs}")
            time.sleep(0.5)
        raise SystemExit("workers not ready within 180 s")

    def kill_and_restart(self, slot: int) -> None:
        os.killpg(self.procs[slot].pid, signal.SIGKILL)  # the worker and its pool child
        self.procs[slot].wait(timeout=30)
        self.procs[slot] = self._spawn()

    def stop(self) -> None:
        from service.commands._process import stop_group

        for p in self.procs:
            stop_group(p, grace_s=30)


@dataclass
class Chaos:
    """The faults of the disturbed run, each when its moment comes (see the module doc)."""

    rng: random.Random
    kill_every: tuple[float, float]
    services: tuple[Redis, Postgres]
    next_kill: float = 0.0
    redis_done: bool = False
    pg_done: bool = False
    events: list[str] = field(default_factory=list)

    def arm(self, t0: float) -> None:
        self.next_kill = t0 + self.rng.uniform(*self.kill_every)

    def step(self, t: float, t0: float, done: float, workers: Workers) -> None:
        if t >= self.next_kill:
            slot = self.rng.randrange(workers.n)
            workers.kill_and_restart(slot)
            self.events.append(f"{t - t0:6.0f} s  SIGKILL worker slot {slot}, restarted")
            self.next_kill = t + self.rng.uniform(*self.kill_every)
        if not self.redis_done and done >= 0.25:
            self.services[0].restart()
            self.redis_done = True
            self.events.append(f"{time.perf_counter() - t0:6.0f} s  Redis restarted "
                               f"({done:.0%} of scenes done; its queue is gone)")
        if not self.pg_done and done >= 0.5:
            self.services[1].restart()
            self.pg_done = True
            self.events.append(f"{time.perf_counter() - t0:6.0f} s  PostgreSQL restarted "
                               f"({done:.0%} of scenes done)")


@dataclass
class Bench:
    tmp: Path
    redis: Redis
    pg: Postgres
    dataset: Path
    template: Path
    args: argparse.Namespace


TOWN_SCENES = 15  # well-separated targets every generated town fits (18-21 at 120 m tiles)


def _make_scenes(dataset: Path, n: int, size: int) -> None:
    """``n`` scenes from as many towns as they need (seeds 0, 1, ...), ids prefixed by town,
    written as one University-1652 folder: one gallery, every town's tiles in it."""
    from dataclasses import replace

    from worker.synth.dataset import SynthConfig, SynthData, generate, write_university1652

    towns = -(-n // TOWN_SCENES)
    parts = []
    for seed in range(towns):
        # Smaller tiles and a wider target region than the defaults fit more targets (as
        # bench/evaluate_throughput.py).
        cfg = SynthConfig(scenes=n // towns + (seed < n % towns), views=SCENE_OPTIONS["views"],
                          size=size, tile_extent_m=120.0, target_region=0.8, seed=seed)
        data = generate(cfg)
        parts.append(SynthData(cfg, data.town, [
            replace(sc, scene_id=f"t{seed}-{sc.scene_id}") for sc in data.scenes], [
            replace(t, tile_id=f"t{seed}-{t.tile_id}",
                    scene_id=t.scene_id and f"t{seed}-{t.scene_id}") for t in data.tiles]))
    write_university1652(SynthData(parts[0].config, parts[0].town,
                                   [sc for p in parts for sc in p.scenes],
                                   [t for p in parts for t in p.tiles]), dataset)


def _prepare(b: Bench) -> None:
    """Services up, the scenes generated, their gallery indexed into the template run."""
    from worker.datasets import open_dataset

    args, redis, pg, dataset, template = b.args, b.redis, b.pg, b.dataset, b.template
    redis.start()
    pg.start()
    _make_scenes(dataset, args.scenes, args.size)
    pg.sql('CREATE DATABASE "template_run"')
    env = _env(template, pg.url("template_run"), redis.url, dataset)
    ds = open_dataset(dataset, "university1652")
    cli = [sys.executable, "-m", "service.cli", "-q"]
    subprocess.run([*cli, "index-gallery", str(ds.gallery_dir.parent), "--layout",
                    "university1652"], env=env, check=True, stdout=subprocess.DEVNULL)
    # One scene first: a fresh checkout compiles the numba kernels (cached on disk), which
    # would otherwise count in the first run's time only.
    flags = [a for k, v in SCENE_OPTIONS.items() for a in (f"--{k.replace('_', '-')}", str(v))]
    subprocess.run([*cli, "localize", str(ds.scenes[0].images[0].parent), *flags, "--json"],
                   env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    shutil.rmtree(template / "jobs", ignore_errors=True)


def _env(data: Path, db_url: str, broker: str, dataset: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env.update(GEOLOC_DATA_DIR=str(data), GEOLOC_DATABASE_URL=db_url, GEOLOC_BROKER_URL=broker,
               GEOLOC_DATASETS_DIR=str(dataset.parent))
    return env


def _sabotage(data: Path, ev_id: str, scene_id: str) -> Path:
    """The scene's work folder (service.jobs.runner._evaluate), made before it runs, read-only."""
    folder = data / "evaluations" / ev_id / scene_id
    folder.mkdir(parents=True)
    folder.chmod(stat.S_IRUSR | stat.S_IXUSR | stat.S_IRGRP | stat.S_IXGRP)
    return folder


def _snapshot(url: str, ev_id: str) -> dict[str, Any] | None:
    """The evaluation's state and scene rows; None while the database does not answer."""
    from sqlalchemy.exc import DBAPIError

    from service.crud import evaluations as eval_crud
    from service.db import session_scope

    try:
        with session_scope(url) as s:
            ev = eval_crud.get_evaluation(session=s, evaluation_id=ev_id, with_scenes=True)
            assert ev is not None
            scenes = [{c: getattr(sc, c) for c in ("scene_id", "state", "rank", "ap", "error_m",
                                                   "attempts", "failures", "error")}
                      for sc in ev.scenes]
            return {"state": ev.state, "error": ev.error, "planner_attempts": ev.attempts,
                    "scenes": scenes}
    except DBAPIError:
        return None


def _stuck(url: str) -> dict[str, int]:
    """Rows in a state that only a worker moves on: what must be zero once the run is over."""
    from sqlalchemy import func, select

    from service.db import session_scope
    from service.models.evaluations import Evaluation, EvaluationScene
    from service.models.jobs import QUEUED, RUNNING_STATES, Job

    with session_scope(url) as s:
        def count(model: Any, col: Any, states: tuple[str, ...]) -> int:
            return int(s.scalar(select(func.count()).select_from(model)
                                .where(col.in_(states))) or 0)

        return {"evaluations planning/running": count(Evaluation, Evaluation.state,
                                                      ("planning", "running")),
                "scenes pending/running": count(EvaluationScene, EvaluationScene.state,
                                                ("pending", "running")),
                "jobs queued/running": count(Job, Job.state, (QUEUED, *RUNNING_STATES))}


def _run(b: Bench, label: str, n_workers: int, chaos: Chaos | None) -> dict[str, Any]:
    from service.api.deps import TaskQueue
    from service.config import Settings
    from service.crud import evaluations as eval_crud
    from service.db import session_scope
    from service.jobs import TASK_PLAN_EVALUATION
    from service.jobs.celery_app import make_celery

    db = f"run_{label}"
    b.pg.sql(f'CREATE DATABASE "{db}" TEMPLATE "template_run"')
    data = b.tmp / f"data-{label}"
    shutil.copytree(b.template, data)
    url = b.pg.url(db)
    settings = Settings(data_dir=data, database_url=url, broker_url=b.redis.url,
                        datasets_dir=b.dataset.parent)
    queue = f"geoloc-chaos-{label}"
    workers = Workers(n_workers, _env(data, url, b.redis.url, b.dataset), queue,
                      b.tmp / f"logs-{label}", drop_caps=chaos is not None)
    workers.start_all()
    try:
        with session_scope(url) as s:  # as POST /evaluations does
            ev, _ = eval_crud.get_or_create_evaluation(
                session=s, dataset_path=str(b.dataset), layout="university1652",
                options=dict(SCENE_OPTIONS))
            ev_id = ev.id
        sabotaged = sorted(p.name for p in (b.dataset / "test" / "query_drone").iterdir())[
            b.args.scenes // 2] if chaos is not None else None
        if sabotaged is not None:
            _sabotage(data, ev_id, sabotaged)
        t0 = time.perf_counter()
        TaskQueue(make_celery(settings, queue=queue)).send(TASK_PLAN_EVALUATION, ev_id)
        snap = _watch(url, ev_id, t0, workers, chaos, b.args.timeout)
        wall = time.perf_counter() - t0
    finally:
        workers.stop()
    if sabotaged is not None:
        (data / "evaluations" / ev_id / sabotaged).chmod(0o755)
    return {"label": label, "workers": n_workers, "wall": wall, "snap": snap,
            "stuck": _stuck(url), "sabotaged": sabotaged, "logs": workers.logs}


def _watch(url: str, ev_id: str, t0: float, workers: Workers, chaos: Chaos | None,
           timeout_s: float) -> dict[str, Any]:
    """Poll until the evaluation is over, firing the faults on the way."""
    if chaos is not None:
        chaos.arm(t0)
    last: dict[str, Any] | None = None
    while True:
        now = time.perf_counter()
        snap = _snapshot(url, ev_id)
        if snap is not None:
            last = snap
            scenes = snap["scenes"]
            done = sum(sc["state"] in ("succeeded", "failed") for sc in scenes)
            if snap["state"] in ("finished", "failed") and done == len(scenes):
                return snap
        if now - t0 > timeout_s:
            raise SystemExit(f"evaluation not over in {timeout_s:.0f} s: "
                             f"{last and last['state']}; logs in {workers.logs}")
        if chaos is not None and last is not None and last["scenes"]:
            done_frac = sum(sc["state"] in ("succeeded", "failed")
                            for sc in last["scenes"]) / len(last["scenes"])
            chaos.step(now, t0, done_frac, workers)
        time.sleep(1.0)


def _per_scene(run: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {sc["scene_id"]: sc for sc in run["snap"]["scenes"]}


def _check(base: dict[str, Any], hit: dict[str, Any], n: int) -> list[tuple[str, bool]]:
    """(what, held) for each check of the module doc."""
    from worker.metrics import summarize

    checks: list[tuple[str, bool]] = []
    for run in (base, hit):
        ids = [sc["scene_id"] for sc in run["snap"]["scenes"]]
        checks.append((f"{run['label']}: {n} scenes, one row each ({len(ids)} rows, "
                       f"{len(set(ids))} distinct)", len(ids) == len(set(ids)) == n))
    b, h, bad = _per_scene(base), _per_scene(hit), hit["sabotaged"]
    others = sorted(set(b) - {bad})
    ok = all(b[s]["state"] == h[s]["state"] == "succeeded" for s in others)
    checks.append((f"every other scene succeeded in both runs ({len(others)})", ok))
    sab = h.get(bad, {})
    checks.append((f"read-only scene {bad}: failed after one retry with its reason "
                   f"(state {sab.get('state')}, failures {sab.get('failures')}, attempts "
                   f"{sab.get('attempts')}: {str(sab.get('error'))[:90]!r})",
                   sab.get("state") == "failed" and sab.get("failures") == 2
                   and "ermission" in str(sab.get("error"))))
    diff = [s for s in others if any(b[s][k] != h[s][k] for k in ("rank", "ap", "error_m"))]
    checks.append((f"per-scene rank, AP, metric error equal to the undisturbed run's "
                   f"(differ: {diff[:5]})", not diff))
    mb, mh = (summarize([r[s]["rank"] for s in others]) for r in (b, h))
    checks.append((f"metrics over those scenes equal: undisturbed {_fmt(mb)}; disturbed "
                   f"{_fmt(mh)}", mb == mh))
    for run in (base, hit):
        checks.append((f"{run['label']}: nothing stuck {run['stuck']}",
                       not any(run["stuck"].values())))
    return checks


def _fmt(metrics: dict[str, Any]) -> str:
    return ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}"
                     for k, v in metrics.items())


def _report(b: Bench, base: dict[str, Any], hit: dict[str, Any], chaos: Chaos) -> bool:
    from collections import Counter

    print(f"{b.args.scenes} synthetic scenes ({SCENE_OPTIONS['views']} views of {b.args.size} "
          f"px), options {SCENE_OPTIONS}; {os.cpu_count()} cores; private Redis :{b.redis.port}"
          f" and PostgreSQL :{b.pg.port}")
    for run in (base, hit):
        att = Counter(sc["attempts"] for sc in run["snap"]["scenes"])
        print(f"  {run['label']}: {run['workers']} workers, {run['wall']:.0f} s, "
              f"{3600 * b.args.scenes / run['wall']:.0f} scenes/hour; planner attempts "
              f"{run['snap']['planner_attempts']}; scenes by attempts {dict(sorted(att.items()))}")
    print("  faults:")
    for e in chaos.events:
        print(f"    {e}")
    resent = sum(p.read_text(errors="replace").count("re-sending")
                 for p in hit["logs"].glob("worker-*.log"))
    print(f"  reaper re-sends logged by the disturbed run's workers: {resent}")
    checks = _check(base, hit, b.args.scenes)
    for what, held in checks:
        print(f"  [{'ok' if held else 'FAILED'}] {what}")
    print(f"  time lost: {hit['wall'] - base['wall']:.0f} s (disturbed {hit['wall']:.0f} s - "
          f"undisturbed {base['wall']:.0f} s)")
    return all(held for _, held in checks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=60)
    ap.add_argument("--size", type=int, default=144, help="drone image side, pixels")
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--baseline-workers", type=int, default=None,
                    help="workers of the undisturbed run (default: --workers, so that the "
                         "time lost compares like with like)")
    ap.add_argument("--kill-every", type=float, nargs=2, default=[60.0, 180.0],
                    metavar=("MIN_S", "MAX_S"))
    ap.add_argument("--seed", type=int, default=26)
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per run")
    ap.add_argument("--keep", action="store_true", help="keep the temp folder (logs)")
    args = ap.parse_args()
    if args.scenes < 4:
        ap.error("--scenes must be >= 4 (a quarter and a half of them trigger the restarts)")
    tmp = Path(tempfile.mkdtemp(prefix="geoloc-chaos-"))
    pg = Postgres(Path(tempfile.mkdtemp(prefix="geoloc-chaos-pg-")))
    b = Bench(tmp, Redis(tmp / "redis"), pg, tmp / "datasets" / "synth", tmp / "template", args)
    ok = False
    try:
        _prepare(b)
        base = _run(b, "undisturbed", args.baseline_workers or args.workers, None)
        chaos = Chaos(random.Random(args.seed), tuple(args.kill_every), (b.redis, b.pg))
        hit = _run(b, "disturbed", args.workers, chaos)
        ok = _report(b, base, hit, chaos)
    finally:
        b.redis.stop()
        if b.pg.data.is_dir():
            b.pg.stop()
        if args.keep or not ok:
            print(f"  logs kept in {b.tmp}")
        else:
            shutil.rmtree(b.tmp, ignore_errors=True)
        shutil.rmtree(b.pg.folder, ignore_errors=True)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
