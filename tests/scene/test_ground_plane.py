from __future__ import annotations

import numpy as np
import pytest

from worker.ground_plane import PlaneConfig, PlaneFitError, fit_ground_plane


def _tilted_scene(seed: int = 0, n_plane: int = 600, n_out: int = 400):
    rng = np.random.default_rng(seed)
    n_true = np.array([0.2, -0.3, 0.93])
    n_true /= np.linalg.norm(n_true)
    e1 = np.cross(n_true, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n_true, e1)
    origin = np.array([5.0, -2.0, 1.0])
    uv = rng.uniform(-10, 10, (n_plane, 2))
    plane = origin + uv[:, :1] * e1 + uv[:, 1:] * e2 + rng.normal(0, 0.02, (n_plane, 1)) * n_true
    # Outliers: "buildings" above the plane and uniform junk.
    up = rng.uniform(0.5, 6, (n_out, 1))
    outl = origin + rng.uniform(-10, 10, (n_out, 1)) * e1 + rng.uniform(-10, 10, (n_out, 1)) * e2
    outl += up * n_true + rng.normal(0, 2.0, (n_out, 3))
    cams = origin + 30 * n_true + rng.normal(0, 5, (10, 3))
    return np.vstack([plane, outl]), cams, n_true, origin


def test_ransac_recovers_plane_with_40pct_outliers() -> None:
    pts, cams, n_true, origin = _tilted_scene()
    pl = fit_ground_plane(pts, cams, PlaneConfig(seed=1))
    assert np.degrees(np.arccos(pl.normal @ n_true)) < 0.5
    assert abs(pl.signed_distance(origin)) < 0.05
    assert 0.55 < pl.inlier_ratio < 0.7
    assert np.all(pl.signed_distance(cams) > 0)
    F = pl.frame()
    np.testing.assert_allclose(F[:3, :3] @ F[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(F[2, :3], pl.normal)  # scene z is the normal
    np.testing.assert_allclose((F @ [*pl.origin, 1])[:3], 0, atol=1e-9)
    cam_scene = cams @ F[:3, :3].T + F[:3, 3]
    assert np.all(cam_scene[:, 2] > 0)


def test_orientation_flips_towards_cameras() -> None:
    pts, cams, n_true, origin = _tilted_scene(seed=3)
    below = origin - 30 * n_true
    pl = fit_ground_plane(pts, below[None])
    assert pl.normal @ n_true < -0.99
    pl2 = fit_ground_plane(pts)  # no cameras: most points (buildings) are above the ground
    assert pl2.normal @ n_true > 0.99


def test_deterministic_and_bad_input() -> None:
    pts, cams, *_ = _tilted_scene()
    a, b = fit_ground_plane(pts, cams), fit_ground_plane(pts, cams)
    np.testing.assert_array_equal(a.normal, b.normal)
    with pytest.raises(PlaneFitError):
        fit_ground_plane(pts[:5])
    with pytest.raises(PlaneFitError):
        fit_ground_plane(np.full((50, 3), np.nan))
    with pytest.raises(PlaneFitError):
        fit_ground_plane(np.ones((50, 3)))


def test_up_hint_rejects_a_dominant_facade() -> None:
    rng = np.random.default_rng(4)
    ground = np.column_stack([rng.uniform(-10, 10, (300, 2)), rng.normal(0, 0.01, 300)])
    wall = np.column_stack([rng.normal(0, 0.01, 500), rng.uniform(-10, 10, 500),
                            rng.uniform(0, 20, 500)])  # more points on the facade x = 0
    pts = np.vstack([ground, wall])
    assert abs(fit_ground_plane(pts).normal[0]) > 0.99  # without a hint the wall wins
    pl = fit_ground_plane(pts, up_hint=np.array([0.3, 0.0, 1.0]))
    assert pl.normal[2] > 0.999
