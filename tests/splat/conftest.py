from __future__ import annotations

import math

import pytest
import torch


def rot_x(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def random_scene(
    n: int,
    seed: int,
    depth: float = 4.0,
    spread: float = 0.6,
    opacity_lo: float = 0.05,
    size: float = 1.0,
) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * spread + torch.tensor([0.0, 0.0, depth])
    quats = torch.randn(n, 4, generator=g)
    scales = (torch.rand(n, 3, generator=g) * 0.1 + 0.02) * size
    opacities = torch.rand(n, generator=g) * (0.95 - opacity_lo) + opacity_lo
    colors = torch.rand(n, 3, generator=g)
    return means, quats, scales, opacities, colors


@pytest.fixture
def camera() -> dict[str, object]:
    """A slightly rotated and translated camera on a 70x50 image (partial edge tiles)."""
    vm = torch.eye(4)
    vm[:3, :3] = rot_x(0.1)
    vm[:3, 3] = torch.tensor([0.1, -0.2, 0.3])
    return {
        "viewmat": vm,
        "width": 70,
        "height": 50,
        "K_pinhole": torch.tensor([[60.0, 0, 35.0], [0, 60.0, 25.0], [0, 0, 1]]),
        "K_ortho": torch.tensor([[25.0, 0, 35.0], [0, 25.0, 25.0], [0, 0, 1]]),
    }
