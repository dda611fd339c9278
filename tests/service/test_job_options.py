"""POST /jobs refuses bad options with 422 and the option's own reason (worker/options.py)."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient
from svc_helpers import good_zip

pytestmark = pytest.mark.services


def _post(client: TestClient, options: str):
    return client.post("/jobs", files={"file": ("scene.zip", good_zip(), "application/zip")},
                       data={"options": options})


@pytest.mark.parametrize("options, reason", [
    ('{"min_inliers": 0}', "min_inliers must be 4..10000, got 0"),
    ('{"splat_iterations": 0}', "splat_iterations must be 1..30000"),
    ('{"splat_max_gaussians": 10}', "or 0 (no budget)"),
    # Non-standard JSON is refused when the form is parsed; a standard number that overflows
    # to infinity reaches the option's own check.
    ('{"prior": {"lat": 30, "lon": 114, "radius_m": Infinity}}', "Infinity is not standard JSON"),
    ('{"prior": {"lat": 30, "lon": 114, "radius_m": 1e999}}', "prior.radius_m must be a finite"),
    ('{"prior": {"lat": 30, "lon": 114, "radius_m": 0}}', "prior.radius_m must be > 0"),
    ('{"interpolation": NaN}', "NaN is not standard JSON"),
    ('{"interpolation": -1e999}', "interpolation must be 0..1"),
    ('{"top_k": true}', "top_k must be 1..1000"),
    ('{"preset": "fast"}', "preset must be one of cpu, paper"),
])
def test_bad_option_is_422_with_reason(client: TestClient, options: str, reason: str) -> None:
    r = _post(client, options)
    assert r.status_code == 422, r.text
    assert reason in r.json()["detail"]
    assert client.get("/jobs").json()["total"] == 0


def test_special_values_are_stored_as_sent(client: TestClient) -> None:
    r = _post(client, json.dumps({"splat_iterations": "auto", "splat_max_gaussians": 0,
                                  "preset": "paper", "prior": {"lat": 1, "lon": 2,
                                                                "radius_m": 3}}))
    assert r.status_code == 202, r.text
    job = client.get(f"/jobs/{r.json()['id']}").json()
    assert job["options"] == {"preset": "paper", "splat_iterations": "auto",
                              "splat_max_gaussians": 0,
                              "prior": {"lat": 1.0, "lon": 2.0, "radius_m": 3.0}}
    # the stored JSON is standard JSON (no Infinity/NaN can have got in)
    json.loads(json.dumps(job["options"], allow_nan=False))
