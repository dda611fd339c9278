"""Closed forms: one Gaussian's image, orthographic/pinhole projection of known points."""

from __future__ import annotations

import math

import pytest
import torch

from worker.splat import rasterize
from worker.splat.constants import TILE


def _one(mean, scale, opacity, color):
    return (
        torch.tensor([mean]),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        torch.tensor([[scale, scale, scale]]),
        torch.tensor([opacity]),
        torch.tensor([color]),
    )


def _closed_form(u, v, var, opacity, w, h):
    """3DGS footprint of an isotropic 2D Gaussian (variance var px^2, EWA-dilated already)."""
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    a = torch.clamp(opacity * torch.exp(-0.5 * ((xs - u) ** 2 + (ys - v) ** 2) / var), max=0.99)
    a = torch.where(a >= 1 / 255, a, 0.0)
    r = math.ceil(3 * math.sqrt(var))
    tx0, tx1 = math.floor((u - r) / TILE), math.ceil((u + r) / TILE)
    ty0, ty1 = math.floor((v - r) / TILE), math.ceil((v + r) / TILE)
    in_rect = ((xs // TILE >= tx0) & (xs // TILE < tx1) & (ys // TILE >= ty0) & (ys // TILE < ty1))
    return torch.where(in_rect, a, 0.0), r


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
def test_single_gaussian_matches_closed_form(model):
    w, h = 64, 48
    s, z, f = 0.05, 2.0, 80.0
    K = torch.tensor([[f, 0, 30.0], [0, f, 20.0], [0, 0, 1]])
    # On the optical axis the pinhole Jacobian is diag(f/z): the footprint is isotropic.
    params = _one([0.0, 0.0, z], s, 0.8, [0.2, 0.5, 1.0])
    img, alpha, info = rasterize(*params, torch.eye(4), K, w, h, camera_model=model)
    px_per_unit = f / z if model == "pinhole" else f
    var = (px_per_unit * s) ** 2 + 0.3
    expect, r = _closed_form(30.0, 20.0, var, 0.8, w, h)
    assert int(info["radii"][0]) == r
    torch.testing.assert_close(alpha[..., 0], expect, atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(img, expect[..., None] * torch.tensor([0.2, 0.5, 1.0]),
                               atol=2e-6, rtol=1e-5)  # fmt: skip


def test_ortho_projects_known_points_to_known_pixels():
    # Camera 10 units above the origin looking straight down (OpenCV: y down = world -y).
    vm = torch.tensor([[1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, -1.0, 10.0], [0, 0, 0, 1]])
    K = torch.tensor([[4.0, 0, 32.0], [0, 4.0, 32.0], [0, 0, 1]])  # 4 px per world unit
    pts = torch.tensor([[0.0, 0, 0], [2.0, 0, 0], [0, 3.0, 0], [-5.0, -4.0, 7.0]])
    expect = torch.tensor([[32.0, 32.0], [40.0, 32.0], [32.0, 20.0], [12.0, 48.0]])
    n = len(pts)
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1)
    scales = torch.full((n, 3), 0.3)
    img, _, info = rasterize(pts, quats, scales, torch.full((n,), 0.9), torch.eye(3)[[0, 1, 2, 0]],
                             vm, K, 64, 64, camera_model="ortho")  # fmt: skip
    torch.testing.assert_close(info["means2d"], expect)
    # Depth does not change the size of an orthographic footprint.
    assert len(set(info["radii"].tolist())) == 1
    torch.testing.assert_close(info["depths"], torch.tensor([10.0, 10.0, 10.0, 3.0]))
    for (u, v), c in zip(expect.long().tolist(), [0, 1, 2, 0], strict=False):
        # The four pixels around each projected point show that point's colour only.
        patch = img[v - 1 : v + 1, u - 1 : u + 1].reshape(4, 3)
        assert (patch.argmax(dim=1) == c).all()
        torch.testing.assert_close(patch, patch[:1].expand(4, 3))  # symmetric around the point


def test_pinhole_projects_known_points():
    K = torch.tensor([[100.0, 0, 50.0], [0, 120.0, 40.0], [0, 0, 1]])
    pts = torch.tensor([[0.0, 0, 5.0], [1.0, 0.5, 5.0], [-1.0, -1.0, 2.0]])
    expect = torch.tensor([[50.0, 40.0], [70.0, 52.0], [0.0, -20.0]])
    n = len(pts)
    _, _, info = rasterize(pts, torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                           torch.full((n, 3), 0.05), torch.full((n,), 0.5), torch.ones(n, 3),
                           torch.eye(4), K, 100, 80)  # fmt: skip
    visible = info["radii"] > 0
    assert visible.tolist() == [True, True, False]  # the third one's footprint misses the image
    torch.testing.assert_close(info["means2d"][visible], expect[visible])
