"""The domain model: a recorded or simulated scene (ego and agent tracks, lanes, drivable area;
world frame, 10 Hz) and the ego vehicle. Labels, renderers, the simulator and the NAVSIM
conversion build on it; it imports none of them."""

from __future__ import annotations

from .scene import (
    AGENT_TYPES,
    HZ,
    MAP_RADIUS,
    STATIC_TYPES,
    Scene,
    load_scene,
    load_scenes,
    points_in,
    save_scene,
    scene_from_av2,
    scenes_from_scenarionet,
)
from .vehicle import PACIFICA, Vehicle

__all__ = [
    "AGENT_TYPES",
    "HZ",
    "MAP_RADIUS",
    "PACIFICA",
    "STATIC_TYPES",
    "Scene",
    "Vehicle",
    "load_scene",
    "load_scenes",
    "points_in",
    "save_scene",
    "scene_from_av2",
    "scenes_from_scenarionet",
]
