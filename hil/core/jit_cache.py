"""Keep numba's on-disk cache honest: one cache directory per version of our sources.

numba invalidates a cached function only when *its own* file changes; a caller in
another file (the real-time loop calling the kernel's tick, say) would keep running
the old compiled callee after an edit or an upgrade. Keying the cache directory by a
hash of every source file of the three packages makes any change start a fresh,
consistent cache, and an unchanged install keeps its warm start. This must run before
numba is imported, so every package's ``__init__`` calls :func:`configure`; a
``NUMBA_CACHE_DIR`` set by the user wins.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

_done = False
PACKAGES = ("hil", "drivers", "firmware_sim")


def source_digest(root: Path) -> str:
    """sha256 over the relative paths and bytes of every .py file of our packages."""
    h = hashlib.sha256()
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def configure() -> str | None:
    """Point NUMBA_CACHE_DIR at this source version's cache (idempotent); returns it."""
    global _done
    if _done or "NUMBA_CACHE_DIR" in os.environ:
        _done = True
        return os.environ.get("NUMBA_CACHE_DIR")
    root = Path(__file__).resolve().parents[2]  # hil/core/jit_cache.py -> the checkout
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    path = Path(base) / "robobee-hil" / "numba" / source_digest(root)
    try:
        path.mkdir(parents=True, exist_ok=True)
        os.utime(path)
        _prune(path.parent, keep=KEEP_VERSIONS)
    except OSError:
        _done = True
        return None  # unwritable home: numba falls back to its default locations
    os.environ["NUMBA_CACHE_DIR"] = str(path)
    _done = True
    return str(path)


KEEP_VERSIONS = 3


def _prune(parent: Path, keep: int) -> None:
    """Drop all but the ``keep`` most recently used source versions' caches."""
    import shutil

    dirs = sorted((d for d in parent.iterdir() if d.is_dir()),
                  key=lambda d: d.stat().st_mtime, reverse=True)
    for d in dirs[keep:]:
        shutil.rmtree(d, ignore_errors=True)
