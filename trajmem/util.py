"""Helpers for scripts and add-ons built on trajmem (public, stable; ``trajmem_models`` uses
these, never trajmem's private modules): what an extra installs and a one-line exit when it is
missing, importing an optional package with the extra named (:func:`require`), tqdm's
``disable=`` for a ``progress`` flag (:func:`bar_disable`) and atomic file writes
(:func:`write_file`, :func:`write_text`)."""

from __future__ import annotations

import importlib.util
import sys

from ._optional import require
from ._progress import bar_disable
from .errors import ConfigError
from .storage.atomic import write_file, write_text

#: the importable modules each extra provides (what a script that needs the extra imports)
EXTRA_MODULES: dict[str, tuple[str, ...]] = {
    "torch": ("torch", "safetensors"),
    "faiss": ("faiss",),
    "plots": ("matplotlib",),
    "reduced": ("sklearn",),
    "models": ("torch", "safetensors", "matplotlib", "sklearn", "transformers", "shapely", "scipy"),
    "sim": ("highway_env", "shapely"),
    "av2": ("av2", "pyarrow"),
    "dask": ("distributed", "zarr", "fsspec"),
}


def missing_extra(*extras: str) -> tuple[str, str] | None:
    """``(extra, module)`` of the first module of ``extras`` that is not installed, else ``None``."""
    for extra in extras:
        if extra not in EXTRA_MODULES:
            raise ConfigError(f"unknown extra {extra!r}: one of {', '.join(EXTRA_MODULES)}")
        for module in EXTRA_MODULES[extra]:
            if sys.modules.get(module, "") is None or (
                module not in sys.modules and importlib.util.find_spec(module) is None
            ):
                return extra, module
    return None


def require_extras(what: str, *extras: str) -> None:
    """Raise :class:`ConfigError` naming the extra to install when one of ``extras`` is missing."""
    gap = missing_extra(*extras)
    if gap is not None:
        raise ConfigError(f"{what} needs {gap[1]} (not installed): pip install 'trajmem[{gap[0]}]'")


def exit_without(what: str, *extras: str) -> None:
    """For scripts: print the :class:`ConfigError` of :func:`require_extras` as one line on
    stderr and exit with code 2 (no traceback)."""
    try:
        require_extras(what, *extras)
    except ConfigError as exc:
        print(f"ConfigError: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


__all__ = [
    "EXTRA_MODULES",
    "bar_disable",
    "exit_without",
    "missing_extra",
    "require",
    "require_extras",
    "write_file",
    "write_text",
]
