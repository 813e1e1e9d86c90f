"""Channel curves: FITPACK knots on frames, the smoothing bound, uniform knots, predictors."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.compress.spline import (
    ChannelCurve,
    fit_channel,
    fit_knots,
    least_squares,
    predict_residuals,
    undo_prediction,
    uniform_channel,
    uniform_knots,
)


def _signal(frames=300):
    t = np.arange(frames) / 30.0
    return 40 * np.sin(1.3 * t) + 10 * np.sin(5.1 * t) + np.where(t > 6, 15.0, 0.0)


def test_knots_are_frames_and_meet_the_smoothing_bound():
    y = _signal()
    for smo in (1e4, 1e2, 1.0):
        knots = fit_knots(y, smo)
        assert np.all(np.diff(knots) > 0) and knots.min() > 0 and knots.max() < len(y) - 1
        coeffs = least_squares(y, knots)
        curve = ChannelCurve(3, knots, 1.0, coeffs)  # step 1 with float coefficients: no rounding
        residual = np.sum((curve.evaluate(len(y)) - y) ** 2)
        assert residual <= smo * 1.001
    assert len(fit_knots(y, 1.0)) > len(fit_knots(y, 1e4))


def test_quantised_curve_error_is_bounded_by_step():
    y = _signal()
    exact = fit_channel(y, 10.0, 1e-9)
    coarse = fit_channel(y, 10.0, 0.5)
    diff = np.abs(coarse.evaluate(len(y)) - exact.evaluate(len(y)))
    assert diff.max() <= 0.5  # B-spline basis sums to 1: ≤ half a step per coefficient


def test_uniform_knots_exact_integers_and_in_range():
    for frames in (5, 17, 300, 7201):
        for count in (0, 1, 3, frames - 2):
            k = uniform_knots(frames, count)
            assert len(k) == count
            if count:
                assert k.min() > 0 and k.max() < frames - 1 and np.all(np.diff(k) > 0)
    curve = uniform_channel(_signal(), 40, 0.01)
    assert curve.uniform and np.abs(curve.evaluate(300) - _signal()).mean() < 1.0


@pytest.mark.parametrize("predictor", [0, 1, 2])
def test_prediction_round_trip(predictor):
    q = np.array([5, 9, 14, 18, 20, -3, 0, 0, 7])
    assert np.array_equal(undo_prediction(predict_residuals(q, predictor), predictor), q)


def test_short_channels():
    for frames in (1, 2, 3, 4):
        y = np.arange(frames, dtype=float) * 2.0
        curve = fit_channel(y, 0.0, 1e-6)
        assert np.allclose(curve.evaluate(frames), y, atol=1e-5)
