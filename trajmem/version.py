"""The version of trajmem, in a module that imports nothing of trajmem (so that every layer,
storage included, can record it)."""

from __future__ import annotations

try:  # one version number: the installed distribution's (pyproject.toml)
    from importlib.metadata import PackageNotFoundError, version

    __version__ = version("trajmem")
except PackageNotFoundError:  # pragma: no cover - running from a source tree never installed
    __version__ = "0.2.0"

__all__ = ["__version__"]
