"""Status-poll latency of the API: GET /jobs/{id} at a fixed rate while a worker runs the job.

Starts `geoloc serve` and `geoloc worker` as subprocesses (embedded SQLite DB and broker in a
temp dir, or the GEOLOC_DATABASE_URL / GEOLOC_BROKER_URL you export), submits one job, then
polls its status open-loop at RATE req/s for DURATION s (bounded: RATE * DURATION requests) and
prints p50/p99. It also prints what the job was doing, since that is the load on the machine.

    python bench/service.py [--rate 200] [--duration 20]
"""

from __future__ import annotations

import argparse
import http.client
import io
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path


def _zip() -> bytes:
    import cv2
    import numpy as np

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i in range(8):
            img = np.random.default_rng(i).integers(0, 255, (256, 256, 3), dtype=np.uint8)
            zf.writestr(f"v{i}.jpg", cv2.imencode(".jpg", img)[1].tobytes())
    return buf.getvalue()


def _post_job(port: int) -> str:
    boundary = uuid.uuid4().hex
    body = (f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="s.zip"\r\n'
            "Content-Type: application/zip\r\n\r\n").encode() + _zip() + \
        f"\r\n--{boundary}--\r\n".encode()
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
    c.request("POST", "/jobs", body, {"Content-Type": f"multipart/form-data; boundary={boundary}"})
    r = c.getresponse()
    data = json.loads(r.read())
    assert r.status == 202, data
    return data["id"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--port", type=int, default=8799)
    args = ap.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="geoloc-bench-"))
    env = dict(os.environ, GEOLOC_DATA_DIR=str(tmp / "data"))
    procs = []
    for cmd in (["serve", "--port", str(args.port)], ["worker"]):
        log = open(tmp / f"{cmd[0]}.log", "wb")  # noqa: SIM115 - lives as long as the process
        procs.append(subprocess.Popen([sys.executable, "-m", "service.cli", *cmd], env=env,
                                      stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True))
    try:
        for _ in range(200):
            try:
                c = http.client.HTTPConnection("127.0.0.1", args.port, timeout=2)
                c.request("GET", "/healthz")
                if c.getresponse().status == 200:
                    break
            except OSError:
                pass
            time.sleep(0.25)
        job_id = _post_job(args.port)
        local = threading.local()
        lat: list[float] = []
        errors = [0]
        lock = threading.Lock()

        def poll() -> None:
            if not hasattr(local, "c"):
                local.c = http.client.HTTPConnection("127.0.0.1", args.port, timeout=10)
            t0 = time.perf_counter()
            try:
                local.c.request("GET", f"/jobs/{job_id}")
                r = local.c.getresponse()
                r.read()
                ok = r.status == 200
            except OSError:
                local.c.close()
                del local.c
                ok = False
            dt = time.perf_counter() - t0
            with lock:
                if ok:
                    lat.append(dt)
                else:
                    errors[0] += 1

        n = int(args.rate * args.duration)
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=32) as pool:
            for i in range(n):  # open loop: requests leave on schedule, not after the last one
                delay = start + i / args.rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                pool.submit(poll)
        wall = time.perf_counter() - start
        c = http.client.HTTPConnection("127.0.0.1", args.port, timeout=10)
        c.request("GET", f"/jobs/{job_id}")
        job = json.loads(c.getresponse().read())
        q = statistics.quantiles(lat, n=100)
        print(f"status poll GET /jobs/{{id}}: {len(lat)} ok, {errors[0]} errors in {wall:.1f} s "
              f"({len(lat) / wall:.0f} req/s offered {args.rate:.0f})")
        print(f"  p50 {1000 * statistics.median(lat):.1f} ms   p99 {1000 * q[98]:.1f} ms   "
              f"max {1000 * max(lat):.1f} ms")
        db = env.get("GEOLOC_DATABASE_URL") or "embedded SQLite"
        print(f"  database: {db}; job during the run: {job['state']} "
              f"({job.get('error') or 'no error'})")
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)


if __name__ == "__main__":
    main()
