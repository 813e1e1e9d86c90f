"""Wire v2: quantiser, soft side information, erasure code, the compact codec's robustness."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.stats import norm
from wire_helpers import wrapped_error_steps

from gateway.formats import read_bvh
from gateway.skeleton.resample import resample
from gateway.stream import StreamParams, packet
from gateway.stream.channel import loss_trace
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.erasure import ReedSolomon
from gateway.stream.params import COMPACT_METHODS, StreamParamsError
from gateway.stream.quantise import Quantiser
from gateway.stream.rate import added_delay_frames
from gateway.stream.simulate import run, trace_length
from gateway.stream.softinfo import bit_probabilities, coset_decode, llr


@pytest.fixture(scope="module")
def motion():
    from pathlib import Path

    return read_bvh(Path(__file__).parent / "fixtures" / "cmu_60_01_short.bvh").slice(0, 120)


def _params(method="v2", **kw):
    base = dict(method=method, interleave_window=8, lookahead=4, budget=60_000.0,
                header_interval_s=0.5)
    return StreamParams(**{**base, **kw})


def _encode(motion, params, stream_id=5):
    enc = StreamEncoder(motion.skeleton, motion.fps, params, stream_id)
    return [d for f in motion.channels for d in enc.push(f)] + enc.flush()


def _decode(datagrams):
    dec = StreamDecoder()
    out = []
    for d in datagrams:
        dec.feed(d)
        out += dec.pop_ready()
    return dec, dict(out + dec.finish())


def test_quantiser_round_trip_within_half_a_step(motion):
    q = Quantiser(motion.skeleton, translation_step=0.01)
    rng = np.random.default_rng(0)
    values = motion.channels + rng.uniform(-400, 400, motion.channels.shape) * ~q.translation
    codes = q.codes(values)
    assert codes.dtype == np.uint16
    back = q.values(q.unwrap(codes, values / q.step))
    assert np.all(wrapped_error_steps(values, back, q) <= 0.5 + 1e-9)
    # Unwrapping follows a continuous curve across ±180° and a wrap of the translation range.
    ramp = np.linspace(-170, 530, 200)
    u = q.unwrap(q.codes(np.tile(ramp[:, None], q.num_channels))[:, 3],
                 np.r_[ramp[0], ramp[:-1]] / q.step[3])
    assert not q.translation[3]
    np.testing.assert_allclose(u * q.step[3], ramp, atol=q.step[3] / 2 + 1e-9)


@pytest.mark.parametrize("method", ["v2", "repetition", "erasure"])
def test_no_loss_is_the_quantisation_alone(motion, method):
    datagrams = _encode(motion, _params(method))
    dec, got = _decode(datagrams)
    assert sorted(got) == list(range(motion.frames))
    q = Quantiser(motion.skeleton, dec.params.translation_step)
    err = wrapped_error_steps(motion.channels, np.stack([got[i] for i in range(motion.frames)]),
                              q)
    assert err.max() <= 0.5 + 1e-6
    assert dec.counters["malformed"] == 0 and dec.counters["lost"] == 0


def test_joins_mid_stream_after_a_header_repeat(motion):
    params = _params()
    enc = StreamEncoder(motion.skeleton, motion.fps, params, 7)
    per_frame = [enc.push(f) for f in motion.channels]
    tail = enc.flush()
    join = 40  # the decoder comes up here: the first header it sees is the repeat at frame 45
    datagrams = [d for ds in per_frame[join:] for d in ds] + tail
    repeats = [i for i, ds in enumerate(per_frame) if any(d[3] == packet.STREAM_HEADER
                                                          for d in ds)]
    first_header = min(i for i in repeats if i >= join)
    dec, got = _decode(datagrams)
    assert dec.params.method == "v2" and dec.skeleton.fingerprint() == \
        motion.skeleton.fingerprint()
    assert min(got) <= first_header and max(got) == motion.frames - 1
    q = Quantiser(motion.skeleton, dec.params.translation_step)
    frames = range(first_header, motion.frames)
    err = wrapped_error_steps(motion.channels[first_header:],
                              np.stack([got[i] for i in frames]), q)
    assert err.max() <= 0.5 + 1e-6


def test_truncated_padded_and_wrong_skeleton_datagrams_are_dropped_and_counted(motion):
    datagrams = _encode(motion, _params())
    data = [i for i, d in enumerate(datagrams) if d[3] == packet.COMPACT]
    bad = list(datagrams)
    other = packet.skeleton_hash("another skeleton")

    def reseal(d: bytes, body: bytes | None = None, skel: int | None = None) -> bytes:
        p = packet.parse(d)
        return packet.serialize_compact(packet.CompactPacket(
            p.stream_id, p.frame, p.index, p.tail, p.skeleton_hash if skel is None else skel,
            p.body if body is None else body))

    bad[data[10]] = datagrams[data[10]][:-3]  # truncated (CRC no longer matches)
    bad[data[20]] = reseal(datagrams[data[20]], body=packet.parse(datagrams[data[20]]).body[:-1])
    bad[data[30]] = reseal(datagrams[data[30]], body=packet.parse(datagrams[data[30]]).body
                           + b"\0")
    bad[data[40]] = reseal(datagrams[data[40]], skel=other)
    bad.insert(data[50], b"MG\x02\x04garbage")
    dec, got = _decode(bad)
    c = dec.counters
    assert c["malformed_checksum"] >= 1
    assert c["malformed_length"] == 2
    assert c["malformed_skeleton"] == 1
    assert c["malformed"] == 5
    assert sorted(got) == list(range(motion.frames))  # the rest still decodes


def test_soft_bit_probabilities_match_numerical_integration():
    mu, sigma = 1234.3, 7.5
    # The Gaussian integrated numerically over every bin within ±12σ, once.
    codes = np.arange(int(mu - 12 * sigma), int(mu + 12 * sigma) + 2)
    mass = np.array([quad(norm(mu, sigma).pdf, u - 0.5, u + 0.5)[0] for u in codes])
    for gray in (False, True):
        p = bit_probabilities(np.array([mu]), np.array([sigma]), bits=16, gray=gray)[0]
        word = codes ^ (codes >> 1) if gray else codes
        for k in range(16):
            direct = mass[((word >> k) & 1) == 1].sum()
            assert p[k] == pytest.approx(direct, abs=1e-7), (gray, k)
    lr = llr(p)
    assert np.all(np.isfinite(lr)) and abs(lr[-1]) > 20 and abs(lr[0]) < 1e-3


def test_coset_decoding_picks_the_interval_next_to_the_estimate():
    truth = np.array([1000.0, 5000.0, 40000.0])
    drop, width = np.array([3, 3, 3]), np.array([8, 8, 8])
    residue = (truth.astype(np.int64) >> drop) & 255
    value, conf = coset_decode(truth + [30.0, -200.0, 500.0], np.array([20.0, 60.0, 5000.0]),
                               residue, drop, width)
    assert abs(value[0] - truth[0]) < 8 and abs(value[1] - truth[1]) < 8
    assert conf[0] > 0.999 and conf[1] > 0.99 and conf[2] < 0.9  # far off: not trusted


def test_reed_solomon_recovers_any_k_of_n():
    rng = np.random.default_rng(1)
    rs = ReedSolomon(6, 5)
    data = rng.integers(0, 256, (6, 40), dtype=np.uint8)
    packets = np.vstack([data, rs.parity(data)])
    for keep in ([0, 1, 2, 3, 4, 5], [6, 7, 8, 9, 10, 0], [1, 3, 5, 7, 9, 10]):
        got = rs.recover({i: packets[i] for i in keep})
        np.testing.assert_array_equal(got, data)
    assert rs.recover({i: packets[i] for i in range(5)}) is None


def test_v2_and_the_default_v3_beat_the_thesis_at_its_bytes(motion, fixtures):
    """The benchmark's key setting (60 % loss, burst 12, 30 fps) on the whole 240-frame fixture,
    four fixed loss traces: v2 (the previous default) and v3 (the default) at no more bytes than
    ildpc each have a fraction of its error (measured: ildpc 1.27, v2 0.43, v3 0.26 cm)."""
    clip = resample(read_bvh(fixtures / "cmu_60_01_short.bvh"), 30.0)
    methods = {"simple": StreamParams(method="simple"), "ildpc": StreamParams(method="ildpc"),
               "v2": StreamParams(method="v2", budget=26_000.0),
               "v3": StreamParams(method="v3", budget=26_000.0)}
    rmse: dict = {k: [] for k in methods}
    bytes_per_frame: dict = {}
    for seed in range(4):
        trace = loss_trace("thesis", trace_length(clip.frames), 0.6, 12.0, seed)
        for name, params in methods.items():
            stats = run(clip, params, trace, seed=seed).stats
            rmse[name].append(stats["rmse_cm"])
            bytes_per_frame[name] = stats["bytes_per_frame"]
    mean = {k: float(np.mean(v)) for k, v in rmse.items()}
    for method in ("v2", "v3"):
        assert bytes_per_frame[method] <= bytes_per_frame["ildpc"], method
        assert mean[method] < 0.5 * mean["ildpc"], (method, mean)
    assert mean["ildpc"] < mean["simple"]


def test_budget_and_latency_are_checked_and_reported(motion):
    with pytest.raises(StreamParamsError, match="budget"):
        StreamEncoder(motion.skeleton, motion.fps, _params(budget=1000.0), 1)
    low = StreamParams.preset("low-latency")
    assert added_delay_frames(low, batch_frames=4) / 30.0 <= 0.25
    assert added_delay_frames(StreamParams(method="ildpc")) == 60


def test_simulate_command_runs_v2_with_a_budget(fixtures, tmp_path, capsys):
    from gateway.cli import main

    out = tmp_path / "decoded.bvh"
    assert main(["simulate", str(fixtures / "cmu_60_01_short.bvh"), "--method", "v2",
                 "--budget", "15000", "--loss", "0.3", "--seeds", "2", "--json",
                 "--out", str(out)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["method"] == "v2" and doc["params"]["budget"] == 15000
    assert len(doc["seeds"]) == 2 and doc["mean"]["rmse_cm"] > 0
    assert read_bvh(out).skeleton.fingerprint() == read_bvh(
        fixtures / "cmu_60_01_short.bvh").skeleton.fingerprint()
    assert main(["simulate", str(fixtures / "cmu_60_01_short.bvh"), "--budget", "500"]) == 2
    assert "budget=500" in capsys.readouterr().err


def test_automatic_budget_is_stated_in_the_header_and_kept(motion):
    """budget = 0: AUTO_BYTES_PER_CHANNEL per channel per frame, made explicit in the stream
    header (the decoder never recomputes it), and the steady-state traffic stays within it."""
    from gateway.stream.params import AUTO_BYTES_PER_CHANNEL

    params = StreamParams()
    assert params.budget == 0
    enc = StreamEncoder(motion.skeleton, motion.fps, params, 9)
    expected = AUTO_BYTES_PER_CHANNEL * motion.skeleton.num_channels * motion.fps
    assert enc.params.budget == pytest.approx(expected, abs=1)
    steady = [d for f in motion.channels for d in enc.push(f)]
    assert sum(map(len, steady)) / motion.frames <= enc.params.budget / motion.fps
    dec, frames = _decode(steady + enc.flush())
    assert dec.params == enc.params and len(frames) == motion.frames


def test_a_forged_far_frame_index_restarts_the_grid_instead_of_inventing_frames(motion):
    """A CRC-valid keyframe datagram claiming a frame 10^5 ahead: the decoder skips to it
    (counted), decodes no invented frames, and stays fast."""
    sent = _encode(motion, _params())
    dec = StreamDecoder()
    for d in sent[: len(sent) // 2]:
        dec.feed(d)
    before = len(dec.pop_ready())
    real = next(d for d in sent[len(sent) // 2:] if packet.is_data(d))
    p = packet.parse(real)
    forged = packet.serialize_compact(packet.CompactPacket(
        p.stream_id, p.frame + 100_000, p.index, 0, p.skeleton_hash, p.body))
    dec.feed(forged)
    invented = len(dec.pop_ready()) + len(dec.finish())
    assert dec.counters["skipped"] > 99_000
    assert invented < 200 and before > 0
    assert dec.counters.get("malformed_internal", 0) == 0


@pytest.mark.parametrize("method", ["v2", "erasure"])
def test_a_forged_end_far_ahead_ends_the_stream_without_inventing_frames(motion, method):
    """Regression: a CRC-valid END_OF_STREAM claiming 2^32 − 1 frames made the decoder invent
    frames up to there (minutes of CPU, then the kernel's OOM killer)."""
    sent = _encode(motion, _params(method))
    dec = StreamDecoder()
    for d in sent[: len(sent) // 2]:
        dec.feed(d)
    out = dec.pop_ready()
    dec.feed(packet.serialize(packet.EndOfStream(5, 10**6, 2**32 - 1, 2**32 - 1)))
    out += dec.pop_ready() + dec.finish()
    assert dec.counters["skipped"] > 2**31
    assert len(out) < motion.frames
    assert [f for f, _ in out] == list(range(len(out)))
    assert dec.counters.get("malformed_internal", 0) == 0


def test_a_stream_cut_off_without_its_end_packet_keeps_the_frames_only_repairs_hold(motion):
    """Packets sent at frames 110–123 lost and no END_OF_STREAM: the newest frames survive only
    in the later wide repairs; the decoder still ends at the stream's last frame and decodes
    the same frames it decodes when the end packet does arrive."""
    sent = _encode(motion, _params())
    lost = [d for d in sent if packet.is_data(d) and 110 <= packet.parse(d).frame < 124]
    kept = [d for d in sent if not any(d is x for x in lost)]
    _, with_end = _decode(kept)
    _, without = _decode([d for d in kept
                          if not isinstance(packet.parse(d), packet.EndOfStream)])
    assert sorted(with_end) == list(range(motion.frames))
    assert sorted(without) == sorted(with_end)
    for f in with_end:
        np.testing.assert_array_equal(without[f], with_end[f])


def test_a_fitted_hand_skeleton_streams_although_its_offsets_are_rounded_in_the_header(fixtures):
    """Regression: the skeleton hash was taken from the encoder's own skeleton, whose fitted
    offsets the stream header rounds, so a decoder dropped every datagram of a Leap hand."""
    from wire_helpers import assert_lossless

    from gateway.formats import read_motion

    hand = read_motion(fixtures / "leap_three_claps_short.json")
    dec, frames = _decode(_encode(hand, StreamParams(method="v2")))
    assert dec.counters["malformed"] == 0 and len(frames) == hand.frames
    assert_lossless(np.stack([frames[i] for i in range(hand.frames)]), hand.channels,
                    hand.skeleton, "v2")


@pytest.mark.parametrize("method", ["simple", "ildpc", "v2", "erasure"])
def test_an_end_claiming_fewer_frames_than_the_stream_showed_is_dropped_not_obeyed(motion,
                                                                                  method):
    """A CRC-valid END_OF_STREAM whose frame count is below a frame already received (forged,
    or a corrupt count) cannot be the end: it is counted under ``malformed_end_contradicts``
    and the stream decodes on to its real end exactly as without it."""
    compact = method in COMPACT_METHODS
    params = _params(method) if compact else StreamParams(
        method=method, interleave_window=8, syndrome_offset=4, lookahead=4,
        header_interval_s=0.5)
    sent = _encode(motion, params)
    clean, expected = _decode(sent)
    half = len(sent) // 2
    version = packet.COMPACT_VERSION if compact else packet.VERSION
    forged = [packet.serialize(packet.EndOfStream(5, 10**6, 0, frames), version=version)
              for frames in (0, 10, 40)]
    dec, decoded = _decode(sent[:half] + forged + sent[half:])
    assert dec.counters["malformed_end_contradicts"] == 3
    assert dec.counters["end_packets"] == clean.counters["end_packets"] == 1
    assert sum(dec.datagram_outcomes().values()) == dec.counters["datagrams"]
    assert sorted(decoded) == sorted(expected) == list(range(motion.frames))
    for f in expected:
        np.testing.assert_array_equal(decoded[f], expected[f])
    # an end that claims at least what the stream showed still ends it there
    dec, decoded = _decode(sent[:half] + [packet.serialize(
        packet.EndOfStream(5, 10**6, 0, 100), version=version)])
    assert dec.ended and dec.counters.get("malformed_end_contradicts", 0) == 0
    assert sorted(decoded) == list(range(100))
