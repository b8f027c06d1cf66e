"""trajmem in NAVSIM: the Auto-JEPA agent (a NAVSIM ``AbstractAgent``) and NAVSIM scenes built
from trajmem data. Needs NAVSIM and nuPlan-devkit importable; names load on first use, so
``import trajmem_models.navsim`` itself needs neither.

- :class:`~.agent.AutoJEPAAgent`, :class:`~.agent.AgentCheckpoints`: the agent; its Hydra config
  ``config/auto_jepa_agent.yaml`` (:data:`AGENT_CONFIG`) goes into NAVSIM's
  ``navsim/planning/script/config/common/agent/``;
- :func:`~.convert.navsim_scene`, :func:`~.convert.window_scene`, :func:`~.convert.make_scene`:
  real ``navsim.common.dataclasses.Scene`` objects from trajmem scenes and ego windows.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

AGENT_CONFIG = Path(__file__).parent / "config" / "auto_jepa_agent.yaml"

_NAMES = {
    "AutoJEPAAgent": "agent",
    "AgentCheckpoints": "agent",
    "AutoJEPAFeatureBuilder": "agent",
    "TrajectoryTargetBuilder": "agent",
    "make_scene": "convert",
    "navsim_scene": "convert",
    "window_scene": "convert",
}

__all__ = sorted(_NAMES) + ["AGENT_CONFIG"]


def __getattr__(name: str) -> Any:
    if name in _NAMES:
        return getattr(importlib.import_module(f".{_NAMES[name]}", __name__), name)
    raise AttributeError(f"module 'trajmem_models.navsim' has no attribute {name!r}")
