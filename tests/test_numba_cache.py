"""numba's kernel cache where neither the package folder nor the user's cache can be written
(a root-owned install run by a service user, as in the Docker image): numba raises at import of
every ``cache=True`` kernel unless it is given a folder (worker.numba_cache)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from worker.numba_cache import fallback_dir

ROOT = Path(__file__).resolve().parents[1]

# A kernel module whose folder's __pycache__ is a file: unwritable even for root.
KERNEL_MODULE = """
{guard}
from numba import njit

@njit(cache=True)
def add_one(x):
    return x + 1

print(add_one(41))
"""


def _blocked(tmp_path: Path) -> Path:
    """A path nothing can be created under: its parent is a regular file."""
    (tmp_path / "file").write_text("")
    return tmp_path / "file" / "cache"


def test_no_fallback_while_numba_can_write_beside_the_source(tmp_path: Path) -> None:
    assert fallback_dir(tmp_path / "pkg", _blocked(tmp_path), tmp_path / "tmp") is None
    assert (tmp_path / "pkg" / "__pycache__").is_dir()


def test_no_fallback_while_the_user_cache_is_writable(tmp_path: Path) -> None:
    source = tmp_path / "pkg"
    source.mkdir()
    (source / "__pycache__").write_text("")  # a file where numba wants its folder
    assert fallback_dir(source, tmp_path / "user", tmp_path / "tmp") is None


def test_fallback_under_the_temporary_folder_when_neither_is(tmp_path: Path) -> None:
    got = fallback_dir(_blocked(tmp_path) / "pkg", _blocked(tmp_path), tmp_path / "tmp")
    assert got == tmp_path / "tmp" / f"geoloc-numba-{os.getuid()}"


def _run_kernel_module(tmp_path: Path, guard: str) -> subprocess.CompletedProcess[str]:
    pkg = tmp_path / "kernels"
    pkg.mkdir(parents=True)
    (pkg / "__pycache__").write_text("")
    (pkg / "mod.py").write_text(KERNEL_MODULE.format(guard=guard))
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(_blocked(tmp_path)), HOME=str(_blocked(tmp_path)),
               TMPDIR=str(tmp_path / "tmp"), PYTHONPATH=f"{pkg}{os.pathsep}{ROOT}")
    (tmp_path / "tmp").mkdir()
    return subprocess.run([sys.executable, "-c", "import mod"], env=env, capture_output=True,
                          text=True, timeout=120, cwd=tmp_path)


def test_a_cached_kernel_imports_and_caches_where_numba_alone_raises(tmp_path: Path) -> None:
    bare = _run_kernel_module(tmp_path / "bare", "")
    assert bare.returncode != 0 and "no locator available" in bare.stderr
    guarded = _run_kernel_module(
        tmp_path / "guarded", "from worker.numba_cache import ensure_cache_dir\n"
                              "ensure_cache_dir(__file__)")
    assert guarded.returncode == 0, guarded.stderr
    assert guarded.stdout.strip() == "42"
    cache = tmp_path / "guarded" / "tmp" / f"geoloc-numba-{os.getuid()}"
    assert any(p.suffix == ".nbi" for p in cache.rglob("*")), "the kernel was not cached"
