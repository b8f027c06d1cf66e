"""Memory construction: exact merging, seeded k-means, bounded augmentation, coverage."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import trajmem
from trajmem.construct import (
    augment,
    kmeans_vocabulary,
    merge_near_duplicates,
    within_bounds,
)
from trajmem.coverage import coverage_report, nearest_errors
from trajmem.errors import ConfigError


def brute_merge(traj, tol):
    xy = traj[..., :2].astype(np.float64)
    kept, assign = [], []
    for i in range(len(xy)):
        t = next((j for j in kept if np.linalg.norm(xy[j] - xy[i], axis=-1).mean() <= tol), None)
        if t is None:
            kept.append(i)
            t = i
        assign.append(t)
    return np.array(kept), np.array(assign)


@settings(max_examples=40)
@given(st.integers(0, 10_000), st.sampled_from([0.0, 0.05, 0.3, 1.0, 3.0]))
def test_merging_is_exact_and_idempotent(seed, tol):
    base = trajmem.synth.generate(60, seed=seed).future
    rng = np.random.default_rng(seed)
    noisy = base[rng.integers(0, 60, 90)] + rng.normal(0, 0.2, (90, 8, 3)).astype(np.float32)
    traj = np.concatenate([base, noisy])
    m = merge_near_duplicates(traj, tol)
    keep, assign = brute_merge(traj, tol)
    np.testing.assert_array_equal(m.keep, keep)
    np.testing.assert_array_equal(m.assign, assign)
    assert m.counts.sum() == len(traj)
    again = merge_near_duplicates(traj[m.keep], tol)
    assert len(again.keep) == len(m.keep)


def test_kmeans_is_reproducible_and_refuses_too_many_centres(windows):
    a = kmeans_vocabulary(windows.future, 64, seed=42)
    b = kmeans_vocabulary(windows.future, 64, seed=42)
    np.testing.assert_array_equal(a.centres, b.centres)
    assert a.centres.shape == (64, 8, 3) and a.sizes.sum() == len(windows)
    with pytest.raises(ConfigError, match="39 per centre"):
        kmeans_vocabulary(windows.future, len(windows) // 39 + 1)
    sk = kmeans_vocabulary(windows.future[:3000], 32, backend="sklearn")
    assert sk.backend == "sklearn" and sk.sizes.sum() == 3000
    enc = trajmem.encoders.FourierEncoder()
    kv = kmeans_vocabulary(windows.future[:3000], 16, space="key", encoder=enc)
    rows = {tuple(r.ravel()) for r in windows.future[:3000]}
    assert all(tuple(c.ravel()) in rows for c in kv.centres)  # real members stand for centres


@settings(max_examples=25)
@given(st.integers(0, 10_000))
def test_every_augmented_trajectory_is_inside_the_bounds(seed):
    s = trajmem.synth.generate(80, seed=seed)
    a = augment(s.future)
    assert len(a.trajectories) == len(a.source) == len(a.transform) == len(a.parameter)
    assert within_bounds(a.trajectories).all()
    assert set(a.transform) <= {"speed_scale", "lateral_blend", "heading_change"}
    # provenance: a heading change is a rotation of its source
    rot = a.transform == "heading_change"
    if rot.any():
        i = int(np.flatnonzero(rot)[0])
        src, ang = s.future[a.source[i]], a.parameter[i]
        np.testing.assert_allclose(
            np.linalg.norm(a.trajectories[i, :, :2], axis=-1), np.linalg.norm(src[:, :2], axis=-1), atol=1e-4
        )
        np.testing.assert_allclose(a.trajectories[i, :, 2], src[:, 2] + ang, atol=1e-5)


def test_speed_scaling_by_hand():
    t = np.arange(1, 9) * 0.5
    traj = np.stack([10 * t, 0 * t, 0 * t], -1)[None].astype(np.float32)
    a = augment(traj, speed_factors=(0.5,), lateral_offsets=(), heading_changes=())
    np.testing.assert_allclose(a.trajectories[0, :, 0], 5 * t, atol=1e-5)


def test_coverage_by_hand():
    t = np.arange(1, 9) * 0.5
    mem = np.stack([np.stack([10 * t, 0 * t, 0 * t], -1), np.stack([5 * t, 0 * t, 0 * t], -1)])
    q = np.stack([np.stack([10 * t, 0.4 + 0 * t, 0 * t], -1), np.stack([20 * t, 0 * t, 0 * t], -1)])
    ade, fde = nearest_errors(mem, q, chunk=1)
    np.testing.assert_allclose(ade, [0.4, np.mean(10 * t)])
    np.testing.assert_allclose(fde, [0.4, 40.0])
    rep = coverage_report(mem, q, radii=(0.5, 50.0))
    assert rep["coverage@0.5m"] == 0.5 and rep["coverage@50m"] == 1.0 and rep["size"] == 2
