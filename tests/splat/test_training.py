"""Trainer end to end on a tiny synthetic scene, plus model initialisation and .ply round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from worker.splat import (
    GaussianModel,
    TrainConfig,
    TrainView,
    intrinsics,
    look_at,
    psnr,
    rasterize,
    train,
)


def _scene(n: int = 900) -> dict[str, torch.Tensor]:
    """A 2 x 2 textured ground plane made of flat ground-truth Gaussians, plus one block.

    Ground truth is rendered by the compiled backend (test_gradients checks it against the
    reference) because the reference would dominate this test's run time.
    """
    side = int(math.sqrt(n))
    g = (torch.arange(side) + 0.5) / side * 2 - 1
    gx, gy = torch.meshgrid(g, g, indexing="ij")
    means = torch.stack([gx.ravel(), gy.ravel(), torch.zeros(side * side)], 1)
    colors = torch.stack([0.5 + 0.4 * torch.sin(3 * means[:, 0]),
                          0.5 + 0.4 * torch.cos(4 * means[:, 1]),
                          0.5 + 0.3 * torch.sign(torch.sin(5 * means[:, 0] * means[:, 1]))], 1)  # fmt: skip
    block = means[(means[:, 0].abs() < 0.3) & (means[:, 1].abs() < 0.3)].clone()
    block[:, 2] = 0.3
    means = torch.cat([means, block])
    colors = torch.cat([colors, torch.tensor([[0.9, 0.2, 0.2]]).expand(len(block), 3)])
    k = len(means)
    sp = 2.0 / side
    return {
        "means": means,
        "quats": torch.tensor([[1.0, 0, 0, 0]]).repeat(k, 1),
        "scales": torch.tensor([[sp * 0.7, sp * 0.7, sp * 0.1]]).repeat(k, 1),
        "opacities": torch.full((k,), 0.95),
        "colors": colors.clamp(0, 1),
    }


def _views(scene: dict[str, torch.Tensor], n: int, phase: float, size: int = 48) -> list[TrainView]:
    K = intrinsics(40.0, 40.0, size / 2, size / 2)
    out = []
    for i in range(n):
        a = 2 * math.pi * (i + phase) / n
        vm = look_at(torch.tensor([2.0 * math.cos(a), 2.0 * math.sin(a), 2.0]), torch.zeros(3))
        with torch.no_grad():
            img, _, _ = rasterize(scene["means"], scene["quats"], scene["scales"],
                                  scene["opacities"], scene["colors"], vm, K, size, size,
                                  backend="cpu")  # fmt: skip
        out.append(TrainView(img, vm, K, size, size))
    # One top-down orthographic view: the trainer handles both camera models.
    vm = look_at(torch.tensor([0.0, 0.0, 3.0]), torch.zeros(3), up=torch.tensor([0.0, 1.0, 0.0]))
    Ko = intrinsics(size / 2.4, size / 2.4, size / 2, size / 2)
    with torch.no_grad():
        img, _, _ = rasterize(*(scene[k] for k in ("means", "quats", "scales", "opacities",
                                                   "colors")),
                              vm, Ko, size, size, camera_model="ortho", backend="cpu")  # fmt: skip
    out.append(TrainView(img, vm, Ko, size, size, camera_model="ortho"))
    return out


@pytest.fixture(scope="module")
def scene_and_views():
    scene = _scene()
    return scene, _views(scene, 10, 0.0), _views(scene, 3, 0.5)


def test_training_lowers_loss_and_generalises(scene_and_views):
    scene, train_views, test_views = scene_and_views
    rng = np.random.default_rng(0)
    idx = rng.choice(len(scene["means"]), 300, replace=False)
    xyz = scene["means"][idx].numpy() + 0.01 * rng.standard_normal((300, 3))
    init = GaussianModel.from_points(xyz, scene["colors"][idx].numpy(), max_sh_degree=1)
    losses: list[float] = []
    cfg = TrainConfig(iterations=300, sh_degree=1)
    model = train(train_views, init, cfg, progress=lambda i, loss, n: losses.append(loss))
    assert len(losses) == 300
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:20])
    assert model.num_gaussians != init.num_gaussians  # densification ran
    assert model.sh_degree == 1

    def score(m: GaussianModel) -> float:
        with torch.no_grad():
            return float(np.mean([psnr(m.render(v.viewmat, v.K, v.width, v.height,
                                                 v.camera_model)[0], v.image)
                                  for v in test_views]))  # fmt: skip

    before, after = score(init), score(model)
    assert after > 24.0, (before, after)
    assert after > before + 5.0


def test_stop_is_asked_after_densification_and_ends_training(scene_and_views):
    scene, train_views, _ = scene_and_views
    rng = np.random.default_rng(1)
    idx = rng.choice(len(scene["means"]), 200, replace=False)
    init = GaussianModel.from_points(scene["means"][idx].numpy(), scene["colors"][idx].numpy())
    cfg = TrainConfig(iterations=120, sh_degree=0, stop_check_every=10)
    asked: list[tuple[int, int]] = []
    seen: list[int] = []

    def stop(it: int, model: GaussianModel) -> bool:
        asked.append((it, model.num_gaussians))
        return it >= 90

    model = train(train_views, init, cfg, progress=lambda i, loss, n: seen.append(i), stop=stop)
    until = cfg.resolved()["densify_until"]
    assert [it for it, _ in asked] == list(range(10 * math.ceil(until / 10), 91, 10))
    assert seen[-1] == 90 and max(seen) == 90  # ended at the step that said stop
    assert asked[-1][1] == model.num_gaussians
    with pytest.raises(ValueError, match="stop_check_every"):
        train(train_views, init, TrainConfig(iterations=2, stop_check_every=0))


def test_from_points_initialisation():
    xyz = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0], [1.0, 1.0, 1.0]])
    rgb = np.full((5, 3), 0.75)
    m = GaussianModel.from_points(xyz, rgb)
    # Point 0: neighbours at distances 1, sqrt(3), 2 -> RMS = sqrt((1 + 3 + 4) / 3).
    torch.testing.assert_close(torch.exp(m.log_scales[0]), torch.full((3,), math.sqrt(8 / 3)))
    torch.testing.assert_close(torch.sigmoid(m.logit_opacities), torch.full((5,), 0.1))
    torch.testing.assert_close(m.quats, torch.tensor([[1.0, 0, 0, 0]]).repeat(5, 1))
    colors = m.colors(torch.eye(4))
    torch.testing.assert_close(colors, torch.full((5, 3), 0.75))
    assert m.sh_rest.shape == (5, 15, 3)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        GaussianModel.from_points(xyz[:, :2], rgb)


@pytest.mark.parametrize("degree", [0, 3])
def test_ply_round_trip(tmp_path, degree):
    gen = torch.Generator().manual_seed(degree)
    n, k = 50, (degree + 1) ** 2
    m = GaussianModel(
        means=torch.randn(n, 3, generator=gen),
        quats=torch.randn(n, 4, generator=gen),
        log_scales=torch.randn(n, 3, generator=gen) - 3,
        logit_opacities=torch.randn(n, generator=gen),
        sh_dc=torch.randn(n, 1, 3, generator=gen),
        sh_rest=torch.randn(n, k - 1, 3, generator=gen),
        sh_degree=degree,
    )
    path = tmp_path / "scene.ply"
    m.save_ply(path)
    back = GaussianModel.load_ply(path)
    for name, t in m.params().items():
        torch.testing.assert_close(back.params()[name], t, atol=0, rtol=0, msg=name)
    assert back.sh_degree == degree

    from plyfile import PlyData

    props = [p.name for p in PlyData.read(str(path))["vertex"].properties]
    expect = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
              + [f"f_rest_{i}" for i in range(3 * (k - 1))]
              + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])  # fmt: skip
    assert props == expect
    if degree == 3:  # 3DGS stores f_rest channel-major: all red coefficients first
        v = PlyData.read(str(path))["vertex"]
        assert float(v["f_rest_1"][0]) == float(m.sh_rest[0, 1, 0])
        assert float(v["f_rest_15"][0]) == float(m.sh_rest[0, 0, 1])


def test_fused_adam_matches_torch_arithmetic():
    """The numba Adam step (float32 CPU tensors) against the torch ops (float64 path)."""
    from worker.splat.density import Adam

    gen = torch.Generator().manual_seed(0)
    p0 = {"a": torch.randn(1000, 3, generator=gen), "b": torch.randn(1000, 15, 3, generator=gen)}
    lrs = {"a": 1e-2, "b": 3e-3}
    fused = Adam({k: v.clone().requires_grad_(True) for k, v in p0.items()}, dict(lrs))
    ref = Adam({k: v.double().requires_grad_(True) for k, v in p0.items()}, dict(lrs))
    for _ in range(5):
        grads = {k: torch.randn(v.shape, generator=gen) for k, v in p0.items()}
        for opt, dt in ((fused, torch.float32), (ref, torch.float64)):
            for k, g in grads.items():
                opt.params[k].grad = g.to(dt)
            opt.step()
    for k in p0:
        moved = (ref.params[k].detach() - p0[k].double()).abs().max()
        assert float(moved) > 1e-3
        torch.testing.assert_close(fused.params[k].detach().double(), ref.params[k].detach(),
                                   atol=1e-6, rtol=1e-5)  # fmt: skip
        assert fused.params[k].grad is None
