"""Encoder → datagrams → decoder: exact without loss, robust to every kind of bad delivery."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.formats import read_bvh
from gateway.stream import StreamParams, packet
from gateway.stream.channel import burst_lengths, loss_trace, measure, thesis_parameters
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.simulate import run, simulate


@pytest.fixture(scope="module")
def motion():
    from pathlib import Path

    return read_bvh(Path(__file__).parent / "fixtures" / "cmu_60_01_short.bvh").slice(0, 150)


def _encode(motion, params, seed=0, stream_id=9):
    enc = StreamEncoder(motion.skeleton, motion.fps, params, stream_id, seed=seed)
    per_push = [enc.push(f) for f in motion.channels]
    return [d for ds in per_push for d in ds] + enc.flush()


def _decode(datagrams, decoder=None):
    dec = decoder or StreamDecoder()
    out = []
    for d in datagrams:
        dec.feed(d)
        out += dec.pop_ready()
    out += dec.finish()
    return dec, out


def _frames(out, n):
    got = dict(out)
    assert sorted(got) == list(range(n)), "every frame decoded exactly once"
    return np.stack([got[i] for i in range(n)])


@pytest.mark.parametrize("method", ["simple", "interleaved", "ildpc"])
@pytest.mark.parametrize("clip", ["cmu_60_01_short.bvh", "12_03_short.bvh"])
def test_no_loss_is_bit_exact_float32(fixtures, method, clip):
    m = read_bvh(fixtures / clip).slice(0, 100)
    datagrams = _encode(m, StreamParams(method=method, interleave_window=12, syndrome_offset=5,
                                        lookahead=6))
    assert all(len(d) <= 512 for d in datagrams)
    dec, out = _decode(datagrams)
    expected = m.channels.astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(_frames(out, m.frames), expected)
    assert dec.skeleton.fingerprint() == m.skeleton.fingerprint()
    assert dec.fps == pytest.approx(m.fps) and dec.ended
    assert dec.counters["lost"] == 0 and dec.counters["malformed"] == 0


def test_frames_come_out_online_in_order_after_the_window(motion):
    params = StreamParams(method="ildpc", interleave_window=10, syndrome_offset=4, lookahead=5)
    for batch in (1, 4):
        enc = StreamEncoder(motion.skeleton, motion.fps, params, 3)
        dec = StreamDecoder(batch_frames=batch)
        seen = []
        for i, frame in enumerate(motion.channels):
            for d in enc.push(frame):
                dec.feed(d)
            seen += [k for k, _ in dec.pop_ready()]
            if i >= params.span + params.lookahead + batch:
                lag = i - params.span - params.lookahead - seen[-1]
                assert 0 <= lag < batch
        assert seen == list(range(len(seen)))


def test_duplicated_reordered_late_and_missing_datagrams(motion):
    params = StreamParams(method="ildpc", interleave_window=16, syndrome_offset=8, lookahead=8)
    datagrams = _encode(motion, params, seed=4)
    rng = np.random.default_rng(1)
    data = [i for i, d in enumerate(datagrams) if d[3] == packet.DATA]
    dropped = set(rng.choice(data, len(data) // 5, replace=False).tolist())
    stream = [d for i, d in enumerate(datagrams) if i not in dropped]
    stream += stream[40:60]  # duplicates, arriving late
    # local reordering: swap neighbours
    for i in range(5, len(stream) - 1, 7):
        stream[i], stream[i + 1] = stream[i + 1], stream[i]
    dec, out = _decode(stream)
    frames = _frames(out, motion.frames)
    c = dec.counters
    assert c["duplicate"] + c["late"] > 0
    assert c["lost"] > 0 and c["lost"] == c["recovered_ldpc"] + c["interpolated"]
    assert c["recovered_ldpc"] > 0
    assert np.all(np.isfinite(frames))
    err = np.abs(frames - motion.channels)
    assert np.median(err) < 1e-3 and err.max() < 90


def test_syndromes_repair_what_interpolation_only_estimates(motion):
    params = StreamParams(method="ildpc", interleave_window=16, syndrome_offset=8, lookahead=8)
    datagrams = _encode(motion, params, seed=2)
    # Lose every fragment of frame 60 for the left wrist, keep its syndrome (carried by frame 52).
    wrist = motion.skeleton.index("LeftHand") if "LeftHand" in motion.skeleton.names else 20
    kept = []
    for d in datagrams:
        p = packet.parse(d)
        if isinstance(p, packet.DataPacket):
            f = p.fragments.copy()
            hit = (f["key_time"] == 60) & (f["joint_id"] == wrist)
            if hit.any():
                f = f[~hit]
                if not len(f):
                    continue
                d = packet.serialize(packet.DataPacket(p.stream_id, p.sequence, p.clock, f,
                                                       p.syndrome_bytes))
        kept.append(d)
    dec, out = _decode(kept)
    frames = _frames(out, motion.frames)
    assert dec.counters["lost"] == 1 and dec.counters["recovered_ldpc"] == 1
    np.testing.assert_array_equal(frames, motion.channels.astype(np.float32).astype(np.float64))


def test_missing_syndromes_fall_back_to_interpolation(motion):
    params = StreamParams(method="ildpc", interleave_window=16, syndrome_offset=8, lookahead=8)
    datagrams = _encode(motion, params)
    stripped = []
    for d in datagrams:
        p = packet.parse(d)
        if isinstance(p, packet.DataPacket):
            f = p.fragments.copy()
            f["key_type"] &= ~np.uint8(packet.HAS_SYNDROME)
            keep = f["key_time"] % 10 != 3  # and lose frames 3, 13, 23, ...
            d = packet.serialize(packet.DataPacket(p.stream_id, p.sequence, p.clock, f[keep],
                                                   p.syndrome_bytes)) if keep.any() else None
        if d is not None:
            stripped.append(d)
    dec, out = _decode(stripped)
    frames = _frames(out, motion.frames)
    assert dec.counters["recovered_ldpc"] == 0 and dec.counters["interpolated"] > 0
    assert np.abs(frames - motion.channels).max() < 5.0


def test_malformed_datagrams_are_counted_and_dropped_never_raised(motion):
    params = StreamParams(method="ildpc", interleave_window=8, syndrome_offset=4, lookahead=4)
    datagrams = _encode(motion.slice(0, 40), params)
    good = datagrams[5]
    garbage = [b"", b"\x00", b"MG" + b"\xff" * 40, good[:-3], good[:30] + b"x" + good[31:],
               bytes(range(256)) * 3, good[:2] + b"\x07" + good[3:]]
    rng = np.random.default_rng(0)
    garbage += [bytes(rng.integers(0, 256, rng.integers(1, 600)).astype(np.uint8))
                for _ in range(200)]
    # Well-formed packets with nonsense inside: unknown joint, key type, non-finite values.
    p = packet.parse(good)
    for field, value in (("joint_id", 999), ("key_type", 0x3F), ("values", np.nan),
                         ("key_time", 10**9)):
        f = p.fragments.copy()
        f[field][0] = value
        garbage.append(packet.serialize(packet.DataPacket(p.stream_id, p.sequence, p.clock, f,
                                                          p.syndrome_bytes)))
    dec = StreamDecoder()
    mixed = datagrams[:3] + garbage + datagrams[3:]
    dec, out = _decode(mixed, dec)
    assert dec.counters["malformed"] >= len(garbage) - 5
    assert any(k.startswith("malformed_") and k != "malformed" for k in dec.counters)
    # The stream still decodes exactly: the garbage changed nothing.
    expected = motion.channels[:40].astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(_frames(out, 40), expected)


def test_decoder_joins_mid_stream_from_a_repeated_header(motion):
    params = StreamParams(method="interleaved", interleave_window=8, header_interval_s=0.5,
                          lookahead=4)
    datagrams = _encode(motion, params)
    headers = [i for i, d in enumerate(datagrams) if d[3] == packet.STREAM_HEADER]
    assert len(headers) >= 3 * 4  # repeated every 0.5 s of a 2.5 s clip, in several parts
    start = headers[len(headers) // 2]
    dec, out = _decode(datagrams[start - 7:])
    got = dict(out)
    assert got and max(got) == motion.frames - 1
    first = min(got)
    assert 0 < first < motion.frames
    for k, v in got.items():
        if k >= first + params.span:
            np.testing.assert_array_equal(v, motion.channels[k].astype(np.float32))


def test_other_streams_are_ignored(motion):
    params = StreamParams(method="simple", lookahead=2)
    a = _encode(motion.slice(0, 30), params, stream_id=1)
    b = _encode(motion.slice(30, 60), params, stream_id=2)
    dec, out = _decode([x for pair in zip(a, b, strict=False) for x in pair])
    assert dec.stream_id == 1 and dec.counters["wrong_stream"] > 0
    np.testing.assert_array_equal(_frames(out, 30),
                                  motion.channels[:30].astype(np.float32).astype(np.float64))


def test_thesis_loss_model_hits_the_requested_loss_and_burst():
    co, ch = thesis_parameters(0.4, 12.0)
    assert 0.9 < co < 1.0
    trace = loss_trace("thesis", 200_000, 0.4, 12.0, seed=3)
    loss, burst = measure(trace)
    assert loss == pytest.approx(0.4, abs=0.04) and burst == pytest.approx(12, rel=0.15)
    # Burnt in: the first packets are not special (the literal P_1 = U start would be).
    starts = np.array([loss_trace("thesis", 50, 0.4, 12.0, seed=s)[:50].mean()
                       for s in range(300)])
    assert starts.mean() == pytest.approx(0.4, abs=0.05)
    lengths = burst_lengths(trace)
    assert np.median(lengths) <= 4  # heavy-tailed: short median, long mean
    gil = loss_trace("gilbert", 200_000, 0.4, 12.0, seed=3)
    assert measure(gil) == pytest.approx((0.4, 12.0), rel=0.05)
    np.testing.assert_array_equal(trace, loss_trace("thesis", 200_000, 0.4, 12.0, seed=3))


def test_simulation_reports_measured_loss_and_same_trace_for_every_method(motion):
    trace = loss_trace("thesis", 4000, 0.4, 12.0, seed=1)
    results = {m: run(motion, StreamParams(method=m, interleave_window=16, syndrome_offset=8,
                                           lookahead=8), trace).stats
               for m in ("simple", "interleaved", "ildpc")}
    for stats in results.values():
        assert 0 < stats["loss_rate"] < 1 and stats["mean_burst"] >= 1
        assert stats["rmse_cm"] > 0 and stats["bytes_per_frame"] > 0
    assert results["ildpc"]["recovered_by_ldpc"] > 0
    assert results["simple"]["recovered_by_ldpc"] == 0
    assert results["ildpc"]["bytes_per_frame"] > results["simple"]["bytes_per_frame"]
    none = simulate(motion, StreamParams(method="ildpc", interleave_window=16, syndrome_offset=8,
                                         lookahead=8), loss=0.0, burst=12)
    assert none.stats["rmse_cm"] < 1e-4 and none.stats["loss_rate"] == 0


def test_finish_on_idle_flushes_but_a_resumed_stream_keeps_decoding(motion):
    params = StreamParams(method="interleaved", interleave_window=8, lookahead=4)
    enc = StreamEncoder(motion.skeleton, motion.fps, params, 4)
    dec = StreamDecoder(batch_frames=1)
    out = []
    for frame in motion.channels[:60]:
        for d in enc.push(frame):
            dec.feed(d)
    out += dec.finish()  # idle: everything received so far comes out
    assert out[-1][0] >= 50 and not dec.ended
    for frame in motion.channels[60:]:
        for d in enc.push(frame):
            dec.feed(d)
        out += dec.pop_ready()
    for d in enc.flush():
        dec.feed(d)
    out += dec.finish()
    got = dict(out)
    assert dec.ended and max(got) == motion.frames - 1
    assert dec.counters["late"] > 0  # the fragments of frames flushed early came too late
    for k in range(70, motion.frames):
        np.testing.assert_array_equal(got[k], motion.channels[k].astype(np.float32))
