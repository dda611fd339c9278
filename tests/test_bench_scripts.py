"""The benchmarks are not run by the suite (they take minutes to hours), so a rename in the code
they call would only show when someone runs them: every name a bench script imports, and every
attribute it reads off an imported module, must exist."""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"
OURS = ("worker", "service")


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:
        return False


def missing_names(source: str) -> list[str]:
    """``module.name`` for each imported name or module attribute of ours that does not exist."""
    tree = ast.parse(source)
    aliases: dict[str, str] = {}  # local name -> module it stands for
    missing: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname and a.name.startswith(OURS):
                    aliases[a.asname] = a.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module \
                and node.module.startswith(OURS):
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if _is_module(full):
                    aliases[a.asname or a.name] = full
                elif not hasattr(importlib.import_module(node.module), a.name):
                    missing.append(full)
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                and node.value.id in aliases:
            mod = aliases[node.value.id]
            if not hasattr(importlib.import_module(mod), node.attr):
                missing.append(f"{mod}.{node.attr}")
    return sorted(set(missing))


@pytest.mark.parametrize("script", sorted(p.name for p in BENCH.glob("*.py")))
def test_bench_script_calls_names_that_exist(script: str) -> None:
    assert missing_names((BENCH / script).read_text()) == []


def test_a_moved_function_is_caught() -> None:
    # What broke bench/evaluate_throughput.py once: summarize moved out of the crud module.
    src = ("from service.crud import evaluations as eval_crud\n"
           "from worker.splat import no_such_function\n"
           "eval_crud.summarize(None)\n")
    assert missing_names(src) == ["service.crud.evaluations.summarize",
                                  "worker.splat.no_such_function"]
