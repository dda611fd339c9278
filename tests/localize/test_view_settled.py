"""The training early stop's test (``view_settled``): the T=0 top-down render compared between
checks; it says stop only once the render moved less than the tolerance."""

from __future__ import annotations

import numpy as np

from worker.localize.reconstruction import view_settled
from worker.splat.model import GaussianModel
from worker.virtual_camera import VirtualCamera


def _model(shift: float = 0.0) -> GaussianModel:
    rng = np.random.default_rng(0)
    xyz = np.c_[rng.uniform(-1, 1, (400, 2)), np.zeros(400)]
    xyz[:, 0] += shift
    return GaussianModel.from_points(xyz, rng.random((400, 3)))


def test_stop_only_once_the_top_down_render_stops_moving():
    cam = VirtualCamera(frame=np.eye(4), center_xy=(0.0, 0.0), yaw=0.0, extent_w=2.4,
                        extent_h=2.4, height=5.0)
    changes: list[tuple[int, float]] = []
    stop = view_settled(cam, 0.002, changes)
    assert not stop(100, _model())  # nothing to compare with yet
    assert not stop(125, _model(shift=0.3))  # the scene moved in view
    assert changes[-1][0] == 125 and changes[-1][1] > 0.01
    assert stop(150, _model(shift=0.3))  # the same render again
    assert changes[-1] == (150, 0.0)
    assert len(changes) == 2
