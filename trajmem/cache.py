"""The cache directory for derived artifacts (trained weights, caches): never the repository.

``$TRAJMEM_CACHE``, else ``~/.cache/trajmem``.
"""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir(*parts: str) -> Path:
    root = Path(os.environ.get("TRAJMEM_CACHE", Path.home() / ".cache" / "trajmem")).expanduser()
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path
