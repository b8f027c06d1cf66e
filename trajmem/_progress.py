"""Progress bars that behave like tqdm's own: ``progress=False`` hides them; otherwise
``TQDM_DISABLE`` decides where set, and without it tqdm shows bars only on a terminal (none in
non-interactive logs)."""

from __future__ import annotations

import os


def bar_disable(progress: bool) -> bool | None:
    """tqdm's ``disable=`` for a call with ``progress``."""
    if not progress:
        return True
    env = os.environ.get("TQDM_DISABLE")
    if env is not None:
        return env.strip().lower() not in ("", "0", "false", "no")
    return None  # tqdm: no bar where the output is not a terminal
