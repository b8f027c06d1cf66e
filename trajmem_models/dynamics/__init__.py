"""Vehicle dynamics: NAVSIM's tracker (LQR on a kinematic bicycle model, 10 Hz) that turns a
proposal into the states it would drive, and the comfort terms of those states. Built on the
domain model (:mod:`trajmem_models.scene`), below the labels."""

from __future__ import annotations

from .comfort import comfort_terms, is_comfortable
from .tracker import DT, N_STATE, STATE, Track, initial_state, reference, simulate, track

__all__ = [
    "DT",
    "N_STATE",
    "STATE",
    "Track",
    "comfort_terms",
    "initial_state",
    "is_comfortable",
    "reference",
    "simulate",
    "track",
]
