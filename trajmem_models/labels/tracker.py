"""Moved to :mod:`trajmem_models.dynamics.tracker`; this module keeps the old import path working."""

from ..dynamics.tracker import *  # noqa: F403
