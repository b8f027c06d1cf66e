"""Calibration of the gate's failure probabilities on a task whose true rates are known."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("sklearn", reason="calibration needs the reduced extra (scikit-learn)")

from trajmem_models.calibration import (  # noqa: E402
    PlattScaling,
    expected_calibration_error,
    plot_reliability,
    unweight,
)


def _task(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """True failure probabilities and outcomes drawn from them."""
    rng = np.random.default_rng(seed)
    true = 1.0 / (1.0 + np.exp(-rng.normal(-1.5, 1.5, n)))
    return true, rng.uniform(size=n) < true


def test_a_positive_weight_inflates_odds_and_unweight_removes_it():
    true, y = _task(20_000, 42)
    w = 8.0
    inflated = w * true / (w * true + (1 - true))  # what a BCE with pos_weight 8 converges to
    assert expected_calibration_error(inflated, y) > 0.2
    np.testing.assert_allclose(unweight(inflated, w), true, atol=1e-12)
    assert expected_calibration_error(unweight(inflated, w), y) < 0.02


def test_platt_scaling_fitted_on_validation_lowers_the_error_on_test():
    true, y = _task(40_000, 42)
    distorted = true**0.4  # over-confident about failures, not a known prior shift
    val, test = slice(0, 20_000), slice(20_000, None)
    cal = PlattScaling.fit(distorted[val], y[val])
    before = expected_calibration_error(distorted[test], y[test])
    after = expected_calibration_error(cal(distorted[test]), y[test])
    assert after < 0.5 * before and after < 0.03


def test_a_reliability_diagram_is_drawn(tmp_path):
    pytest.importorskip("matplotlib")
    true, y = _task(5000, 42)
    fig = plot_reliability({"raw": (true**0.5, y), "true": (true, y)}, tmp_path / "rel.png")
    assert (tmp_path / "rel.png").stat().st_size > 0 and len(fig.axes[0].lines) == 3
