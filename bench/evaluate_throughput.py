"""Evaluation throughput through the real queue: scenes per hour with one and with two workers.

Generates a small synthetic benchmark (worker.synth, University-1652 layout), indexes its
gallery once, then for each worker count runs the whole evaluation as the API does (an
evaluation row, then ``geoloc.plan_evaluation`` sent to Celery over Redis; the planner fans
out one ``geoloc.evaluate_scene`` task per scene) on ``geoloc worker`` processes started with
``--workers-on-host N`` (each uses cores // N threads). Prints wall time, scenes/hour, each
worker's CPU utilisation, the machine load, and the speed-up against the target (>= 1.6x).

    python bench/evaluate_throughput.py [--scenes 12] [--workers 1 2]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

# Run as a script, this file's folder comes first on sys.path, where bench/service.py shadows
# the ``service`` package.
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    del sys.path[0]

TARGET_SPEEDUP = 1.6
REDIS = "redis://127.0.0.1:6379/0"
# Small scenes, so both runs fit in about 15 minutes on 2 cores; the pipeline is the real one
# (SfM, splat training, retrieval, verification), only smaller.
SCENE_OPTIONS: dict[str, Any] = {"views": 20, "iterations": 1, "splat_iterations": 100,
                                 "render_size": 192, "work_size": 256, "top_k": 10}


def _cpu_s(pid: int) -> float:
    """CPU seconds of a process, its reaped children and its live descendants (/proc)."""
    total, todo = 0.0, [pid]
    while todo:
        p = todo.pop()
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            total += sum(int(f) for f in fields[11:15]) / os.sysconf("SC_CLK_TCK")
            for t in Path(f"/proc/{p}/task").iterdir():
                todo += [int(k) for k in (t / "children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue
    return total


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _run(n_workers: int, template: Path, dataset: Path, tmp: Path,
         timeout_s: float) -> dict[str, Any]:
    from service.api.deps import TaskQueue
    from service.api.evaluation_summary import summarize
    from service.commands._process import stop_group
    from service.config import Settings
    from service.crud import evaluations as eval_crud
    from service.db import session_scope
    from service.jobs.celery_app import make_celery
    from service.jobs.threads import threads_per_worker

    data = tmp / f"data-{n_workers}"
    shutil.copytree(template, data)
    queue = f"geoloc-throughput-{uuid.uuid4().hex[:8]}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env.update(GEOLOC_DATA_DIR=str(data), GEOLOC_BROKER_URL=REDIS,
               GEOLOC_DATASETS_DIR=str(dataset.parent))
    settings = Settings(data_dir=data, broker_url=REDIS, datasets_dir=dataset.parent)
    procs = []
    for i in range(n_workers):
        log = open(tmp / f"worker-{n_workers}-{i}.log", "wb")  # noqa: SIM115 - process lifetime
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "service.cli", "worker", "--queues", queue,
             "--workers-on-host", str(n_workers), "--loglevel", "INFO"],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
    try:
        _wait_ready(procs, tmp, n_workers)
        url = settings.resolved_database_url
        with session_scope(url) as s:
            ev, _ = eval_crud.get_or_create_evaluation(
                session=s, dataset_path=str(dataset), layout="university1652",
                options=dict(SCENE_OPTIONS))
            ev_id = ev.id
        cpu0 = [_cpu_s(p.pid) for p in procs]
        load0, t0 = _load(), time.perf_counter()
        TaskQueue(make_celery(settings, queue=queue)).send("geoloc.plan_evaluation", ev_id)
        deadline = t0 + timeout_s
        while True:
            with session_scope(url) as s:
                ev = eval_crud.get_evaluation(session=s, evaluation_id=ev_id, with_scenes=True)
                assert ev is not None
                summary = summarize(ev)
                state, error = ev.state, ev.error
            if state in ("succeeded", "failed", "finished"):
                break
            if time.perf_counter() > deadline:
                raise SystemExit(f"{n_workers} worker(s): evaluation not done in {timeout_s} s")
            if any(p.poll() is not None for p in procs):
                raise SystemExit(f"a worker exited; see {tmp}/worker-{n_workers}-*.log")
            time.sleep(1.0)
        wall = time.perf_counter() - t0
        cpu = [_cpu_s(p.pid) - c for p, c in zip(procs, cpu0, strict=True)]
    finally:
        for p in procs:
            stop_group(p, grace_s=30)
    return {"workers": n_workers, "threads": threads_per_worker(n_workers), "wall": wall,
            "cpu": cpu, "state": state, "error": error, "counts": summary["counts"],
            "metrics": summary["metrics"], "load0": load0, "load1": _load()}


def _wait_ready(procs: list[subprocess.Popen[bytes]], tmp: Path, n: int) -> None:
    """A worker is ready once its log says so (Celery logs "ready." at INFO)."""
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        logs = [(tmp / f"worker-{n}-{i}.log").read_text(errors="replace")
                for i in range(len(procs))]
        if all(" ready." in text for text in logs):
            return
        if any(p.poll() is not None for p in procs):
            raise SystemExit(f"a worker exited on start; see {tmp}/worker-{n}-*.log")
        time.sleep(0.5)
    raise SystemExit("workers not ready within 180 s")


def main() -> None:
    from worker.datasets import open_dataset
    from worker.synth import SynthConfig, make_dataset

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--views", type=int, default=20, help="drone views per scene")
    ap.add_argument("--size", type=int, default=192, help="drone image side, pixels")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    args = ap.parse_args()
    if args.scenes < 1:
        ap.error("--scenes must be >= 1")
    SCENE_OPTIONS["views"] = args.views

    tmp = Path(tempfile.mkdtemp(prefix="geoloc-throughput-"))
    dataset = tmp / "datasets" / "synth"
    # 12 targets do not fit the default 240 m tiles in the town (4 do): smaller tiles, a wider
    # target region. Throughput, not accuracy, is measured here.
    make_dataset(dataset, SynthConfig(scenes=args.scenes, views=args.views, size=args.size,
                                      tile_extent_m=120.0, target_region=0.8))
    template = tmp / "template"
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env["GEOLOC_DATA_DIR"] = str(template)
    subprocess.run([sys.executable, "-m", "service.cli", "-q", "index-gallery",
                    str(open_dataset(dataset, "university1652").gallery_dir.parent),
                    "--layout", "university1652"],
                   env=env, check=True, stdout=subprocess.DEVNULL)
    cores = os.cpu_count() or 1
    print(f"{args.scenes} synthetic scenes ({args.views} views of {args.size} px), options "
          f"{SCENE_OPTIONS}, {cores} cores, broker {REDIS}")
    runs = []
    for n in args.workers:
        r = _run(n, template, dataset, tmp, args.timeout)
        runs.append(r)
        util = ", ".join(f"{c / (r['wall'] * cores):.0%}" for c in r["cpu"])
        print(f"  {n} worker(s) x {r['threads']} threads: {r['wall']:.0f} s, "
              f"{3600 * args.scenes / r['wall']:.1f} scenes/hour; evaluation {r['state']} "
              f"{r['counts']} R@1 {r['metrics'].get('R@1')}; CPU of the machine used by each "
              f"worker: {util} (sum {sum(r['cpu']) / (r['wall'] * cores):.0%}); load "
              f"{r['load0']} -> {r['load1']}")
    if len(runs) >= 2:
        speedup = runs[0]["wall"] / runs[-1]["wall"]
        one = sum(runs[0]["cpu"]) / (runs[0]["wall"] * cores)
        print(f"  speed-up {runs[-1]['workers']} vs {runs[0]['workers']} worker(s): "
              f"{speedup:.2f}x (target >= {TARGET_SPEEDUP}x: "
              f"{'met' if speedup >= TARGET_SPEEDUP else 'NOT met'}); one worker alone used "
              f"{one:.0%} of the machine's {cores} cores, so at most "
              f"{min(args.workers[-1], 1 / max(one, 1e-9)):.2f}x was left to gain")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
