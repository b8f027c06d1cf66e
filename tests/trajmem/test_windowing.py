"""Windows cut out of world-frame ego logs: a known answer, the real windows, gaps and errors."""

import numpy as np
import pytest

from trajmem.data import PAST_OFFSETS as PAST
from trajmem.data import windows_from_log
from trajmem.errors import ConfigError, NonFiniteError, ShapeError
from trajmem.producers import constant_turn_rate


def circle_log(v=10.0, w=0.2, hz=10.0, seconds=20.0, x0=100.0, y0=-50.0, h0=1.0):
    t = np.arange(0, seconds + 1e-9, 1 / hz) + 1000.0
    h = h0 + w * (t - t[0])
    x = x0 + v / w * (np.sin(h) - np.sin(h0))
    y = y0 - v / w * (np.cos(h) - np.cos(h0))
    return t, x, y, np.angle(np.exp(1j * h))  # wrapped yaw, as logs store it


def test_known_answer_on_a_circle():
    t, x, y, yaw = circle_log()
    w, skipped = windows_from_log(t, x, y, yaw, log="circle")
    assert skipped == 0 and len(w) == int((20 - 6) / 0.5) + 1
    expect = constant_turn_rate(
        np.concatenate([w.history[:, :3], np.zeros((len(w), 1, 3))], 1), speed=np.full(len(w), 10.0)
    )
    # sampled arcs of an exact circle: chords are a hair shorter than the arc, cm-level here
    np.testing.assert_allclose(w.future, expect, atol=0.05)
    np.testing.assert_allclose(w.speed, 10.0, atol=0.01)
    np.testing.assert_allclose(w.t[:3], [2.0, 2.5, 3.0])
    assert (w.log == "circle").all()


def test_round_trip_on_real_windows(windows):
    from tests.conftest import WINDOWS

    raw = np.load(WINDOWS, allow_pickle=False)
    ts = np.array([*PAST, 0.0, *np.arange(1, 9) * 0.5])
    for i in (0, 1000, 4700, 4900):
        # the 13 poses of a real window, taken as a world-frame log, give that window back
        log = np.concatenate([raw["past"][i], np.zeros((1, 3), np.float32), raw["future"][i]])
        w, skipped = windows_from_log(ts, log[:, 0], log[:, 1], log[:, 2], max_gap=0.6)
        assert skipped == 0 and len(w) == 1
        np.testing.assert_allclose(w.future[0], windows.future[i], atol=1e-4)
        np.testing.assert_allclose(w.history[0], windows.history[i], atol=1e-4)


def test_gaps_are_skipped_and_counted():
    t, x, y, yaw = circle_log()
    keep = (t < 1008.0) | (t > 1008.6)  # a 0.7 s hole
    w, skipped = windows_from_log(t[keep], x[keep], y[keep], yaw[keep])
    full, _ = windows_from_log(t, x, y, yaw)
    assert skipped > 0 and len(w) + skipped == len(full)


def test_bad_logs():
    t, x, y, yaw = circle_log(seconds=8)
    t2 = t.copy()
    t2[5] = t2[4]
    with pytest.raises(ConfigError, match=r"timestamps\[5\]"):
        windows_from_log(t2, x, y, yaw)
    with pytest.raises(ShapeError, match="like timestamps"):
        windows_from_log(t, x[:-1], y, yaw)
    x2 = x.copy()
    x2[3] = np.nan
    with pytest.raises(NonFiniteError):
        windows_from_log(t, x2, y, yaw)
    w, skipped = windows_from_log(t[:30], x[:30], y[:30], yaw[:30])  # 2.9 s: too short
    assert len(w) == 0 and w.future.shape == (0, 8, 3)


def test_navsim_poses_and_ten_hz_vocabulary(vocab):
    from trajmem.data import from_navsim_poses, subsample_vocabulary

    poses = from_navsim_poses(vocab)
    assert poses.shape == (8192, 8, 3) and poses.dtype == np.float32
    np.testing.assert_allclose(poses[..., :2], vocab[..., :2])
    ten_hz = np.repeat(vocab, 5, axis=1)  # (N, 40, 3): pose k at t + (k+1)/10 s
    ten_hz[:, 4::5] = vocab
    np.testing.assert_array_equal(subsample_vocabulary(ten_hz)[..., :2], vocab[..., :2])
    with pytest.raises(ShapeError, match="40 poses"):
        subsample_vocabulary(vocab[:, :7])
    with pytest.raises(ShapeError, match="T = 8"):
        from_navsim_poses(np.zeros((3, 6, 3)))
