"""Scenes of the field's formats for the evaluators: ScenarioNet scenes equal the converted
nuScenes scenes, and the logged Argoverse 2 AV scores NC = DAC = 1 on its own map."""

from __future__ import annotations

import numpy as np
import pytest

from trajmem_models.labels import PDMEvaluator, load_scenes, scene_from_av2, scenes_from_scenarionet

from ..conftest import DATA_DIR, require


def test_scenarionet_scenes_are_the_converted_nuscenes_scenes():
    ours = scenes_from_scenarionet(require(DATA_DIR / "scenarionet_nuscenes_mini"), progress=False)
    ref = load_scenes(require(DATA_DIR / "scenes_nuscenes_mini"))
    assert [s.name for s in ours] == [s.name for s in ref]
    for a, b in zip(ours, ref):
        np.testing.assert_array_equal(a.ego, b.ego)
        np.testing.assert_array_equal(a.agents, b.agents)
        assert len(a.lanes) == len(b.lanes) and len(a.boundaries) == len(b.boundaries)
        assert abs(a.drivable_area.area - b.drivable_area.area) < 1e-6 * b.drivable_area.area
        t = int(a.eligible_times()[0])
        for x, y in zip(a.window(t), b.window(t)):
            np.testing.assert_array_equal(x, y)


def test_the_logged_av2_driver_scores_nc_and_dac_1():
    pytest.importorskip("av2", reason="the av2 package is not installed (pip install 'trajmem[av2]')")
    parquet = next(require(DATA_DIR / "av2_forecasting").glob("scenario_*.parquet"))
    scene = scene_from_av2(parquet)
    ev = PDMEvaluator([scene])
    times = [int(t) for t in scene.eligible_times() if 15 <= t < scene.n_steps - 40]
    assert len(times) >= 40
    for t in times[::3]:
        lab = ev.label_one(scene, t, scene.window(t)[1][None])
        assert lab["nc"][0] == 1 and lab["dac"][0] == 1, (t, lab)
