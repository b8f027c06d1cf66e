"""Moved to :mod:`trajmem_models.dynamics.comfort`; this module keeps the old import path working."""

from ..dynamics.comfort import *  # noqa: F403
