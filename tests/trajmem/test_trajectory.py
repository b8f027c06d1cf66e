import numpy as np
import pytest

from trajmem.errors import DtypeError, EmptyInputError, NonFiniteError, ShapeError
from trajmem.trajectory import as_trajectories, derive_heading


def test_heading_of_straight_lines():
    t = np.arange(1, 9, dtype=np.float32)
    fwd = np.stack([2 * t, 0 * t], -1)[None]
    left = np.stack([0 * t, 2 * t], -1)[None]
    np.testing.assert_allclose(derive_heading(fwd), 0.0, atol=1e-6)
    np.testing.assert_allclose(derive_heading(left), np.pi / 2, atol=1e-6)


def test_heading_held_at_standstill_despite_jitter():
    rng = np.random.default_rng(42)
    jitter = rng.normal(0, 0.03, size=(5, 8, 2)).astype(np.float32)  # 3 cm GPS noise
    np.testing.assert_array_equal(derive_heading(jitter), 0.0)
    # moving forward, then stopping with jitter: the heading is held from the last motion
    xy = np.array([[1, 1], [2, 2], [3, 3], [3.01, 3.0], [3.0, 3.02], [3.01, 3.01], [3.0, 3.0], [3.02, 3.0]])
    h = derive_heading(xy[None])[0]
    assert np.allclose(h[:2], np.pi / 4, atol=1e-5)
    assert np.allclose(h[3:], h[3], atol=1e-6)


def test_heading_is_unwrapped_on_a_circle():
    ang = np.linspace(0.5, 2 * np.pi + 0.5, 8)
    xy = np.stack([10 * np.sin(ang), 10 * (1 - np.cos(ang))], -1)[None]
    h = derive_heading(xy)[0]
    assert (np.diff(h) > 0).all() and h[-1] > np.pi  # continuous beyond pi, no wrap


def test_two_channel_input_gets_heading():
    xy = np.cumsum(np.ones((3, 8, 2), np.float32), axis=1)
    out = as_trajectories(xy)
    assert out.shape == (3, 8, 3) and out.dtype == np.float32
    np.testing.assert_allclose(out[..., 2], np.pi / 4, atol=1e-6)


@pytest.mark.parametrize(
    "bad, err, match",
    [
        (np.zeros((4, 8)), ShapeError, r"\(N, T, 3\)"),
        (np.zeros((4, 8, 5)), ShapeError, "3 channels"),
        (np.zeros((0, 8, 3)), EmptyInputError, "empty"),
        (np.array([[["a", "b", "c"]]]), DtypeError, "numeric"),
        (np.full((2, 8, 3), np.nan), NonFiniteError, "NaN"),
        (np.zeros((2, 8, 3), dtype=complex), DtypeError, "complex"),
    ],
)
def test_bad_trajectories(bad, err, match):
    with pytest.raises(err, match=match):
        as_trajectories(bad)


def test_nan_error_names_the_index():
    x = np.zeros((3, 8, 3))
    x[2, 5, 1] = np.inf
    with pytest.raises(NonFiniteError, match=r"\(2, 5, 1\)"):
        as_trajectories(x)
