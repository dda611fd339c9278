"""Each equation of the refinement on hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from worker.localize.consistency_fusion import consistency_scores, fuse
from worker.localize.initial_feature import initial_scene_feature
from worker.localize.pose_verification import verify_pose
from worker.metrics import average_precision, rank_of, summarize


def test_eq8_initial_feature_by_hand() -> None:
    f0 = np.array([1.0, 0.0, 0.0])
    fr = np.array([0.6, 0.8, 0.0])
    # <f0, fr> = 0.6 -> 0.6*fr + 0.4*f0 = [0.76, 0.48, 0]
    e0 = initial_scene_feature(f0, fr)
    expected = np.array([0.76, 0.48, 0.0]) / math.hypot(0.76, 0.48)
    np.testing.assert_allclose(e0, expected, rtol=1e-6)


def test_eq8_trusts_render_only_as_far_as_it_agrees() -> None:
    f0 = np.array([1.0, 0.0])
    np.testing.assert_allclose(initial_scene_feature(f0, f0 * 3), [1.0, 0.0], rtol=1e-6)
    # An orthogonal (useless) render leaves the drone feature alone.
    np.testing.assert_allclose(initial_scene_feature(f0, np.array([0.0, 2.0])), [1.0, 0.0])


def test_eq8_rejects_degenerate_input() -> None:
    with pytest.raises(ValueError, match="norm"):
        initial_scene_feature(np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match="sizes"):
        initial_scene_feature(np.ones(3), np.ones(4))


def test_eq10_alpha_beta_by_hand() -> None:
    cands = np.array([[1.0, 0.0], [0.0, 1.0]])
    prev = np.array([0.8, 0.6])
    refs = np.array([[0.6, 0.8], [0.0, 1.0]])
    alpha, beta = consistency_scores(cands, prev, refs)
    np.testing.assert_allclose(alpha, [0.8, 0.6], rtol=1e-6)
    np.testing.assert_allclose(beta, [0.6, 1.0], rtol=1e-6)


def test_eq11_fusion_by_hand() -> None:
    cands = np.array([[1.0, 0.0], [0.0, 1.0]])
    prev = np.array([0.8, 0.6])
    refs = np.array([[0.6, 0.8], [0.0, 1.0]])
    out = fuse(cands, prev, refs, lambda_s=0.5, mode="both")
    # α·β = [0.48, 0.60]; softmax -> w1 = 1/(1+e^{0.12})
    w1 = 1.0 / (1.0 + math.exp(0.12))
    np.testing.assert_allclose(out.weights, [w1, 1 - w1], rtol=1e-5)
    raw = 0.5 * prev + 0.5 * np.array([w1, 1 - w1])
    np.testing.assert_allclose(out.feature, raw / np.linalg.norm(raw), rtol=1e-5)
    assert out.best == 1
    assert fuse(cands, prev, refs, mode="self").best == 0  # α alone prefers candidate 0


def test_eq11_lambda_one_keeps_previous() -> None:
    prev = np.array([0.0, 1.0])
    out = fuse(np.array([[1.0, 0.0]]), prev, np.array([[1.0, 0.0]]), lambda_s=1.0)
    np.testing.assert_allclose(out.feature, prev)
    with pytest.raises(ValueError):
        fuse(np.array([[1.0, 0.0]]), prev, np.array([[1.0, 0.0]]), lambda_s=1.5)
    with pytest.raises(ValueError, match="at least one"):
        fuse(np.zeros((0, 2)), prev, np.zeros((0, 2)))


def _topdown(center: tuple[float, float, float], yaw: float = 0.0) -> np.ndarray:
    """World-to-camera of a camera at ``center`` looking straight down (-z world), yawed."""
    c, s = math.cos(yaw), math.sin(yaw)
    # camera x = world (c, s, 0); camera z = world (0, 0, -1); y = z × x
    x = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    V = np.eye(4)
    V[:3, :3] = R
    V[:3, 3] = -R @ np.asarray(center)
    return V


def test_pose_verification_offsets_by_hand() -> None:
    prev = _topdown((0.0, 0.0, 100.0))
    near = verify_pose(prev, _topdown((30.0, 40.0, 100.0), yaw=1.0), previous_extent=100.0)
    assert near.delta_d == pytest.approx(0.5)
    assert near.delta_theta_deg == pytest.approx(0.0, abs=1e-6)  # yaw does not tilt the view
    assert near.accepted
    far = verify_pose(prev, _topdown((90.0, 0.0, 100.0)), previous_extent=100.0)
    assert far.delta_d == pytest.approx(0.9) and not far.accepted


def test_pose_verification_rejects_tilted_view() -> None:
    prev = _topdown((0.0, 0.0, 100.0))
    tilt = math.radians(20)
    Rx = np.array(
        [[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]]
    )
    cand = prev.copy()
    cand[:3, :3] = Rx @ prev[:3, :3]
    check = verify_pose(prev, cand, previous_extent=100.0)
    assert check.delta_theta_deg == pytest.approx(20.0, abs=1e-6)
    assert not check.accepted


def test_average_precision_matches_university1652() -> None:
    assert average_precision(1) == 1.0
    assert average_precision(2) == pytest.approx(0.25)
    assert average_precision(4) == pytest.approx(0.125)
    assert average_precision(None) == 0.0
    assert rank_of("b", ["a", "b", "c"]) == 2
    assert rank_of("z", ["a"]) is None
    m = summarize([1, 2, 7, None])
    assert m["R@1"] == 25.0 and m["R@5"] == 50.0 and m["R@10"] == 75.0
    assert m["AP"] == pytest.approx(100 * (1 + 0.25 + 0.5 / 7) / 4)
