"""Helpers shared by the job-service tests (imported as ``svc_helpers``, see conftest.py)."""

from __future__ import annotations

import io
import time
import zipfile
from pathlib import Path

from fastapi.testclient import TestClient


def image_bytes(ext: str = ".jpg", seed: int = 0, size: int = 64) -> bytes:
    import cv2
    import numpy as np

    img = np.random.default_rng(seed).integers(0, 255, (size, size, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


def make_zip(members: dict[str, bytes], compression: int = zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def good_zip(n: int = 4) -> bytes:
    return make_zip({f"views/img{i:02d}.jpg": image_bytes(seed=i) for i in range(n)})


def tiny_town(root: Path) -> tuple[Path, bytes]:
    """A one-scene synthetic town under ``root``: its gallery folder and the drone scene as an
    upload zip."""
    from worker.synth import SynthConfig, make_dataset

    make_dataset(root, SynthConfig(scenes=1, views=20, size=256, distractors=5, seed=11))
    scene = next((root / "test" / "query_drone").iterdir())
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(scene.iterdir()):
            zf.write(p, p.name)
    return root / "test", buf.getvalue()


def wait_for(client: TestClient, job_id: str, states: tuple[str, ...],
             timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    body: dict = {}
    while time.monotonic() < deadline:
        body = client.get(f"/jobs/{job_id}").json()
        if body.get("state") in states:
            return body
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not reach {states}: {body}")
