"""The batched fits give what FITPACK and the one-at-a-time paths give: many channels' least
squares in one banded solve, Dierckx's knot replay for many channels with its stage memo, the
knot splits of a stage at once, one-pass prices and bit counts for the allocation heuristic."""

from __future__ import annotations

import heapq
import math

import numpy as np
import pytest
from scipy.interpolate import splev, splrep
from scipy.spatial.transform import Rotation

from gateway.compress.allocate import SampledDistortion
from gateway.compress.bspline import FrameBasis, SingularFit
from gateway.compress.clipfile import payload_bits
from gateway.compress.codec import ClipCompressor
from gateway.compress.entropy import estimate_int_bits
from gateway.compress.knots import (
    dierckx_knots,
    least_squares_fit,
    place_knots,
    split_by_heap,
    split_together,
    stage_coefficients,
)
from gateway.compress.spline import fit_channel, fit_curves, fit_knot_sets
from gateway.formats import read_bvh
from gateway.skeleton.kinematics import euler_matrices
from tests.conftest import FIXTURES


@pytest.fixture(scope="module")
def comp():
    return ClipCompressor(read_bvh(FIXTURES / "cmu_60_01_short.bvh"))


def test_batched_least_squares_is_fitpacks(comp):
    frames = comp.frames
    x = np.arange(frames, dtype=float)
    rng = np.random.default_rng(7)
    rows = list(range(0, comp.num_coded, 7))
    # no knot, one, a few, a knot every third frame
    counts = [0, 1, 12, frames // 3]
    knot_sets = [np.sort(rng.choice(np.arange(1, frames - 1), counts[n % 4], replace=False))
                 for n in range(len(rows))]
    y, w = comp.coded[:, rows].T, comp.weights[:, rows].T
    basis = FrameBasis(frames, knot_sets, 3)
    fitted = basis.evaluate(basis.least_squares(y, w**2))
    for n, kn in enumerate(knot_sets):
        if len(kn):
            tck = splrep(x, y[n], w=w[n], k=3, t=kn.astype(float))
        else:
            tck = splrep(x, y[n], w=w[n], k=3, s=np.inf)
        scale = np.ptp(y[n]) + 1e-9
        assert np.max(np.abs(fitted[n] - splev(x, tck))) <= 1e-9 * scale


def test_singular_normal_equations_are_reported_and_left_to_fitpack(comp):
    frames = comp.frames
    x = np.arange(frames, dtype=float)
    y, w = comp.coded[:, 3], comp.weights[:, 3]
    knots = np.sort(np.random.default_rng(7).choice(np.arange(1, frames - 1), frames - 8,
                                                    replace=False))
    basis = FrameBasis(frames, [knots], 3)
    with pytest.raises(SingularFit):
        basis.least_squares(y[None, :], w[None, :] ** 2)
    tck = splrep(x, y, w=w, k=3, t=knots.astype(float))
    assert np.allclose(least_squares_fit(y, w, knots, 3), splev(x, tck))


def test_many_channels_place_the_knots_one_channel_places(comp):
    s = comp.frames * 0.01**2
    rows = list(range(comp.num_coded))
    together = place_knots(comp.coded[:, rows].T, [s] * len(rows), comp.weights[:, rows].T)
    for i, knots in zip(rows, together, strict=True):
        alone = dierckx_knots(comp.coded[:, i], s, comp.weights[:, i])
        assert (knots is None and alone is None) or np.array_equal(knots, alone)


def test_stage_memo_changes_no_knot(comp):
    rows = list(range(0, comp.num_coded, 2))
    y, w = comp.coded[:, rows].T, comp.weights[:, rows].T
    memo: dict = {}
    for tau in (0.02, 0.01, 0.014, 0.01 * math.exp(0.25), 0.007):
        s = [comp.frames * tau**2] * len(rows)
        fresh = fit_knot_sets(y, s, w)
        cached = fit_knot_sets(y, s, w, memo=memo, keys=rows)
        assert all(np.array_equal(a, b) for a, b in zip(fresh, cached, strict=True))
    # the replay's last least-squares fit is the one on the knots it returned
    knots = cached[0]
    c = stage_coefficients(memo, rows[0], knots)
    basis = FrameBasis(comp.frames, [knots], 3)
    assert np.allclose(c, basis.least_squares(y[:1], w[:1] ** 2), rtol=0, atol=1e-12)


def _interval_cases(seed: int, intervals: int, frames: int, splits: int):
    """200 random heaps of intervals ``(neg residual, start, inside, count)``; every other one
    with residuals of whole numbers (exact ties, which must break by start as the heap does)."""
    rng = np.random.default_rng(seed)
    for trial in range(200):
        n = int(rng.integers(1, intervals))
        inside = rng.integers(1, frames, n)
        start = np.cumsum(inside + 1) - inside - 1
        neg = -(np.round(rng.exponential(3.0, n)) + 1.0 if trial % 2 else rng.exponential(1, n))
        yield neg, start, inside, int(rng.integers(1, splits))


def test_splits_together_are_the_heaps():
    for neg, start, inside, count in _interval_cases(11, 40, 150, 300):
        assert list(split_together(neg, start, inside, count)) \
            == split_by_heap(neg, start, inside, count)


def _fpknot_pops(neg, start, inside, count):
    """fpknot's splits as the plain loop it is: pop the largest residual, push both halves."""
    heap = list(zip(neg.tolist(), start.tolist(), inside.tolist(), strict=True))
    heapq.heapify(heap)
    added = []
    for _ in range(count):
        if not heap:
            break
        f, a, n = heapq.heappop(heap)
        half = n // 2 + 1
        if half - 1 > 0:
            heapq.heappush(heap, (f * (half - 1) / n, a, half - 1))
        if n - half > 0:
            heapq.heappush(heap, (f * (n - half) / n, a + half, n - half))
        added.append(a + half)
    return added


def test_heap_splits_are_fpknots_pops():
    for neg, start, inside, count in _interval_cases(5, 30, 60, 200):
        assert split_by_heap(neg, start, inside, count) == _fpknot_pops(neg, start, inside, count)


def test_batched_curves_are_the_one_by_one_curves(comp):
    tau = 0.01
    rows = list(range(comp.num_coded))
    knots = fit_knot_sets(comp.coded.T, [comp.frames * tau**2] * len(rows), comp.weights.T)
    steps = [comp.curve(i, tau)[0].step for i in rows]  # the codec's steps
    batched = fit_curves(comp.coded.T, knots, steps, comp.weights.T)
    differing = 0
    for i, (curve, values) in zip(rows, batched, strict=True):
        ref = fit_channel(comp.coded[:, i], 0.0, steps[i], comp.weights[:, i], knots=knots[i])
        assert np.array_equal(curve.knots, ref.knots) and curve.step == ref.step
        # a coefficient may round the other way only when it sits on a half step
        assert np.max(np.abs(curve.coefficients - ref.coefficients)) <= 1
        differing += int(np.sum(curve.coefficients != ref.coefficients))
        assert np.allclose(values, curve.evaluate(comp.frames), rtol=0, atol=1e-9)
    assert differing <= 1


def test_one_pass_prices_are_one_channel_prices(comp):
    tau = 0.01
    sampler = SampledDistortion(comp.coded_skeleton, comp.positions[comp.sample],
                                comp.cost_joints)
    sampler.set_state(comp.decoded_channels(comp.build(tau)[1][comp.sample]))
    values = np.array([comp.curve(i, tau * math.exp(0.7))[1][comp.sample]
                       for i in range(comp.num_coded)])
    one = [sampler.cost_with(comp.plain[i], values[i]) for i in range(comp.num_coded)]
    assert np.allclose(sampler.costs_with(comp.plain, values), one, rtol=1e-12, atol=0)


def test_bits_alone_in_one_pass(comp):
    curves, _ = comp.build(0.01)
    alone = payload_bits(curves, alone=True)
    assert np.allclose(alone, [payload_bits([c])[0] for c in curves], rtol=1e-12, atol=1e-9)
    rng = np.random.default_rng(3)
    a, b = rng.integers(-40, 40, 500), rng.integers(-3, 3, 300)
    grouped = estimate_int_bits(np.concatenate([a, b]), True, 2,
                                np.repeat([0, 1], [len(a), len(b)]))
    assert np.allclose(grouped, np.concatenate([estimate_int_bits(a), estimate_int_bits(b)]))


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "ZYX", "Y", "XZ"])
def test_euler_matrices_are_scipys(order):
    angles = np.random.default_rng(5).uniform(-200, 200, (50, len(order)))
    expected = Rotation.from_euler(order, angles, degrees=True).as_matrix()
    assert np.allclose(euler_matrices(order, angles), expected, rtol=0, atol=1e-12)
