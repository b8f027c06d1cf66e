"""Optional dependencies: imported on use, and when missing a :class:`ConfigError` that names
the extra to install (never a bare ImportError from deep inside a call)."""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import ConfigError


def require(module: str, extra: str, what: str) -> ModuleType:
    """``import module``, or a :class:`ConfigError` saying that ``what`` needs ``trajmem[extra]``."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ConfigError(
            f"{what} needs {module.split('.')[0]} (not installed): pip install 'trajmem[{extra}]'"
        ) from None
