"""Candidate curves in batches: the basis, the banded least squares and the bit costs agree with
the one-curve functions they stand in for, and rd's table holds exactly the curves
``ClipCompressor.curve`` and ``uniform_channel`` give."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gateway.compress import rdtable
from gateway.compress.allocate import hull_options
from gateway.compress.candidates import (
    BandedFit,
    Basis,
    fit_channels,
    magnitude_bits,
    predictor_costs,
)
from gateway.compress.codec import ClipCompressor, raw_bytes
from gateway.compress.rdtable import ABOVE_FITPACK
from gateway.compress.spline import (
    ChannelCurve,
    best_predictor,
    least_squares,
    predict_residuals,
    residual_cost,
    uniform_channel,
    uniform_knots,
)
from tests.clip_helpers import short_walk


def reference_bits(curve) -> float:
    """The rate the table must hold for a curve: its residual bits, 8 bits of record header and,
    for fitted knots, the bits of their gaps."""
    bits = residual_cost(curve.residuals()) + 8.0
    if not curve.uniform:
        bits += residual_cost(np.diff(np.concatenate([[0], curve.knots])) - 1)
    return bits


@pytest.fixture(scope="module")
def comp():
    return ClipCompressor(short_walk())


@pytest.mark.parametrize("knots", [[], [7, 30, 31, 55, 90], list(uniform_knots(120, 40))])
def test_basis_and_banded_fit_match_fitpack(comp, knots):
    knots = np.asarray(knots, dtype=np.int64)
    x, w = comp.coded[:, 4], comp.weights[:, 4]
    basis = Basis(comp.frames, knots, 3)
    fit = BandedFit(basis, w)
    c = fit.solve(x)
    assert np.allclose(c, least_squares(x, knots, w), rtol=1e-8, atol=1e-9)
    q = np.round(c * 10).astype(np.int64)
    curve = ChannelCurve(3, knots, 0.1, q)
    assert np.allclose(basis.evaluate(q * 0.1), curve.evaluate(comp.frames), atol=1e-12)
    # rows evaluate independently
    both = basis.evaluate(np.stack([q * 0.1, -q * 0.1]))
    assert np.allclose(both[1], -both[0])


def test_predictor_costs_are_best_predictor_row_by_row():
    rng = np.random.default_rng(3)
    q = np.cumsum(rng.integers(-4, 5, size=(9, 12)), axis=1)
    q[0] = 0  # ties: the first predictor wins, as np.argmin in best_predictor
    q[1] = np.arange(12) * 7  # a line: the linear predictor
    predictors, costs = predictor_costs(q)
    for row, p, cost in zip(q, predictors, costs, strict=True):
        assert p == best_predictor(row)
        assert cost == pytest.approx(residual_cost(predict_residuals(row, p)), rel=1e-12)
    assert predictors[0] == 0 and predictors[1] == 2


def test_rd_table_holds_the_one_curve_fits(comp):
    tau = comp.tau_for_size(int(raw_bytes(comp.motion) / 20))
    levels, betas, steps = range(-2, 3), (1.0, 2.0), (-1, 0, 1)
    table = comp.rd_options(tau, levels=levels, betas=betas, uniform_steps=steps,
                            every_count=True)
    most = max(comp.frames - 4, 1)
    counts = np.unique(np.round(np.geomspace(1, most, 36)).astype(int))
    refused = 0
    for i in (0, 7, comp.num_coded - 1):
        expected = [comp.curve(i, tau * math.exp(0.5 * k * math.log(2.0)), b)[0]
                    for k in levels for b in betas]
        for n in counts:
            for k in steps:
                step = comp._step(i, tau * math.exp(0.5 * k * math.log(2.0)), comp.beta)
                try:
                    expected.append(uniform_channel(comp.coded[:, i], int(n), step,
                                                    comp.weights[:, i]))
                except ValueError:  # a knot on nearly every frame: singular
                    expected.append(None)
        assert table.distortion.shape[1] == len(expected)
        refused += expected.count(None)
        for o, want in enumerate(expected):
            if want is None:
                assert table.option(i, o) is None and np.isinf(table.distortion[i, o])
                continue
            got = table.curve(i, o)
            assert np.array_equal(got.knots, want.knots) and got.step == want.step
            assert np.array_equal(got.coefficients, want.coefficients)
            assert (got.predictor, got.uniform, got.degree) == \
                (want.predictor, want.uniform, want.degree)
            assert table.rate[i, o] == pytest.approx(reference_bits(want), rel=1e-12)
            values = want.evaluate(comp.frames)
            d = np.mean((comp.weights[:, i] * (values - comp.coded[:, i])) ** 2)
            assert table.distortion[i, o] == pytest.approx(d, rel=1e-9)
    assert refused  # singular knot sets are refused in the table too


@pytest.mark.parametrize("frames,knots,degree", [(50, [5, 9, 20, 33, 40], 3), (50, [], 3),
                                                 (120, list(uniform_knots(120, 116)), 3),
                                                 (7, [3], 2), (30, [10, 11, 12], 1)])
def test_basis_rows_are_scipys_design_matrix(frames, knots, degree):
    from scipy.interpolate import BSpline

    from gateway.compress.bspline import knot_vector

    t = knot_vector(frames, np.asarray(knots), degree)
    design = BSpline.design_matrix(np.arange(frames, dtype=np.float64), t, degree)
    basis = Basis(frames, np.asarray(knots, dtype=np.int64), degree)
    assert np.array_equal(basis.start, design.indices.reshape(frames, degree + 1)[:, 0])
    assert np.allclose(basis.values, design.data.reshape(frames, degree + 1), rtol=0,
                       atol=1e-14)


def test_fit_channels_solves_each_channel_as_alone(comp):
    basis = Basis(comp.frames, uniform_knots(comp.frames, 12), 3)
    weights = comp.weights[:, :6].copy()
    together = fit_channels(basis, weights, comp.coded[:, :6])
    for c in range(6):
        alone = BandedFit(basis, weights[:, c]).solve(comp.coded[:, c])
        assert np.array_equal(together[c], alone)
    # one channel without weight is singular: its row is NaN, the others are still solved
    weights[:, 2] = 0.0
    some = fit_channels(basis, weights, comp.coded[:, :6])
    assert np.isnan(some[2]).all()
    assert np.array_equal(np.delete(some, 2, axis=0), np.delete(together, 2, axis=0))


def test_magnitude_bits_is_residual_cost_per_entry():
    r = np.array([[0, 1, -1, 7, -4095, 4095, 4096, -4097, 2**40, -(2**52)]], dtype=np.int64)
    bits = magnitude_bits(r)
    assert bits.shape == r.shape
    for got, x in zip(bits[0], r[0], strict=True):
        assert got == residual_cost(np.array([x]))


def test_rd_table_near_a_choice_keeps_its_neighbourhood(comp, monkeypatch):
    monkeypatch.setattr(rdtable, "PRUNE_LEVELS", False)  # every tolerance for every channel
    tau = comp.tau_for_size(int(raw_bytes(comp.motion) / 20))
    full = comp.rd_options(tau, every_count=True)
    first = comp.rd_options(tau)
    chosen = comp.rd_for_size(first, int(raw_bytes(comp.motion) / 20))
    near = comp.rd_options(tau, near=chosen)
    most = max(comp.frames - 4, 1)
    counts = np.unique(np.round(np.geomspace(1, most, 36)).astype(int))
    fitpack = full.distortion.shape[1] - 6 * len(counts)
    widest = [max(len(first.option(i, o)[2]) for o in range(fitpack)
                  if first.option(i, o) is not None) for i in range(comp.num_coded)]
    for table, wanted in ((first, comp.uniform_neighbourhood(counts, None, np.array(widest))),
                          (near, comp.uniform_neighbourhood(counts, chosen))):
        assert wanted.any(axis=1).all() and not wanted.all()
        kept = np.concatenate([np.ones((comp.num_coded, fitpack), dtype=bool),
                               np.repeat(wanted, 6, axis=1)], axis=1)
        assert np.array_equal(table.distortion[kept], full.distortion[kept])
        assert np.array_equal(table.rate[kept], full.rate[kept])
        assert np.isinf(table.distortion[~kept]).all() and np.isinf(table.rate[~kept]).all()
        for i in range(comp.num_coded):
            for o in np.flatnonzero(~kept[i]):
                assert table.option(i, o) is None
    capped = comp.uniform_neighbourhood(counts, None, np.array(widest))
    for i, curve in enumerate(chosen):
        # the first table goes ABOVE_FITPACK counts beyond FITPACK's most coefficients
        centre = np.argmin(np.abs(np.log(counts + 4) - np.log(widest[i])))
        assert np.flatnonzero(capped[i]).max() == min(centre + ABOVE_FITPACK, len(counts) - 1)
        assert capped[i, : centre + 1].all()
        # each channel's own coefficient count is among the counts kept for it next pass
        sizes = counts[comp.uniform_neighbourhood(counts, chosen)[i]] + 4
        assert np.min(np.abs(np.log(sizes) - np.log(len(curve.coefficients)))) <= \
            np.min(np.abs(np.log(counts + 4) - np.log(len(curve.coefficients))))


def test_rd_first_table_places_other_tolerances_only_where_fitpack_competes(comp):
    tau = comp.tau_for_size(int(raw_bytes(comp.motion) / 20))
    full = comp.rd_options(tau, every_count=True)  # every tolerance and count
    first = comp.rd_options(tau)
    betas = 3
    zero = list(rdtable.RD_LEVELS).index(0) * betas
    fitpack = len(rdtable.RD_LEVELS) * betas
    # τ's options are every channel's, as in the whole table
    assert np.array_equal(first.distortion[:, zero:zero + betas],
                          full.distortion[:, zero:zero + betas])
    others = np.array([c for c in range(fitpack) if not zero <= c < zero + betas])
    # the hull the decision sees: τ's options and the evenly knotted ones
    d, r = first.distortion.copy(), first.rate.copy()
    d[:, others] = r[:, others] = np.inf
    hull = hull_options(d, r)
    competes = np.array([np.any((h >= zero) & (h < zero + betas)) for h in hull])
    assert competes.any() and not competes.all()
    # the channels whose τ curves are on their hull have every tolerance, as the whole table
    assert np.array_equal(first.distortion[np.ix_(competes, others)],
                          full.distortion[np.ix_(competes, others)])
    assert np.isfinite(first.distortion[np.ix_(competes, others)]).any()
    # the others none: their τ curves are beaten by evenly knotted ones at every slope
    assert np.isinf(first.distortion[np.ix_(~competes, others)]).all()
    for i in np.flatnonzero(~competes):
        assert all(first.option(i, int(o)) is None for o in others)
    # the evenly knotted options tabulated are the whole table's
    tabulated = np.isfinite(first.distortion[:, fitpack:])
    assert np.array_equal(first.distortion[:, fitpack:][tabulated],
                          full.distortion[:, fitpack:][tabulated])


@pytest.mark.parametrize("frames", [240, 5000])  # 5000: knot distances too wide to pack
def test_frame_basis_rows_of_many_channels_are_scipys(frames):
    from scipy.interpolate import BSpline

    from gateway.compress.bspline import FrameBasis, knot_vector

    rng = np.random.default_rng(5)
    halves = [frames // 2, frames // 4, 3 * frames // 4]
    sets = [np.sort(halves[:n]) for n in (0, 1, 2, 3)]  # shared interval shapes
    sets += [np.sort(rng.choice(np.arange(1, frames - 1), size=9, replace=False))
             for _ in range(3)]
    sets.append(np.sort(np.array(halves)))
    basis = FrameBasis(frames, sets, 3)
    values = np.stack(basis.values, axis=1).reshape(len(sets), frames, 4)
    for c, knots in enumerate(sets):
        design = BSpline.design_matrix(np.arange(frames, dtype=np.float64),
                                       knot_vector(frames, knots, 3), 3)
        assert np.allclose(values[c], design.data.reshape(frames, 4), rtol=0, atol=1e-14)


def test_quantised_rows_are_the_entrywise_rounding():
    from gateway.compress.candidates import quantised_rows

    rng = np.random.default_rng(5)
    c = rng.standard_normal((7, 9)) * np.array([1e-3, 1, 10, 1e3, 1e6, 1, 1])[:, None]
    c[5, 3] = np.nan
    c[6, 0] = -np.inf
    c[2, :4] = [-0.2, 0.2, -0.5, 2.5]  # rounding to −0, and halves to even
    steps = np.array([1e-12, 1e-10, 0.5, 1.0, 3.0])[None, :] * rng.uniform(0.5, 2, (7, 1))
    scaled = c[:, None, :] / steps[:, :, None]
    with np.errstate(invalid="ignore"):
        ok = np.all(np.abs(scaled) < 2.0**50, axis=2)
    q = np.round(np.where(ok[:, :, None], scaled, 0.0)).astype(np.int64)
    got_ok, rounded = quantised_rows(c, steps)
    assert np.array_equal(got_ok, ok) and not ok.all() and ok.any()
    assert np.array_equal(rounded.astype(np.int64), q)
    # its products with the steps are the integers' own, bit for bit (signs of zero too)
    assert (rounded * steps[:, :, None]).tobytes() == (q * steps[:, :, None]).tobytes()
