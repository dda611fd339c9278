"""Imports flow one way: API / CLI -> jobs -> stages, and jobs -> shared ground.

Every import of every module under ``service/``, ``worker/`` and ``migrations/`` counts, the
lazy ones inside functions too (they run on request paths just the same). The layers:

* stages, ``worker.*``: the pipeline; they take paths, configs and a gallery, never
  ``Settings`` or SQL, so they import nothing of ``service``;
* shared ground, ``service.config / db / models / crud`` (and the Alembic scripts): settings,
  the database session, models and queries; they import no stage and no layer above;
* jobs, ``service.jobs.*``: the Celery app, tasks and runner, wiring stages to the database;
* the API (``service.api``, ``service.uploads``): sends tasks by name and reads SQL; of the
  stages it may import only the vocabulary modules below (formats, option table, errors),
  never stage code;
* the CLI (``service.cli``, ``service.commands``): on top, runs stages locally.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Pure modules both sides share: data formats and tables, no stage code, no heavy imports.
VOCABULARY = frozenset({
    "worker", "worker.errors", "worker.options", "worker.result", "worker.geo",
    "worker.geojson", "worker.archive", "worker.images", "worker.gallery",
    "worker.gallery.files", "worker.localize", "worker.metrics",
})
GROUND = ("service.config", "service.db", "service.models", "service.crud", "service.migrations")
API = ("service.api", "service.uploads")
CLI = ("service.cli", "service.commands")
JOBS_SENDING = frozenset({"service.jobs", "service.jobs.celery_app"})  # the API sends through


def _within(module: str, prefixes: tuple[str, ...] | str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in
               ((prefixes,) if isinstance(prefixes, str) else prefixes))


def layer(module: str) -> str:
    if _within(module, "service.jobs"):
        return "jobs"
    if _within(module, GROUND):
        return "ground"
    if _within(module, API):
        return "api"
    if _within(module, CLI):
        return "cli"
    if _within(module, "worker"):
        return "vocabulary" if module in VOCABULARY else "stage"
    return "service" if module == "service" else "external"


# What each layer may import of the project (its own layer always).
ALLOWED = {
    "vocabulary": {"vocabulary"},
    "stage": {"vocabulary", "stage"},
    "ground": {"ground", "service"},
    "jobs": {"ground", "service", "vocabulary", "stage"},
    "api": {"ground", "service", "vocabulary", "api"},  # and JOBS_SENDING
    "cli": {"ground", "service", "vocabulary", "stage", "jobs", "api", "cli"},
    "service": set(),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[0] == "migrations":  # installed as service.migrations (setup.py)
        parts = ["service", "migrations", *parts[1:]]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, module) of every import in ``tree`` that can run (not those under ``if
    TYPE_CHECKING:``); ``from a import b`` names ``a.b`` when that is a module of the project."""
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If)
                   and isinstance(block.test, ast.Name) and block.test.id == "TYPE_CHECKING"
                   for stmt in block.body for n in ast.walk(stmt)}
    out = []
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = module.split(".") if is_package else module.split(".")[:-1]
                pkg = pkg[: len(pkg) - node.level + 1]
                base = ".".join([*pkg, base] if base else pkg)
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append((node.lineno, sub if _is_project_module(sub) else base))
    return list(dict.fromkeys(out))


def _is_project_module(name: str) -> bool:
    parts = name.split(".")
    if parts[:2] == ["service", "migrations"]:
        parts = ["migrations", *parts[2:]]
    base = ROOT.joinpath(*parts)
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    """Imports of ``source`` (the text of ``module``) that reach a layer it may not use."""
    own = layer(module)
    bad = []
    for line, target in imported(ast.parse(source), module, is_package):
        theirs = layer(target)
        if theirs in ("external", own):
            continue
        if own == "api" and target in JOBS_SENDING:
            continue
        if theirs not in ALLOWED[own]:
            bad.append(f"{module}:{line} ({own}) imports {target} ({theirs})")
    return bad


def project_modules() -> list[Path]:
    return sorted(p for top in ("service", "worker", "migrations")
                  for p in (ROOT / top).rglob("*.py"))


def test_every_import_flows_down() -> None:
    bad = []
    for path in project_modules():
        bad += violations(path.read_text(), module_name(path), path.name == "__init__.py")
    assert not bad, "imports reaching up or sideways:\n" + "\n".join(bad)


def test_the_check_catches_each_kind_of_reach() -> None:
    """The rules themselves: a stage reading settings, the ground importing a stage, the API
    importing the pipeline or the runner, a lazy import inside a function."""
    assert violations("from service.config import Settings\n", "worker.gallery.store")
    assert violations("from worker.localize import refinement\n", "service.crud.evaluations")
    assert violations("def f():\n    from worker.pipeline import localize_scene\n",
                      "service.api.routes.ui")
    assert violations("from service.jobs.runner import run_job\n", "service.api.main")
    assert violations("from service.api.deps import SessionDep\n", "service.jobs.runner")
    assert violations("from worker.pipeline import PipelineConfig\n", "worker.options")
    assert violations("from ..jobs.runner import run_job\n", "service.api.main")
    assert not violations("if TYPE_CHECKING:\n    from worker.gallery.store import Gallery\n",
                          "worker.gallery", is_package=True)
    assert not violations("from service.jobs.celery_app import make_celery\n",
                          "service.api.main")
    assert not violations("from service.crud import jobs\nimport numpy\n", "service.jobs.runner")
    assert not violations("from worker.result import LocalizationResult\n",
                          "service.api.routes.artefacts")


def test_every_module_has_a_layer() -> None:
    """A new top-level module must be placed in a layer here, not slip past the check."""
    unplaced = [module_name(p) for p in project_modules()
                if layer(module_name(p)) in ("external",)]
    assert not unplaced


def test_only_the_rasterizer_reaches_the_torch_twin() -> None:
    """``_torch_impl`` is the executable specification the tests compare against; pipeline code
    (the trainer) uses the shared pieces, not the reference."""
    users = [module_name(p) for p in project_modules()
             if any(t == "worker.splat._torch_impl" for _, t in
                    imported(ast.parse(p.read_text()), module_name(p), p.name == "__init__.py"))]
    assert users == ["worker.splat.rasterization"]


# Import circles allowed outside the splat package: none (the jobs layer's app, thread
# environment, job logging and reaper have their own modules). Each entry would be one circle's
# modules; a new circle, or a listed one that grew, fails the test.
KNOWN_CYCLES: frozenset[frozenset[str]] = frozenset()
# Circles inside the splat package are its own business (the numba kernels and their loaders).
CYCLES_ALLOWED_WITHIN = "worker.splat"
MAX_MODULE_LINES = 400
LONG_MODULES = frozenset({"worker/splat/_kernels.py"})  # numba kernels: one loop nest each


def import_graph() -> dict[str, set[str]]:
    """Project module -> the project modules it imports, lazy imports inside functions
    included, ``if TYPE_CHECKING:`` ones not."""
    paths = {module_name(p): p for p in project_modules()}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        targets = imported(ast.parse(path.read_text()), name, path.name == "__init__.py")
        graph[name] = {t for _, t in targets if t in paths and t != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[frozenset[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1:
                    out.append(frozenset(component))
    return out


def test_no_import_cycle_outside_the_splat_package() -> None:
    found = {c for c in cycles(import_graph())
             if not all(_within(m, CYCLES_ALLOWED_WITHIN) for m in c)}
    new = sorted(sorted(c) for c in found - KNOWN_CYCLES)
    assert not new, "import circles:\n" + "\n".join(" <-> ".join(c) for c in new)
    gone = sorted(sorted(c) for c in KNOWN_CYCLES - found)
    assert not gone, f"untangled, drop them from KNOWN_CYCLES: {gone}"


def test_the_cycle_check_finds_a_lazy_circle() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert cycles(graph) == [frozenset({"a", "b", "c"})]
    tree = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                     "    from worker.pipeline import PipelineConfig\n"
                     "def f():\n    from worker.scene import SceneRecord\n")
    assert [t for _, t in imported(tree, "worker.x", False)] == ["typing", "worker.scene"]


def test_no_module_is_too_long() -> None:
    """Past MAX_MODULE_LINES a module holds more than one room; the numba kernels are exempt."""
    long = [f"{rel} ({n} lines)" for p in project_modules()
            if (rel := p.relative_to(ROOT).as_posix()) not in LONG_MODULES
            and (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not long, f"modules over {MAX_MODULE_LINES} lines:\n" + "\n".join(long)
