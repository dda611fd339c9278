"""A cache folder numba can write to, for the kernels compiled with ``cache=True``.

numba caches next to a kernel's source (``__pycache__``) or in the user's cache folder, and
raises at import of any ``cache=True`` kernel when it can write to neither: a root-owned
install run by a service user without a writable home, as in our Docker image. Then a folder
under the system's temporary one is used instead. ``NUMBA_CACHE_DIR`` still takes precedence.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _writable(folder: Path) -> bool:
    """The test numba's cache locators make: the folder can be created and written to."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def fallback_dir(source_dir: Path, user_cache: Path, temp: Path) -> Path | None:
    """Where the kernels of ``source_dir`` must be cached: None when numba's own places (that
    folder's ``__pycache__``, then ``user_cache``) can be written."""
    if _writable(source_dir / "__pycache__") or _writable(user_cache):
        return None
    return temp / f"geoloc-numba-{os.getuid()}"


def ensure_cache_dir(source_file: str) -> None:
    """Call before the ``cache=True`` kernels of the module ``source_file`` are defined."""
    import numba
    from numba.misc.appdirs import AppDirs

    if numba.config.CACHE_DIR:  # NUMBA_CACHE_DIR, or an earlier call's fallback
        return
    user_cache = Path(AppDirs(appname="numba", appauthor=False).user_cache_dir)
    folder = fallback_dir(Path(source_file).parent, user_cache, Path(tempfile.gettempdir()))
    if folder is not None:
        numba.config.CACHE_DIR = str(folder)
