from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from worker.virtual_camera import (
    VirtualCamera,
    VirtualCameraConfig,
    VirtualCameraError,
    fit_virtual_camera,
    interpolate_pose,
)


def _frame(seed: int = 0) -> np.ndarray:
    F = np.eye(4)
    F[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    F[:3, 3] = [1.0, -2.0, 3.0]
    return F


def _cam(**kw) -> VirtualCamera:
    base = dict(frame=_frame(), center_xy=(0.5, -1.0), yaw=0.3, extent_w=4.0, extent_h=3.0,
                height=5.0)
    base.update(kw)
    return VirtualCamera(**base)


def test_ortho_projection_matches_pixel_mapping() -> None:
    cam = _cam()
    W, H = 64, 48
    rng = np.random.default_rng(0)
    scene = np.column_stack([rng.uniform(-3, 3, (100, 2)), rng.uniform(-1, 2, 100)])
    Finv = np.linalg.inv(cam.frame)
    world = scene @ Finv[:3, :3].T + Finv[:3, 3]
    xc = world @ cam.to_viewmat()[:3, :3].T + cam.to_viewmat()[:3, 3]
    assert np.all(xc[:, 2] > 0)  # camera above the points, looking down
    K = cam.K(W, H)
    uv = np.column_stack([K[0, 0] * xc[:, 0] + K[0, 2], K[1, 1] * xc[:, 1] + K[1, 2]])
    np.testing.assert_allclose(cam.plane_to_pixel(scene[:, :2], W, H), uv, atol=1e-9)
    np.testing.assert_allclose(cam.pixel_to_plane(uv, W, H), scene[:, :2], atol=1e-9)
    # The footprint spans extent_w x extent_h and the centre pixel is the centre.
    c = cam.footprint()
    assert np.isclose(np.linalg.norm(c[1] - c[0]), 4.0)
    assert np.isclose(np.linalg.norm(c[3] - c[0]), 3.0)
    np.testing.assert_allclose(cam.pixel_to_plane([[W / 2, H / 2]], W, H)[0], cam.center_xy)
    # Looking down the normal: camera z is -scene z.
    np.testing.assert_allclose(cam.to_viewmat()[2, :3], -cam.frame[2, :3], atol=1e-12)


def test_json_roundtrip_and_validation() -> None:
    cam = _cam()
    back = VirtualCamera.from_json(cam.to_json())
    np.testing.assert_allclose(back.to_viewmat(), cam.to_viewmat())
    assert VirtualCamera.from_json(__import__("json").dumps(cam.to_json())).yaw == cam.yaw
    with pytest.raises(VirtualCameraError):
        _cam(extent_w=0.0)
    with pytest.raises(VirtualCameraError):
        _cam(frame=np.diag([2.0, 1, 1, 1]))


def test_interpolation_endpoints_and_midpoint() -> None:
    a = _cam()
    b = _cam(center_xy=(2.5, 1.0), yaw=0.9, extent_w=6.0, extent_h=5.0, height=5.0)
    for t, ref in ((0.0, a), (1.0, b)):
        m = a.interpolate(b, t)
        np.testing.assert_allclose(m.to_viewmat(), ref.to_viewmat(), atol=1e-9)
        assert np.isclose(m.extent_w, ref.extent_w) and np.isclose(m.extent_h, ref.extent_h)
    m = a.interpolate(b, 0.5)
    np.testing.assert_allclose(m.center_xy, (1.5, 0.0), atol=1e-9)
    assert np.isclose(m.yaw, 0.6) and np.isclose(m.extent_w, 5.0) and np.isclose(m.height, 5.0)
    with pytest.raises(VirtualCameraError):
        a.interpolate(_cam(frame=_frame(1)), 0.5)


def test_interpolate_pose_general_se3() -> None:
    T0, T1 = np.eye(4), np.eye(4)
    T0[:3, :3] = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix()
    T0[:3, 3] = [1, 2, 3]
    T1[:3, :3] = Rotation.from_euler("xyz", [-40, 5, 70], degrees=True).as_matrix()
    T1[:3, 3] = [-3, 0, 8]
    np.testing.assert_allclose(interpolate_pose(T0, T1, 0.0), T0, atol=1e-12)
    np.testing.assert_allclose(interpolate_pose(T0, T1, 1.0), T1, atol=1e-12)
    M = interpolate_pose(T0, T1, 0.25)

    def centre(T: np.ndarray) -> np.ndarray:
        return -T[:3, :3].T @ T[:3, 3]

    np.testing.assert_allclose(centre(M), 0.75 * centre(T0) + 0.25 * centre(T1), atol=1e-12)
    ang = Rotation.from_matrix(M[:3, :3] @ T0[:3, :3].T).magnitude()
    full = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).magnitude()
    assert np.isclose(ang, 0.25 * full)


def test_fit_covers_dense_region_not_sparse_halo() -> None:
    rng = np.random.default_rng(0)
    F = _frame(2)
    dense = np.column_stack([rng.uniform(2, 6, (4000, 2)), rng.uniform(0, 1, 4000)])
    halo = np.column_stack([rng.uniform(-10, 18, (300, 2)), rng.uniform(0, 1, 300)])
    scene = np.vstack([dense, halo])
    Finv = np.linalg.inv(F)
    world = scene @ Finv[:3, :3].T + Finv[:3, 3]
    fit = fit_virtual_camera(world, F)
    cam = fit.camera
    assert np.allclose(cam.center_xy, (4, 4), atol=0.6)
    assert 3.0 < cam.extent_w < 5.0  # about the 4 x 4 dense square
    assert fit.empty_fraction <= 0.05
    xc = world @ cam.to_viewmat()[:3, :3].T + cam.to_viewmat()[:3, 3]
    assert np.all(xc[:, 2] > 0)
    # The blank-area term matters: with lambda_m = 0 the objective is flat, and the chosen
    # window no longer has to avoid blank cells.
    loose = fit_virtual_camera(world, F, VirtualCameraConfig(lambda_m=0.0))
    assert loose.objective == pytest.approx(1.0)
    with pytest.raises(VirtualCameraError):
        fit_virtual_camera(world[:5], F)
