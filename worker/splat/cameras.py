"""Small camera helpers (OpenCV convention: x right, y down, z forward; world-to-camera viewmats)."""

from __future__ import annotations

import torch


def look_at(
    eye: torch.Tensor,  # [3]
    target: torch.Tensor,  # [3]
    up: torch.Tensor | None = None,  # [3], world up; default +z
) -> torch.Tensor:  # [4, 4]
    """World-to-camera matrix of a camera at ``eye`` looking at ``target``."""
    eye = eye.to(torch.float64)
    target = target.to(torch.float64)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) if up is None else up.double()
    fwd = torch.nn.functional.normalize(target - eye, dim=0)
    right = torch.linalg.cross(fwd, up)
    if float(right.norm()) < 1e-9:  # looking along `up`: any perpendicular right axis will do
        right = torch.linalg.cross(fwd, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    right = torch.nn.functional.normalize(right, dim=0)
    down = torch.linalg.cross(fwd, right)
    rot = torch.stack([right, down, fwd])
    view = torch.eye(4, dtype=torch.float64)
    view[:3, :3] = rot
    view[:3, 3] = -rot @ eye
    return view.to(torch.float32)


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:  # [3, 3]
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float32)


def camera_centre(viewmat: torch.Tensor) -> torch.Tensor:  # [4, 4] -> [3]
    rot = viewmat[:3, :3]
    return -rot.T @ viewmat[:3, 3]
