"""Hypothesis strategies for memories and queries (seeded via the 'trajmem' profile)."""

from __future__ import annotations

import numpy as np
from hypothesis import assume
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import trajmem

FP = "sha256:test"


@st.composite
def memory_case(draw, max_n: int = 40, max_b: int = 3):
    """A memory whose keys are drawn from a small pool (so exact ties happen), with unique
    shuffled ids and a metadata column, plus a query batch."""
    t = draw(st.integers(1, 3))
    d = draw(st.sampled_from([1, 2, 3, 8, 64]))
    n = draw(st.integers(1, max_n))
    pool_n = draw(st.integers(1, n))
    elems = st.floats(-4, 4, width=32, allow_nan=False, allow_infinity=False)
    pool = draw(arrays(np.float32, (pool_n, t * d), elements=elems))
    assume((np.linalg.norm(pool.astype(np.float64), axis=1) > 1e-3).all())
    pick = draw(arrays(np.int64, (n,), elements=st.integers(0, pool_n - 1)))
    keys = pool[pick]
    ids = np.array(draw(st.lists(st.integers(-10_000, 10_000), min_size=n, max_size=n, unique=True)))
    logs = draw(arrays(np.int64, (n,), elements=st.integers(0, 3)))
    b = draw(st.integers(1, max_b))
    q = draw(arrays(np.float32, (b, t * d), elements=elems))
    # queries near memory rows make ties and near-ties likely
    near = draw(arrays(np.int64, (b,), elements=st.integers(0, n - 1)))
    mix = draw(st.booleans())
    if mix:
        q = (keys[near] + np.float32(1e-3) * q).astype(np.float32)
    assume((np.linalg.norm(q.astype(np.float64), axis=1) > 1e-3).all())
    traj = np.zeros((n, 8, 3), np.float32)
    traj[:, :, 0] = np.arange(n, dtype=np.float32)[:, None]  # geometry identifies the row
    mem = trajmem.TrajectoryMemory.from_keys(
        keys, traj, fingerprint=FP, latent_shape=(t, d), ids=ids, metadata={"log": logs.astype(str)}
    )
    k = draw(st.integers(1, n))
    return mem, q, k
