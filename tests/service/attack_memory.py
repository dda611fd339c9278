"""Measure the API's memory under the issue-14 attacks (not a test; run by hand):

    .venv/bin/python tests/service/attack_memory.py

Starts `geoloc serve` on a fresh data folder, sends each attack over loopback and prints the
status, the reason, and the server's peak RSS (VmHWM) above its idle RSS after each.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
import zipfile
import zlib
from pathlib import Path

import httpx
from svc_helpers import image_bytes, make_zip  # this folder is first on sys.path


def rss_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field):
            return int(line.split()[1])
    raise KeyError(field)


def big_png(side: int) -> bytes:
    raw = zlib.compressobj(9)
    row = b"\0" + b"\0" * side  # filter byte + grey pixels
    idat = b"".join(raw.compress(row) for _ in range(side)) + raw.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(
        b"IEND", b"")


def main() -> None:
    tmp = Path(tempfile.mkdtemp(prefix="geoloc-attack-"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if not k.startswith("GEOLOC_")}
    env.update(GEOLOC_DATA_DIR=str(tmp / "data"), GEOLOC_ADMIN_TOKEN="s3cret")
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--port", str(port)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(200):
            try:
                urllib.request.urlopen(base + "/healthz", timeout=2)
                break
            except OSError:
                time.sleep(0.2)
        ok = {f"ok{i}.jpg": image_bytes(seed=i) for i in range(3)}
        good = {"file": ("s.zip", make_zip(ok, zipfile.ZIP_DEFLATED), "application/zip")}
        with httpx.Client(base_url=base, timeout=120) as c:
            c.post("/jobs", files=good)  # warm up
            idle = rss_kb(proc.pid, "VmRSS")
            print(f"idle RSS after one good upload: {idle / 1024:.0f} MiB")
            zeros = b"\xff\xd8\xff" + b"\0" * ((1 << 20) - 4096)
            attacks = {
                "300 members just under 1 MiB": make_zip(
                    {**{f"m{i:03d}.jpg": zeros for i in range(300)}, **ok}, zipfile.ZIP_DEFLATED),
                "PNG declaring 20000x20000": make_zip({"huge.png": big_png(20000), **ok},
                                                      zipfile.ZIP_DEFLATED),
                "200 000 members": make_zip({f"f{i}": b"" for i in range(200_000)}),
            }
            for name, data in attacks.items():
                t0 = time.perf_counter()
                r = c.post("/jobs", files={"file": ("s.zip", data, "application/zip")})
                dt = time.perf_counter() - t0
                peak = rss_kb(proc.pid, "VmHWM")
                detail = r.json().get("detail") or r.json().get("ignored")
                print(f"{name}: {len(data) / 1e6:.2f} MB -> {r.status_code} in {dt:.2f} s; "
                      f"peak RSS {peak / 1024:.0f} MiB (+{(peak - idle) / 1024:.0f} MiB over "
                      f"idle); {str(detail)[:140]}")
            for name, req in {
                "options nested 1000 deep": lambda: c.post(
                    "/jobs", files=good, data={"options": "[" * 1000 + "]" * 1000}),
                "Infinity radius": lambda: c.post(
                    "/jobs", files=good,
                    data={"options": json.dumps({"prior": {"lat": 1, "lon": 1}})[:-2]
                          + ', "radius_m": Infinity}}'}),
                "/renders/10**20": lambda: c.get(f"/jobs/x/renders/{10**20}"),
                "?offset=10**20": lambda: c.get(f"/jobs?offset={10**20}"),
                "POST /evaluations '/' without token": lambda: c.post(
                    "/evaluations", json={"dataset_path": "/", "layout": "university1652"}),
            }.items():
                r = req()
                print(f"{name}: {r.status_code} {r.text[:120]}")
            peak = rss_kb(proc.pid, "VmHWM")
            print(f"overall peak RSS {peak / 1024:.0f} MiB, +{(peak - idle) / 1024:.0f} MiB "
                  "over idle")
            outside = [p for p in tmp.rglob("*") if not p.is_relative_to(tmp / "data")]
            print(f"files outside the data folder: {outside}")
    finally:
        proc.terminate()
        proc.wait(timeout=20)


if __name__ == "__main__":
    main()
