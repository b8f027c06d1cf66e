"""Moved to :mod:`trajmem_models.scene.vehicle` (the domain model has its own package); this module
keeps the old import path working."""

from ..scene.vehicle import *  # noqa: F403
