"""Driving data as trajmem reads it: ego windows, NAVSIM scenes and vocabularies, the field's
scenario formats (ScenarioNet, Argoverse 2) and data files sniffed by content.

docs/data.md says where each public dataset comes from and the command that makes a memory of it.
"""

from .av2 import from_av2_scenario, read_av2_scenario
from .files import is_trajectory_set, read_scenes, read_trajectories, trajectory_scenes, write_trajectory_set
from .navsim import (
    EVALUATION_SPLITS,
    from_navsim_poses,
    from_navsim_scene_list,
    from_navsim_scenes,
    subsample_vocabulary,
)
from .recording import Recording, concat_windows, windows_of
from .scenarionet import RestrictedUnpickler, from_scenarionet, read_scenarionet
from .windows import (
    FUTURE_OFFSETS,
    PAST_OFFSETS,
    Windows,
    load_windows,
    save_windows,
    split_by_log,
    windows_from_log,
)

__all__ = [
    "EVALUATION_SPLITS",
    "FUTURE_OFFSETS",
    "PAST_OFFSETS",
    "Recording",
    "RestrictedUnpickler",
    "Windows",
    "concat_windows",
    "from_av2_scenario",
    "from_navsim_poses",
    "from_navsim_scene_list",
    "from_navsim_scenes",
    "from_scenarionet",
    "is_trajectory_set",
    "load_windows",
    "read_av2_scenario",
    "read_scenarionet",
    "read_scenes",
    "read_trajectories",
    "save_windows",
    "split_by_log",
    "subsample_vocabulary",
    "trajectory_scenes",
    "windows_from_log",
    "windows_of",
    "write_trajectory_set",
]
