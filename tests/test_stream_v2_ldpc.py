"""v2-ldpc: LDPC syndromes of channel groups decoded by BP from the soft side information."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from gateway.formats import read_bvh
from gateway.stream import StreamParams
from gateway.stream.channel import loss_trace
from gateway.stream.compact import CompactEncoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.groupcode import (
    GroupSyndromeCode,
    from_gray,
    to_gray,
    wrapped_bit_probabilities,
)
from gateway.stream.params import StreamParamsError
from gateway.stream.quantise import Quantiser
from gateway.stream.simulate import run, trace_length
from gateway.stream.softinfo import bit_probabilities

FIXTURE = Path(__file__).parent / "fixtures" / "cmu_60_01_short.bvh"
#: sha256 of every datagram (length-prefixed) of the fixture encoded with default v2 settings,
#: computed on main before v2-ldpc existed: v2's wire output must not change.
V2_DIGEST = "5d0b9a68057e999fec0a0fceaf8b169e2414388a261ab69c55079bfa919983b1"


@pytest.fixture(scope="module")
def motion():
    return read_bvh(FIXTURE).slice(0, 120)


def _digest(datagrams: list[bytes]) -> str:
    return hashlib.sha256(b"".join(len(d).to_bytes(2, "big") + d for d in datagrams)).hexdigest()


def test_v2_wire_output_is_unchanged():
    m = read_bvh(FIXTURE)
    enc = StreamEncoder(m.skeleton, m.fps, StreamParams(method="v2"), 7)
    datagrams = [d for f in m.channels for d in enc.push(f)] + enc.flush()
    assert _digest(datagrams) == V2_DIGEST


def test_gray_round_trip_and_wrapped_bits_match_the_unwrapped_distribution():
    u = np.arange(1 << 16)
    np.testing.assert_array_equal(from_gray(to_gray(u)), u)
    assert np.all(np.bitwise_count(to_gray(u[1:]) ^ to_gray(u[:-1])) == 1)
    # Away from the wrap, the wrapped bits are the plain bits of the code range.
    mu, sigma = np.array([1000.4, 30000.0, 52000.7]), np.array([3.0, 400.0, 2500.0])
    for gray in (False, True):
        np.testing.assert_allclose(wrapped_bit_probabilities(mu, sigma, gray),
                                   bit_probabilities(mu, sigma, 16, gray), atol=1e-12)
    # Across the wrap: an estimate at −2 steps is the same as one at 65534.
    a = wrapped_bit_probabilities(np.array([-2.0]), np.array([5.0]), True)
    b = wrapped_bit_probabilities(np.array([65534.0]), np.array([5.0]), True)
    np.testing.assert_allclose(a, b, atol=1e-12)
    assert 0.2 < a[0, 15] < 0.8  # the top bit is uncertain right at the wrap


@pytest.mark.parametrize("gray, rate", [(False, 0.85), (True, 0.95)])
def test_syndrome_and_a_near_estimate_decode_to_the_exact_codes(gray, rate):
    rng = np.random.default_rng(4)
    code = GroupSyndromeCode(rows=48, copies=3, column_weight=3, seed=1, gray=gray)
    N = 40
    truth = rng.integers(0, 1 << 16, (N, 6))
    truth[0, 0] = 65534  # an estimate across the wrap
    present = np.ones((N, 6), bool)
    present[:5, 5] = False  # groups of 5 channels
    truth[~present] = 0
    copy = rng.integers(0, 3, N)
    syn_one = code.syndrome(code.words(truth, present), copy)
    syndrome = np.zeros((N, 3 * 48), np.uint8)
    have = np.zeros((N, 3), bool)
    for i in range(N):
        syndrome[i, copy[i] * 48:(copy[i] + 1) * 48] = syn_one[i]
        have[i, copy[i]] = True
    sigma = np.full((N, 6), 3.0)
    mu = truth + rng.normal(0, 3.0, (N, 6))
    mu[0, 0] = -1.3  # unwrapped estimate of 65534 from the channel's previous value
    codes, ok = code.decode(mu, sigma, present, syndrome, have)
    assert ok.mean() >= rate  # natural binary's carries cost BP more often
    wrapped = np.mod(codes, 1 << 16)
    np.testing.assert_array_equal(wrapped[ok][present[ok]], truth[ok][present[ok]])
    assert codes[0, 0] == -2  # unwrapped near the estimate
    # A vague estimate leaves more unknown than 48 rows can pin: refused, not guessed.
    _, vague = code.decode(mu, np.full((N, 6), 3000.0), present, syndrome, have)
    assert not vague.any()
    # Two copies together pin what one cannot.
    both = have.copy()
    both[:, (copy + 1) % 3] = True
    full = np.zeros_like(syndrome)
    for r in range(3):
        full[:, r * 48:(r + 1) * 48] = code.syndrome(code.words(truth, present), np.full(N, r))
    wide_sigma = np.full((N, 6), 60.0)
    mu2 = truth + rng.normal(0, 60.0, (N, 6))
    _, one = code.decode(mu2, wide_sigma, present, full, have)
    codes2, two = code.decode(mu2, wide_sigma, present, full, both)
    assert two.sum() > one.sum()
    np.testing.assert_array_equal(np.mod(codes2[two], 1 << 16)[present[two]],
                                  truth[two][present[two]])


def _ldpc(**kw):
    base = dict(method="v2-ldpc", interleave_window=8, lookahead=4, budget=60_000.0,
                header_interval_s=0.5, syndrome_bits=48)
    return StreamParams(**{**base, **kw})


def test_plan_spends_the_budget_on_syndrome_copies_at_distinct_delays(motion):
    enc = CompactEncoder(motion.skeleton, motion.fps, _ldpc(), 1)
    plan = enc.plan
    assert plan.syndrome_bits == 48 and plan.copies.min() >= 2
    fps = motion.fps
    assert plan.bytes_per_slot <= 60_000.0 / fps
    # Less than one more syndrome per group would fit.
    assert plan.bytes_per_slot + len(plan.groups) * 48 / 8 > 60_000.0 / fps * 0.9
    delays = {}
    for f in plan.fields:
        for g, d in zip(f["syn_group"], f["syn_delay"], strict=True):
            delays.setdefault(int(g), []).append(int(d))
    assert all(len(set(d)) >= min(len(d), 4) for d in delays.values())
    with pytest.raises(StreamParamsError, match="syndrome_bits"):
        _ldpc(syndrome_bits=50)


def test_lost_keyframes_are_recovered_by_bp_to_the_exact_codes(motion):
    params = _ldpc()
    trace = loss_trace("thesis", trace_length(motion.frames), 0.4, 6.0, 3)
    res = run(motion, params, trace, seed=3)
    st = res.stats
    assert st["recovered_by_ldpc"] > 0.3 * st["keyframes_lost"]
    q = Quantiser(motion.skeleton, CompactEncoder(motion.skeleton, motion.fps, params, 1)
                  .params.translation_step)
    d = res.decoded.channels - motion.channels
    d = np.where(q.translation, d, (d + 180.0) % 360.0 - 180.0)
    within_half_step = np.abs(d) / q.step <= 0.5 + 1e-6
    received = motion.frames * q.num_channels - st["keyframes_lost"]
    # Every received and every BP-repaired keyframe is the exact code (a wrong repair would
    # lose a half-step cell that interpolation would have to win back by chance).
    assert within_half_step.sum() >= received + st["recovered_by_ldpc"]
    # Same bytes, same loss: the v2 wide repairs for comparison (both well below pure
    # interpolation's error).
    simple = run(motion, StreamParams(method="v2", interleave_window=8, lookahead=4,
                                      budget=60_000.0, header_interval_s=0.5), trace, seed=3)
    assert st["rmse_cm"] < 2 * simple.stats["rmse_cm"]
