"""No function outside the numba kernels is longer than MAX_LINES: past that a function is a
pipeline of its own, and its stages deserve names (the kernels are exempt: one loop nest each,
kept whole so the compiler sees it)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 80


def _long_functions(source: str) -> list[tuple[str, int]]:
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            n = node.end_lineno - node.lineno + 1  # type: ignore[operator]
            numba = any("njit" in ast.unparse(d) for d in node.decorator_list)
            if n > MAX_LINES and not numba:
                out.append((node.name, n))
    return out


def test_no_function_is_too_long() -> None:
    long = [f"{p.relative_to(ROOT)}:{name} ({n} lines)"
            for top in ("service", "worker", "migrations", "bench")
            for p in sorted((ROOT / top).rglob("*.py"))
            for name, n in _long_functions(p.read_text())]
    assert not long, f"functions over {MAX_LINES} lines:\n" + "\n".join(long)


def test_the_check_counts_lines_and_exempts_kernels() -> None:
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_LINES))
    assert _long_functions(f"def f():\n{body}\n") == [("f", MAX_LINES + 1)]
    assert _long_functions(f"@njit(cache=True)\ndef f():\n{body}\n") == []
    assert _long_functions("def f():\n    return 1\n") == []
