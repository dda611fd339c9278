"""Degenerate scenes, bad arguments, lazy compilation, the gsplat backend's missing-package error."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch

from tests.splat.conftest import random_scene
from worker.splat import rasterize

K = torch.tensor([[50.0, 0, 20.0], [0, 50.0, 15.0], [0, 0, 1]])
KO = torch.tensor([[10.0, 0, 20.0], [0, 10.0, 15.0], [0, 0, 1]])


def _grads(params, model="pinhole", backend="cpu", vm=None, bg=None):
    leaves = [p.clone().requires_grad_(True) for p in params]
    vm = torch.eye(4) if vm is None else vm
    k = K if model == "pinhole" else KO
    img, alpha, info = rasterize(*leaves, vm, k, 40, 30, camera_model=model, background=bg,
                                 backend=backend)  # fmt: skip
    (img.sum() + alpha.sum()).backward()
    return img, alpha, info, [p.grad for p in leaves]


@pytest.mark.parametrize("backend", ["cpu", "torch"])
@pytest.mark.parametrize("model", ["pinhole", "ortho"])
def test_empty_scene(model, backend):
    empty = (torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0),
             torch.zeros(0, 3))  # fmt: skip
    bg = torch.tensor([0.1, 0.2, 0.3])
    img, alpha, info, grads = _grads(empty, model, backend, bg=bg)
    assert img.shape == (30, 40, 3) and alpha.shape == (30, 40, 1)
    assert float(alpha.detach().abs().max()) == 0
    torch.testing.assert_close(img, bg.expand(30, 40, 3))
    assert info["n_visible"] == 0
    assert all(g.shape[0] == 0 for g in grads)


@pytest.mark.parametrize("model", ["pinhole", "ortho"])
@pytest.mark.parametrize("where", ["behind", "beside", "near-plane"])
def test_all_culled_gives_zero_image_and_zero_grads(model, where):
    params = list(random_scene(60, 5, depth=4.0, spread=0.3))
    if where == "behind":
        params[0] = params[0] * torch.tensor([1.0, 1.0, -1.0])  # z in [-5, -3]
    elif where == "beside":
        params[0] = params[0] + torch.tensor([200.0, 0.0, 0.0])
    else:
        params[0][:, 2] = 0.005  # in front of the camera but closer than near_plane
    for backend in ("cpu", "torch"):
        img, alpha, info, grads = _grads(params, model, backend)
        assert info["n_visible"] == 0
        assert float(img.detach().abs().max()) == 0 == float(alpha.detach().abs().max())
        for g in grads:
            assert torch.isfinite(g).all() and float(g.abs().max()) == 0


def test_gaussians_behind_camera_are_ignored_among_visible_ones():
    front = list(random_scene(40, 8))
    behind = list(random_scene(40, 9))
    behind[0] = behind[0] * torch.tensor([1.0, 1.0, -1.0])
    mixed = [torch.cat([a, b]) for a, b in zip(front, behind, strict=False)]
    img_f, _, _, _ = _grads(front)
    img_m, _, info, grads = _grads(mixed)
    torch.testing.assert_close(img_m, img_f)
    assert float(sum(g[40:].abs().sum() for g in grads)) == 0
    assert info["n_visible"] == int((info["radii"][:40] > 0).sum())


def _args():
    return list(random_scene(5, 0)) + [torch.eye(4), K, 40, 30]


@pytest.mark.parametrize(
    ("index", "value", "match"),
    [
        (0, torch.zeros(5, 2), "means must have shape"),
        (1, torch.zeros(4, 4), r"quats must have shape \[5, 4\]"),
        (2, torch.zeros(5, 3, dtype=torch.int64), "floating-point"),
        (3, torch.zeros(5, 1), "opacities must have shape"),
        (4, torch.zeros(5), "colors must have shape"),
        (5, torch.eye(3), "viewmat"),
        (6, torch.eye(4), "K must have shape"),
        (6, torch.zeros(3, 3), "positive fx"),
        (7, 0, "width must be a positive int"),
        (8, 2.5, "height must be a positive int"),
        (0, [[0.0, 0.0, 1.0]] * 5, "must be a torch.Tensor"),
    ],
)
def test_bad_arguments_raise_value_error(index, value, match):
    args = _args()
    args[index] = value
    with pytest.raises(ValueError, match=match):
        rasterize(*args)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"camera_model": "fisheye"}, "camera_model"),
        ({"backend": "opencl"}, "backend"),
        ({"background": torch.zeros(4)}, "background"),
        ({"near_plane": 0.0}, "near_plane"),
    ],
)
def test_bad_options_raise_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        rasterize(*_args(), **kwargs)


def test_gsplat_backend_reports_missing_package():
    pytest.importorskip("torch")
    try:
        import gsplat  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("gsplat is installed")
    with pytest.raises(RuntimeError, match="needs the gsplat package"):
        rasterize(*_args(), backend="gsplat")


def test_import_compiles_nothing():
    code = textwrap.dedent(
        """
        import sys, time
        t = time.perf_counter()
        import worker.splat
        elapsed = time.perf_counter() - t
        assert "numba" not in sys.modules, "importing worker.splat imported numba"
        import worker.splat._kernels as kn
        from numba.core.registry import CPUDispatcher
        jitted = [v for v in vars(kn).values() if isinstance(v, CPUDispatcher)]
        assert len(jitted) >= 6
        assert all(not d.signatures for d in jitted), [d.__name__ for d in jitted if d.signatures]
        print(elapsed)
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert float(out.stdout.strip()) < 15.0  # dominated by `import torch`; no compilation
