"""Moved to :mod:`trajmem_models.scene.scene` (the domain model has its own package); this module
keeps the old import path working."""

from ..scene.scene import *  # noqa: F403
