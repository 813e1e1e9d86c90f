"""The fast paths of the compressor give what the slow ones give: FITPACK's knots without its
smoothing solve, the coder's size without coding, one-channel distortion without whole-skeleton
kinematics, and the searches the same file every time."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.interpolate import splrep

from gateway.compress.allocate import SampledDistortion
from gateway.compress.clipfile import encode_payload, payload_bits, payload_bytes_estimate
from gateway.compress.codec import ClipCompressor, compress
from gateway.compress.entropy import encode_ints, estimate_int_bits
from gateway.compress.knots import dierckx_knots
from gateway.formats import read_bvh
from tests.conftest import FIXTURES


@pytest.fixture(scope="module")
def comp():
    return ClipCompressor(read_bvh(FIXTURES / "cmu_60_01_short.bvh"))


def _fitpack_knots(values, smoothing, weights):
    t, _, _ = splrep(np.arange(len(values), dtype=float), values, w=weights, k=3, s=smoothing)
    return t[4:-4].astype(np.int64)


def test_knot_placement_is_fitpacks(comp):
    same = total = 0
    for tau in (0.05, 0.01, 0.003):
        for i in range(0, comp.num_coded, 3):
            s = comp.frames * tau**2
            ours = dierckx_knots(comp.coded[:, i], s, comp.weights[:, i])
            assert ours is not None
            ref = _fitpack_knots(comp.coded[:, i], s, comp.weights[:, i])
            same += np.array_equal(ours, ref)
            total += 1
            # whatever the knots, they meet the thesis criterion
            _, fp, _, _ = splrep(np.arange(comp.frames, dtype=float), comp.coded[:, i],
                                 w=comp.weights[:, i], k=3, t=ours.astype(float), full_output=1)
            assert fp <= s * (1 + 1e-3)
    # FITPACK and the replay agree knot for knot on (nearly) every channel
    assert same >= 0.95 * total


def test_knot_placement_leaves_interpolation_to_fitpack():
    y = np.sin(np.arange(40) / 3.0)
    assert dierckx_knots(y, 0.0) is None


@pytest.mark.parametrize("signed,context_bits,values", [
    (True, 2, np.round(np.random.default_rng(3).laplace(0, 4, 6000)).astype(int)),
    (True, 3, np.round(np.random.default_rng(4).laplace(0, 300, 3000)).astype(int)),
    (False, 1, np.random.default_rng(5).integers(0, 3, 4000)),
])
def test_size_estimate_matches_the_coder(signed, context_bits, values):
    from gateway.compress.entropy import IntModel, RangeEncoder

    enc = RangeEncoder()
    model = IntModel(signed=signed, context_bits=context_bits)
    for v in values.tolist():
        model.encode(enc, v)
    real = len(enc.finish())
    est = estimate_int_bits(values, signed, context_bits).sum() / 8
    assert abs(est - real) <= 0.01 * real + 4
    if context_bits == 2 and signed:
        assert len(encode_ints(values.tolist())) == real


def test_payload_estimate_matches_the_coded_payload(comp):
    for tau in (0.03, 0.005):
        curves, _ = comp.build(tau)
        real = len(encode_payload(curves, comp.frames))
        est = payload_bytes_estimate(float(payload_bits(curves).sum()))
        assert abs(est - real) <= 0.01 * real + 4
        assert abs(comp.estimated_size(curves) - len(comp.encode(curves))) <= 0.01 * real + 4


def test_one_channel_distortion_is_whole_skeleton_kinematics(comp):
    tau = 0.01
    a = np.zeros(comp.num_coded)
    sampler = SampledDistortion(comp.coded_skeleton, comp.positions[comp.sample],
                                comp.cost_joints)
    values = comp.build(tau, a)[1]
    base = sampler.set_state(comp.decoded_channels(values[comp.sample]))
    assert base == pytest.approx(comp.distortion(values, comp.sample, comp.cost_joints),
                                 rel=1e-12)
    for i in range(comp.num_coded):
        trial = a.copy()
        trial[i] = 1.0
        full = comp.distortion(comp.build(tau, trial)[1], comp.sample, comp.cost_joints)
        fast = sampler.cost_with(comp.plain[i],
                                 comp.curve(i, tau * math.exp(1.0))[1][comp.sample])
        assert fast == pytest.approx(full, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("kw", [{"ratio": 25.0, "method": "fixed"},
                                {"ratio": 25.0, "method": "optimized", "max_iter": 3},
                                {"max_error_cm": 2.0, "method": "fixed"}])
def test_searched_compression_is_deterministic_and_fits(kw):
    motion = read_bvh(FIXTURES / "cmu_60_01_short.bvh").slice(0, 120)
    first = compress(motion, **kw)
    second = compress(motion, **kw)
    assert first.data == second.data
    if "ratio" in kw:
        assert first.ratio >= kw["ratio"]
    else:
        assert first.rmse_cm <= kw["max_error_cm"]


def test_alpha_schedule_refines_where_fixed_steps_stall():
    """Cost Σ w_i·exp(s_i) at constant Σ s_i: the optimum is off the α grid, so halving α when
    no pair gains gets closer to it than stopping does, and never ends worse."""
    from gateway.compress.allocate import optimise_allocation

    w = np.array([1.0, 10.0, 3.0, 5.0])
    optimum = np.log(w.prod() ** 0.25 / w)  # equal w_i·exp(s_i), Σ s_i = 0

    def cost(s):
        return float(np.sum(w * np.exp(s)))

    def size(s):
        return int(round(-1000 * np.sum(s)))

    plain = optimise_allocation(np.zeros(4), cost, size, 0, alpha=0.8, max_iter=40)
    refined = optimise_allocation(np.zeros(4), cost, size, 0, alpha=0.8, max_iter=40,
                                  min_alpha=0.05)
    assert refined.cost <= plain.cost
    assert refined.cost < cost(optimum) * 1.01
    assert size(refined.offsets) <= 0
    assert np.all(np.diff(refined.history) <= 0)


def test_shared_local_rotations_give_the_same_orders_recoding_and_positions():
    from gateway.compress.represent import choose_orders, convert_channels, recoded_skeleton
    from gateway.skeleton.kinematics import forward_kinematics, local_rotations

    motion = read_bvh(FIXTURES / "cmu_60_01_short.bvh")
    sk, ch = motion.skeleton, motion.channels
    local = local_rotations(sk, ch, fast=True)
    orders = choose_orders(sk, ch)
    assert orders  # some joints of this fixture are recoded
    assert choose_orders(sk, ch, local) == orders
    coded = recoded_skeleton(sk, orders)
    assert np.array_equal(convert_channels(sk, coded, ch, fast=True, local=local),
                          convert_channels(sk, coded, ch, fast=True))
    assert np.array_equal(forward_kinematics(sk, ch, fast=True, local=local),
                          forward_kinematics(sk, ch, fast=True))
    comp = ClipCompressor(motion, fast_kinematics=True)
    assert comp.orders == orders
    assert np.array_equal(comp.positions, forward_kinematics(sk, ch, fast=True))
