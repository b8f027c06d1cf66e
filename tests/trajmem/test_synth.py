import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from trajmem import synth
from trajmem.errors import ConfigError
from trajmem.kinematics import COMFORT, from_poses


def test_shapes_and_dtypes(synth_set):
    s = synth_set
    n = len(s)
    assert s.future.shape == (n, 8, 3) and s.future.dtype == np.float32
    assert s.history.shape == (n, 4, 3) and s.history.dtype == np.float32
    assert s.speed.shape == (n,) and s.command.shape == (n, 4)
    np.testing.assert_array_equal(s.history[:, -1], 0.0)  # the last history pose is the origin
    np.testing.assert_array_equal(s.command.sum(1), 1.0)
    assert np.isfinite(s.future).all() and np.isfinite(s.history).all()


def test_seeded_and_deterministic():
    a, b = synth.generate(200, seed=42), synth.generate(200, seed=42)
    np.testing.assert_array_equal(a.future, b.future)
    np.testing.assert_array_equal(a.scenario, b.scenario)
    c = synth.generate(200, seed=43)
    assert not np.array_equal(a.future, c.future)


def test_every_scenario_appears_and_behaves(synth_set):
    s = synth_set
    assert set(s.scenario) == set(synth.SCENARIOS)
    still = s.scenario == "standstill"
    np.testing.assert_array_equal(s.future[still], 0.0)
    np.testing.assert_array_equal(s.speed[still], 0.0)
    moving = s.future[~still]
    # ego frame: motion is forward (x grows) for every moving scene
    assert (moving[:, -1, 0] > 0).all()
    turning = s.scenario == "turning"
    assert np.abs(s.future[turning, -1, 2]).max() > 0.5  # real turns happen
    lane = s.scenario == "lane_change"
    assert np.median(np.abs(s.future[lane, -1, 1])) > 1.0  # lateral offsets happen


def test_history_continues_into_future(synth_set):
    s = synth_set
    # speed over the last history step and the first future step agree (no jump at t)
    v_hist = np.linalg.norm(s.history[:, -1, :2] - s.history[:, -2, :2], axis=1) / 0.5
    v_fut = np.linalg.norm(s.future[:, 0, :2], axis=1) / 0.5
    assert np.abs(v_hist - v_fut).max() < 0.5 * 4.05 + 0.1  # midpoints 0.5 s apart


@given(st.integers(0, 10_000))
def test_generated_trajectories_are_comfortable(seed):
    s = synth.generate(64, seed=seed)
    kin = from_poses(s.future, dt=0.5)
    # coarse 0.5 s finite differences of 10 Hz-feasible motion: bounds plus a small tolerance
    assert (kin.lon_accel[:, 1:] >= COMFORT.min_lon_accel - 0.3).all()
    assert (kin.lon_accel[:, 1:] <= COMFORT.max_lon_accel + 0.3).all()
    assert (np.abs(kin.yaw_rate) <= COMFORT.max_abs_yaw_rate + 0.05).all()
    assert (np.abs(kin.lat_accel) <= COMFORT.max_abs_lat_accel + 0.3).all()
    assert (kin.speed >= 0).all()


def test_bad_arguments():
    with pytest.raises(ConfigError, match="n must be a positive integer"):
        synth.generate(0)
    with pytest.raises(ConfigError, match="unknown scenario"):
        synth.generate(10, weights={"drifting": 1.0})
    with pytest.raises(ConfigError, match="not all zero"):
        synth.generate(10, weights={"cruising": 0.0})
