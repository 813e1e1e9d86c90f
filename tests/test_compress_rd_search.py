"""rd's size search machinery: the batched range coder, the hull-reduced equal-slope choice and
the per-curve caches give exactly what the plain versions give."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from gateway.compress.allocate import EqualSlope, choose_at_slope, lagrangian_allocation
from gateway.compress.clipfile import _Models, encode_payload, step_code
from gateway.compress.codec import ClipCompressor, raw_bytes
from gateway.compress.entropy import MAX_BITS, IntModel, RangeEncoder
from gateway.compress.spline import ChannelCurve
from gateway.formats import read_bvh
from gateway.skeleton.kinematics import forward_kinematics
from tests.clip_helpers import short_walk
from tests.conftest import FIXTURES


@pytest.fixture(scope="module")
def motion():
    return short_walk()


@pytest.fixture(scope="module")
def table(motion):
    comp = ClipCompressor(motion)
    return comp, comp.rd_options(comp.tau_for_size(raw_bytes(motion) // 20))


def one_by_one(models, which, values, enc):
    for w, v in zip(which, values, strict=True):
        models[w].encode(enc, int(v))


@pytest.mark.parametrize("seed", range(6))
def test_batched_coder_writes_the_bytes_and_states_of_the_one_by_one_coder(seed):
    rng = np.random.default_rng(seed)
    models = [IntModel(signed=bool(s), context_bits=int(b))
              for s, b in zip(rng.integers(0, 2, 4), rng.integers(0, 4, 4), strict=True)]
    models[0].signed = True
    n = 2000
    which = rng.integers(0, 4, n)
    widths = rng.choice([1, 3, 40, 5000, 2**20, 2**40 - 1], n)
    values = rng.integers(0, 2**62, n) % (widths + 1)
    values = np.where(rng.random(n) < 0.3, 0, values)
    signed = np.array([m.signed for m in models])[which]
    values = np.where(signed & (rng.random(n) < 0.5), -values, values)
    values[:4], which[:4] = [2**40 - 1, -(2**40 - 1), 2**39, -1], 0
    plain, batched = copy.deepcopy(models), copy.deepcopy(models)
    a, b = RangeEncoder(), RangeEncoder()
    for enc, ms, batch in ((a, plain, False), (b, batched, True)):
        enc.encode_direct(5, 3)  # a coder mid-stream, models that keep adapting after
        (enc.encode_ints(ms, which, values) if batch else one_by_one(ms, which, values, enc))
        ms[1].encode(enc, 3)
        enc.encode_direct(9, 4)
    assert a.finish() == b.finish()
    for p, q in zip(plain, batched, strict=True):
        assert (p.zero, p.sign, p.length, p.mantissa) == (q.zero, q.sign, q.length, q.mantissa)


def test_batched_coder_refuses_what_the_models_refuse_before_coding_anything():
    enc = RangeEncoder()
    with pytest.raises(ValueError, match="unsigned model cannot code -2"):
        enc.encode_ints([IntModel(signed=False), IntModel()], [1, 0, 1], [-1, -2, 3])
    with pytest.raises(ValueError, match="too large"):
        enc.encode_ints([IntModel()], [0, 0], [1, 2**MAX_BITS])
    assert enc.finish() == RangeEncoder().finish()


def test_payload_is_the_record_by_record_coding(table):
    comp, rd = table
    curves = rd.pick(rd.allocation(8.0 * raw_bytes(comp.motion) / 25))
    enc, m = RangeEncoder(), _Models()
    previous = 0
    for c in curves:  # the record layout as the module docstring gives it
        m.count.encode(enc, 2 * len(c.knots) + int(c.uniform))
        last = 0
        for k in (c.knots if not c.uniform else []):
            m.gap.encode(enc, int(k) - last - 1)
            last = int(k)
        m.step.encode(enc, step_code(c.step) - previous)
        previous = step_code(c.step)
        m.predictor.encode(enc, c.predictor)
        for i, r in enumerate(c.residuals().tolist()):
            (m.start if i < max(c.predictor, 1) else m.residual).encode(enc, r)
    assert encode_payload(curves, comp.frames) == enc.finish()
    with pytest.raises(ValueError, match="not on the format's grid"):
        odd = curves[0]
        encode_payload([ChannelCurve(odd.degree, odd.knots, odd.step * 1.01, odd.coefficients,
                                     odd.predictor, odd.uniform)], comp.frames)


def plain_allocation(distortion, rate, budget):
    """lagrangian_allocation's bisection over the whole table, as it was written first."""
    def total(lam):
        choice = choose_at_slope(distortion, rate, lam)
        return float(rate[np.arange(len(choice)), choice].sum()), choice

    lo, hi = 0.0, 1.0
    while total(hi)[0] > budget and hi < 1e30:
        hi *= 4.0
    if total(hi)[0] > budget:
        return np.argmin(rate, axis=1)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if total(mid)[0] > budget else (lo, mid)
    return total(hi)[1]


def test_hull_choice_is_the_whole_table_choice_on_a_real_table(table):
    _, rd = table
    slopes = EqualSlope(rd.distortion, rd.rate)
    assert slopes.d.shape[1] < rd.distortion.shape[1] / 3  # the point: far fewer options
    cheapest = float(np.min(rd.rate, axis=1).sum())
    for budget in np.linspace(0.99 * cheapest, 1.2 * float(np.nansum(
            np.where(np.isfinite(rd.rate), rd.rate, np.nan).max(axis=1))), 60):
        assert np.array_equal(slopes.allocate(budget),
                              plain_allocation(rd.distortion, rd.rate, budget))
    for lam in np.geomspace(1e-14, 1e8, 80):
        assert np.array_equal(slopes.choose(lam), choose_at_slope(rd.distortion, rd.rate, lam))


@pytest.mark.parametrize("seed", range(4))
def test_hull_choice_keeps_ties_infinities_and_unreachable_budgets(seed):
    rng = np.random.default_rng(seed)
    d = rng.integers(0, 6, (12, 25)).astype(float)  # small integers: many exact ties
    r = rng.integers(0, 8, (12, 25)).astype(float)
    d[rng.random(d.shape) < 0.2] = np.inf
    r[rng.random(r.shape) < 0.1] = np.inf
    d[3] = np.inf  # a channel with no finite option: option 0, as np.argmin takes it
    for budget in (-1.0, 0.0, 3.0, 20.0, 40.0, 60.0, 1e9):
        assert np.array_equal(lagrangian_allocation(d, r, budget),
                              plain_allocation(d, r, budget))
    for lam in (0.25, 0.5, 1.0, 2.0, 1e-9, 1e9):
        assert np.array_equal(EqualSlope(d, r).choose(lam), choose_at_slope(d, r, lam))


def test_picks_share_curves_and_the_caches_follow_them(table):
    comp, rd = table
    budget = 8.0 * raw_bytes(comp.motion) / 25
    first, again = rd.pick(rd.allocation(budget)), rd.pick(rd.allocation(budget))
    assert all(a is b for a, b in zip(first, again, strict=True))
    size = comp.estimated_size(first)
    # equal curves that are other objects are estimated afresh, to the same size
    copies = [copy.deepcopy(c) for c in first]
    assert comp.estimated_size(copies) == size == comp.estimated_size(again)
    values = comp.values(first)
    assert np.array_equal(values, np.stack([c.evaluate(comp.frames) for c in copies], axis=1))
    values[:, 0] += 1.0  # the caller's array is its own
    assert np.array_equal(comp.values(first)[:, 0], first[0].evaluate(comp.frames))


def test_cached_distances_are_the_distances(table):
    comp, rd = table
    values = comp.values(rd.pick(rd.allocation(8.0 * raw_bytes(comp.motion) / 25)))
    fk = forward_kinematics(comp.coded_skeleton, comp.decoded_channels(values), fast=comp.fast)
    d = np.linalg.norm(fk - comp.positions, axis=-1)
    real = comp.skeleton.real_joints
    assert comp.distortion(values) == float(np.mean(d[:, real]))
    assert np.array_equal(comp.joint_errors(values), d[:, real].mean(axis=0))
    rmse, rmse_end, top = comp.report(values)
    assert (rmse, top) == (float(d[:, real].mean()) * comp.unit_cm,
                           float(d[:, real].max()) * comp.unit_cm)
    moved = values.copy()
    moved[5, 3] += 0.5  # one value changed: not the cached distances
    assert comp.distortion(moved) != comp.distortion(values)
    assert math.isfinite(rmse_end)


def frame_loop_euler(skeleton, channels):
    """continuous_euler as one loop over frames (how it was first written)."""
    out = np.array(channels, dtype=np.float64, copy=True)
    cols = [[int(skeleton.channel_starts[j]) + k for k, c in enumerate(joint.channels)
             if c.endswith("rotation")] for j, joint in enumerate(skeleton.joints)]
    idx = np.array([c for c, joint in zip(cols, skeleton.joints, strict=True)
                    if len(c) == 3 and len(set(joint.rotation_order)) == 3])
    angles = out[:, idx]
    alt = angles + np.array([180.0, 0.0, 180.0])
    alt[..., 1] = 180.0 - angles[..., 1]
    prev = angles[0]
    for f in range(len(angles)):
        a = angles[f] + 360.0 * np.round((prev - angles[f]) / 360.0)
        b = alt[f] + 360.0 * np.round((prev - alt[f]) / 360.0)
        take_b = np.sum((b - prev) ** 2, axis=1) < np.sum((a - prev) ** 2, axis=1)
        prev = np.where(take_b[:, None], b, a)
        out[f, idx] = prev
    return out


@pytest.mark.parametrize("noise", [0.0, 2.0, 60.0])
def test_continuous_euler_is_the_frame_loop(noise):
    from gateway.compress.codec import continuous_euler

    m = read_bvh(FIXTURES / "12_03_short.bvh")
    rng = np.random.default_rng(3)
    # noise of 60° wraps and flips triples every few frames; 2° now and then
    channels = m.channels + rng.normal(0.0, noise, m.channels.shape)
    channels[100:140, 3:6] += 720.0  # whole turns in the file
    mine, loop = continuous_euler(m.skeleton, channels), frame_loop_euler(m.skeleton, channels)
    assert np.array_equal(mine.view(np.int64), loop.view(np.int64))  # -0.0 included


@pytest.mark.parametrize("seed", range(3))
def test_stream_events_join_to_the_whole_stream_estimate(seed):
    from gateway.compress.entropy import IntEvents, estimate_int_bits

    rng = np.random.default_rng(seed)
    values = rng.integers(-1, 2, 3000) * (rng.integers(0, 2**40, 3000)
                                          % rng.choice([2, 9, 300, 2**30], 3000))
    pieces = np.split(values, np.sort(rng.integers(0, 3000, 7)))
    joined = IntEvents.join([IntEvents.of(p, True, 3) for p in pieces]).costs()
    whole = estimate_int_bits(values, True, 3)
    assert np.array_equal(joined.view(np.int64), whole.view(np.int64))  # bit for bit


def test_payload_bits_from_kept_records_are_the_payload_bits(table):
    from gateway.compress.clipfile import payload_bits

    comp, rd = table
    records: dict = {}
    for ratio in (8, 25, 60):
        curves = rd.pick(rd.allocation(8.0 * raw_bytes(comp.motion) / ratio))
        plain = payload_bits(curves)
        for _ in range(2):  # first filling the records, then from them
            kept = payload_bits(curves, records=records)
            assert np.array_equal(kept.view(np.int64), plain.view(np.int64))
    assert len(records) > len(curves)
    assert np.array_equal(payload_bits(curves[:1], records=records),
                          payload_bits(curves[:1]))


def test_files_with_kept_skeleton_blocks_are_the_plain_files(table):
    from dataclasses import replace

    from gateway.compress.clipfile import decode_clip, encode_clip

    comp, rd = table
    clip = comp.clip(rd.pick(rd.allocation(8.0 * raw_bytes(comp.motion) / 25)))
    assert clip.blocks is not None
    data = encode_clip(clip)
    assert data == encode_clip(replace(clip, blocks=None))
    assert decode_clip(data).frames == comp.frames


def test_channel_motions_of_one_motion_twice_are_the_same(motion):
    from gateway.compress.allocate import channel_leverage

    first = channel_leverage(motion.skeleton, motion.channels)
    again = channel_leverage(motion.skeleton, motion.channels)  # from the kept transforms
    other = motion.channels.copy()
    other[:, 5] += 10.0
    assert np.array_equal(first, again)
    assert not np.array_equal(channel_leverage(motion.skeleton, other), first)
    assert np.array_equal(channel_leverage(motion.skeleton, motion.channels), first)
