"""The cache directory for derived artifacts (trained weights, caches, labels): never the
repository.

``$TRAJMEM_CACHE`` first, else the platform's user cache directory through ``platformdirs``
(``$XDG_CACHE_HOME/trajmem``, by default ``~/.cache/trajmem`` on Linux, ``~/Library/Caches/trajmem``
on macOS, ``%LOCALAPPDATA%\\trajmem\\Cache`` on Windows).
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    """The root of trajmem's cache (not created)."""
    env = os.environ.get("TRAJMEM_CACHE")
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("trajmem", appauthor=False))


def cache_dir(*parts: str, create: bool = True) -> Path:
    """``cache_root() / parts``; created unless ``create=False`` (for a destination that the
    writer creates itself, so that a failed run leaves no empty folder)."""
    path = cache_root().joinpath(*parts)
    if create:
        path.mkdir(parents=True, exist_ok=True)
    return path
