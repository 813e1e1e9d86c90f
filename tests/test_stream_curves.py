"""Spline fill of missing keyframes: exact on quadratics, holds at the ends, sigma tracks error."""

from __future__ import annotations

import numpy as np

from gateway.stream.curves import interpolate


def _grid(f, frames=60, slots=4):
    t = np.arange(frames, dtype=np.float64)[:, None, None]
    k = np.arange(slots)[None, :, None]
    c = np.arange(3)[None, None, :]
    return f(t, k, c).astype(np.float32)


def test_quadratic_curves_are_reproduced_through_irregular_gaps():
    values = _grid(lambda t, k, c: 0.02 * (k + 1) * (t - 30) ** 2 + 3 * c * t - 40 + k)
    rng = np.random.default_rng(2)
    known = rng.random(values.shape[:2]) > 0.4
    known[:3] = known[-3:] = True
    rows, cols = np.nonzero(~known)
    est, sigma = interpolate(values, known, rows, cols, np.zeros((4, 3)))
    np.testing.assert_allclose(est, values[rows, cols], rtol=1e-5, atol=1e-3)
    assert np.all(sigma > 0)


def test_one_sided_and_empty_slots_hold_and_fall_back():
    values = _grid(lambda t, k, c: t + 0 * k + 0 * c)
    known = np.zeros(values.shape[:2], dtype=bool)
    known[:20, 0] = True  # slot 0: only the past; slot 1: only the future; slot 2: nothing
    known[40:, 1] = True
    fallback = np.full((4, 3), 7.0)
    rows = np.array([30, 10, 5])
    cols = np.array([0, 1, 2])
    est, sigma = interpolate(values, known, rows, cols, fallback)
    np.testing.assert_array_equal(est[:, 0], [19.0, 40.0, 7.0])
    # holding over a long gap is much less certain than interpolating a short one
    short = interpolate(values, np.ones_like(known) & (np.arange(60) != 30)[:, None],
                        np.array([30]), np.array([0]), fallback)[1]
    assert sigma[0, 0] > 10 * short[0, 0]
