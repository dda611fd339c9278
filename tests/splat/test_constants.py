"""The rasterizer constants live in ``worker.splat.constants`` alone: every backend reads them
from there (no second definition that could drift), and gsplat is called with them."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from worker.splat import _cpu, _kernels, _torch_impl, constants

SPLAT = Path(constants.__file__).parent
NAMES = ("TILE", "ALPHA_MAX", "ALPHA_MIN", "T_EPS", "EPS2D", "FOV_CLAMP")
BACKENDS = ("_kernels.py", "_cpu.py", "_torch_impl.py", "_gsplat.py", "_train_kernels.py",
            "rasterization.py")


@pytest.mark.parametrize("name", BACKENDS)
def test_no_backend_defines_its_own(name: str) -> None:
    tree = ast.parse((SPLAT / name).read_text())
    assigned = {t.id for node in tree.body if isinstance(node, ast.Assign | ast.AnnAssign)
                for t in (node.targets if isinstance(node, ast.Assign) else [node.target])
                if isinstance(t, ast.Name)}
    assert not assigned & set(NAMES), f"{name} redefines {sorted(assigned & set(NAMES))}"


def test_backends_see_the_shared_values() -> None:
    direct = tuple(n for n in NAMES if n != "FOV_CLAMP")
    for mod, names in ((_kernels, direct), (_torch_impl, direct), (_cpu, ("TILE",))):
        for n in names:
            assert getattr(mod, n) == getattr(constants, n), (mod.__name__, n)
    # FOV_CLAMP reaches both through the one function that uses it.
    assert _kernels.fov_limits is constants.fov_limits
    assert _torch_impl.fov_limits is constants.fov_limits


def test_gsplat_is_called_with_the_shared_values() -> None:
    tree = ast.parse((SPLAT / "_gsplat.py").read_text())
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)
             and isinstance(n.func, ast.Attribute) and n.func.attr == "rasterization"]
    assert len(calls) == 1
    kw = {k.arg: k.value for k in calls[0].keywords}
    assert isinstance(kw["eps2d"], ast.Name) and kw["eps2d"].id == "EPS2D"
    assert isinstance(kw["tile_size"], ast.Name) and kw["tile_size"].id == "TILE"
