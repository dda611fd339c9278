"""Device plumbing of the trainer and the extractors, on a CPU-only machine.

The CUDA path itself (gsplat) is exercised by bench/gpu_check.py on a GPU; here: the CPU stays
the default, "cpu"/"auto" resolve to it without CUDA, and asking for CUDA without it is a clear
error raised before any work.
"""

from __future__ import annotations

import math

import pytest
import torch

from worker.splat import (
    GaussianModel,
    TrainConfig,
    TrainView,
    intrinsics,
    look_at,
    rasterize,
    train,
)
from worker.splat.trainer import resolve_device

no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-CUDA behaviour")


def _views(n: int = 4, size: int = 32) -> tuple[list[TrainView], GaussianModel]:
    g = torch.Generator().manual_seed(0)
    means = torch.rand(300, 3, generator=g) * 2 - 1
    means[:, 2] *= 0.1
    colors = torch.rand(300, 3, generator=g)
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(300, 1)
    scales = torch.full((300, 3), 0.06)
    opac = torch.full((300,), 0.9)
    K = intrinsics(30.0, 30.0, size / 2, size / 2)
    views = []
    for i in range(n):
        a = 2 * math.pi * i / n
        vm = look_at(torch.tensor([2.0 * math.cos(a), 2.0 * math.sin(a), 2.0]), torch.zeros(3))
        with torch.no_grad():
            img, _, _ = rasterize(means, quats, scales, opac, colors, vm, K, size, size)
        views.append(TrainView(img, vm, K, size, size))
    init = GaussianModel.from_points(means[::3].numpy(), colors[::3].numpy())
    return views, init


def _same(a: GaussianModel, b: GaussianModel) -> None:
    for k, t in a.params().items():
        assert t.device.type == "cpu"
        assert torch.equal(t, b.params()[k]), k


def test_cpu_is_the_default_and_auto_means_cpu_without_cuda() -> None:
    assert TrainConfig().device == "cpu"
    assert resolve_device("cpu") == torch.device("cpu")
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")
    views, init = _views()
    cfg = TrainConfig(iterations=40, densify_from=5, densify_interval=20, max_gaussians=400)
    base = train(views, init, cfg)
    _same(base, train(views, init, TrainConfig(**{**cfg.__dict__, "device": "cpu"})))
    if not torch.cuda.is_available():
        _same(base, train(views, init, TrainConfig(**{**cfg.__dict__, "device": "auto"})))
    # The initial model was not moved or modified.
    assert init.means.device.type == "cpu" and init.num_gaussians == 100


@no_cuda
def test_cuda_without_cuda_is_a_clear_error_before_any_work() -> None:
    views, init = _views(2)
    calls: list[int] = []
    for dev in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match="CUDA is not available.*device='cpu'"):
            train(views, init, TrainConfig(iterations=5, device=dev),
                  progress=lambda *a: calls.append(1))  # fmt: skip
    assert calls == []


@pytest.mark.parametrize("bad", ["gpu", "tpu:0", "", "cuda:x"])
def test_unknown_devices_are_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="device must be"):
        resolve_device(bad)


@no_cuda
def test_extractors_refuse_cuda_without_it_and_auto_picks_cpu() -> None:
    from worker.features import ExtractorError, get_extractor

    assert get_extractor("offline", device="auto").device == "cpu"
    with pytest.raises(ExtractorError, match="device"):
        get_extractor("offline", device="tpu")
    with pytest.raises(ExtractorError, match="CUDA is not available"):
        get_extractor("dinov2_vits14", device="cuda")
