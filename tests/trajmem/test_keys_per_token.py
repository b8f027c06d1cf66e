"""Per-token keys are normalised token by token in float64, however small or large one token is."""

from __future__ import annotations

import numpy as np
import pytest

from trajmem.keys import normalize


@pytest.mark.parametrize("scale", [1e-200, 1e-160, 1e-120, 1e160, 1e200])
def test_a_tiny_or_huge_token_is_normalised_on_its_own(scale):
    x = np.random.default_rng(42).normal(size=(3, 4, 5))
    x[0, 1] *= scale  # one token far from the others
    keys = normalize(x, "per_token", (4, 5)).astype(np.float64).reshape(3, 4, 5)
    np.testing.assert_allclose(np.linalg.norm(keys, axis=2) * 2.0, 1.0, atol=1e-7)
    plain = normalize(x[1:], "per_token", (4, 5))  # the other rows exactly as without it
    np.testing.assert_array_equal(normalize(x, "per_token", (4, 5))[1:], plain)
