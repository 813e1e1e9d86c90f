"""The decoder service in-process: a bounded stream table, idle timeout, hostile datagrams."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from wire_helpers import assert_lossless

from gateway.config import load_decoder_config, parse_decoder_config
from gateway.daemon.decoder import DecoderService
from gateway.daemon.systemd import Notifier
from gateway.formats import read_bvh
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams
from gateway.stream.transport import UdpReceiver


@pytest.fixture
def motion(fixtures):
    return read_bvh(fixtures / "10_01_makehuman19.bvh").slice(0, 60)


def datagrams_of(motion, stream_id, flush=True, **params):
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(**params), stream_id)
    out = [d for row in motion.channels for d in encoder.push(row)]
    return out + (encoder.flush() if flush else [])


def service(tmp_path, **sessions):
    config = parse_decoder_config({"network": {"listen": "127.0.0.1:0"},
                                   "sessions": {"output_dir": str(tmp_path), **sessions}})
    return DecoderService(config, Notifier(""))


def test_streams_are_kept_apart_and_the_table_is_bounded(tmp_path, motion):
    decoder = service(tmp_path, max_streams=2)
    streams = {sid: datagrams_of(motion, sid) for sid in (1, 2, 3)}
    try:
        for k in range(max(map(len, streams.values()))):
            for sid in (1, 2, 3):
                if k < len(streams[sid]):
                    decoder.feed(streams[sid][k], now=0.0)
            decoder.service_sessions(0.0)
        assert decoder.rejected == len(streams[3])
    finally:
        decoder.receiver.close()
    names = sorted(p.name for p in tmp_path.glob("stream-*.bvh"))
    assert [n.split("-")[1] for n in names] == ["00000001", "00000002"]
    for path in tmp_path.glob("stream-*.bvh"):
        assert_lossless(read_bvh(path).channels, motion.channels, motion.skeleton)
    assert "over the limit" in decoder.status_line(0.0)


def test_a_v2_stream_of_an_older_gateway_decodes_beside_a_default_one(tmp_path, motion):
    """Wire compatibility: v3 became the default, and a decoder at its defaults still decodes
    the v2 streams of gateways not yet updated (the stream header names the method), each
    datagram interleaved with a default stream's: v2 to half a 16-bit step, v3 to its fine
    cell."""
    assert StreamParams().method == "v3"
    decoder = service(tmp_path)
    streams = {0x0B2: datagrams_of(motion, 0x0B2, method="v2"),
               0x0B3: datagrams_of(motion, 0x0B3)}
    try:
        for k in range(max(map(len, streams.values()))):
            for sent in streams.values():
                if k < len(sent):
                    decoder.feed(sent[k], now=0.0)
            decoder.service_sessions(0.0)
    finally:
        decoder.receiver.close()
    for sid, method in ((0x0B2, "v2"), (0x0B3, "v3")):
        (path,) = tmp_path.glob(f"stream-{sid:08x}-*.bvh")
        info = json.loads(path.with_suffix(".json").read_text())
        assert info["closed"] == "end of stream" and info["frames"] == motion.frames
        assert info["counters"]["malformed"] == 0
        assert_lossless(read_bvh(path).channels, motion.channels, motion.skeleton, method)


def test_a_silent_stream_is_closed_after_the_idle_timeout(tmp_path, motion):
    decoder = service(tmp_path, idle_timeout_s=5.0)
    try:
        for d in datagrams_of(motion, 7, flush=False):  # no end-of-stream: the gateway died
            decoder.feed(d, now=1.0)
        decoder.service_sessions(1.0)
        assert 7 in decoder.sessions and not list(tmp_path.glob("*.bvh"))
        decoder.service_sessions(4.0)
        assert 7 in decoder.sessions
        decoder.service_sessions(6.5)
        assert 7 not in decoder.sessions
    finally:
        decoder.receiver.close()
    (summary,) = tmp_path.glob("stream-00000007-*.json")
    info = json.loads(summary.read_text())
    assert info["closed"] == "idle 5 s"
    # frames still in the dead encoder's interleave window left it only in part (v2 and v3
    # send a share of every frame at once): at most the clip, at least all but one window
    assert motion.frames - StreamParams().span <= info["frames"] <= motion.frames


def test_hostile_datagrams_are_counted_and_never_raise(tmp_path, motion):
    decoder = service(tmp_path)
    good = datagrams_of(motion, 9)
    rng = np.random.default_rng(0)
    hostile = [b"", b"\x00", rng.bytes(600), good[3][:10], good[3][:-3],
               good[3][:8] + rng.bytes(200), bytes(65507)]
    try:
        for d in hostile:
            decoder.feed(d, now=0.0)
        for d in good:
            decoder.feed(d, now=0.0)
            decoder.feed(d[:len(d) // 2], now=0.0)
        decoder.service_sessions(0.0)
    finally:
        decoder.receiver.close()
    (summary,) = tmp_path.glob("stream-00000009-*.json")
    counters = json.loads(summary.read_text())["counters"]
    assert counters["frames"] == motion.frames
    assert counters["malformed"] >= len(good)
    assert decoder.unknown >= 3


def test_a_forged_far_frame_index_cannot_make_the_session_write_minutes(tmp_path, motion):
    """A checksum-valid keyframe datagram 10^5 frames ahead: the decoder restarts its grid
    there and the session holds the last pose for at most MAX_HOLD_S, counting the rest."""
    from gateway.daemon.decoder import MAX_HOLD_S
    from gateway.stream import packet

    decoder = service(tmp_path)
    good = datagrams_of(motion, 11, flush=False)
    p = packet.parse(next(d for d in reversed(good) if packet.is_data(d)))
    forged = packet.serialize_compact(packet.CompactPacket(
        p.stream_id, p.frame + 100_000, p.index, 0, p.skeleton_hash, p.body))
    try:
        for d in good + [forged]:
            decoder.feed(d, now=0.0)
        decoder.service_sessions(0.0)
        decoder.service_sessions(100.0)  # idle: the session closes
    finally:
        decoder.receiver.close()
    (summary,) = tmp_path.glob("stream-0000000b-*.json")
    counters = json.loads(summary.read_text())["counters"]
    assert counters["gap_frames"] <= MAX_HOLD_S * motion.fps
    assert counters["gap_frames_not_held"] > 99_000
    (path,) = tmp_path.glob("stream-0000000b-*.bvh")
    assert read_bvh(path).frames < motion.frames + MAX_HOLD_S * motion.fps + 200


def _status_counters(line: str, stream_id: int) -> dict[str, int]:
    """The counters STATUS= shows for one stream (``<id>: frames N received R lost L …``)."""
    shown = re.search(f"{stream_id:08x}: ([^,;]*)", line).group(1).split()
    return {k: int(v) for k, v in zip(shown[::2], shown[1::2], strict=True)}


@pytest.mark.parametrize("method", ["v2", "v3"])
def test_status_and_the_session_summary_count_the_keyframes_the_wire_carried(tmp_path, fixtures,
                                                                            method):
    """60 % loss in bursts of 12: mid-stream, STATUS= shows the session's counters, and at the
    end its JSON summary says received = the keyframes a delivered datagram carried a whole
    code (v2) or a coarse copy (v3) of, read off the wire, lost = the others (v3 used to say
    received 0, lost every keyframe), repaired and interpolated as simulate counts them."""
    from keyframe_reference import coarse_and_fine, delivered

    from gateway.daemon.decoder import STATUS_COUNTERS
    from gateway.stream.channel import loss_trace
    from gateway.stream.rate import SYSTEMATIC
    from gateway.stream.simulate import run, trace_length

    clip = read_bvh(fixtures / "cmu_60_01_short.bvh").slice(0, 120)
    params = StreamParams(method=method, interleave_window=8, lookahead=4, budget=60_000.0,
                          header_interval_s=0.5)
    trace = loss_trace("thesis", trace_length(clip.frames), 0.6, 12.0, 3)
    kept, grids = delivered(clip, params, trace, seed=3, stream_id=0x21)
    arrived = (grids[SYSTEMATIC] if method == "v2"
               else coarse_and_fine(grids, clip.channels.shape)[0])
    simulated = run(clip, params, trace, seed=3).counters
    decoder = service(tmp_path)
    try:
        *stream, end = kept
        for d in stream:
            decoder.feed(d, now=0.0)
        decoder.service_sessions(0.0)
        (session,) = decoder.sessions.values()
        shown = _status_counters(decoder.status_line(0.0), 0x21)
        counters = session.counters()
        assert shown == {"frames": session.frames, **{k: counters[k] for k in STATUS_COUNTERS}}
        decided = session.decoder.counters["frames"]
        assert 0 < decided < clip.frames
        assert shown["lost"] == shown["repaired"] + shown["interpolated"] > 0
        if method == "v3":  # counted as decoded (v2: a whole code as it is stored)
            assert shown["received"] == np.count_nonzero(arrived[:decided])
            assert shown["lost"] == np.count_nonzero(~arrived[:decided])
        decoder.feed(end, now=0.0)
        decoder.service_sessions(0.0)
        assert not decoder.sessions
    finally:
        decoder.receiver.close()
    (summary,) = tmp_path.glob("stream-00000021-*.json")
    info = json.loads(summary.read_text())
    assert info["closed"] == "end of stream" and info["frames"] == clip.frames
    counters = info["counters"]
    assert counters["received"] == np.count_nonzero(arrived) == simulated["received"]
    assert counters["lost"] == np.count_nonzero(~arrived) == simulated["lost"]
    assert counters["repaired"] == simulated["recovered_ldpc"]
    assert counters["interpolated"] == simulated["interpolated"]
    assert counters["lost"] == counters["repaired"] + counters["interpolated"]


def test_reload_switches_forwarding_on_and_refuses_a_broken_file(tmp_path, motion):
    config_file = tmp_path / "decoder.toml"
    viewer = UdpReceiver("127.0.0.1:0")
    base = f'[network]\nlisten = "127.0.0.1:0"\n[sessions]\noutput_dir = "{tmp_path}"\n'
    config_file.write_text(base)
    decoder = DecoderService(load_decoder_config(config_file), Notifier(""),
                             reload=lambda: load_decoder_config(config_file))
    try:
        config_file.write_text(base + "[forward]\nenabled = true\n"
                               "destination = 'no-such-host.invalid:9'\n")
        decoder.reload_requested = True
        decoder.step(0.0)
        assert decoder.forwarder is None and not decoder.config.forward.enabled
        config_file.write_text(base + f"[forward]\nenabled = true\n"
                               f"destination = '127.0.0.1:{viewer.address[1]}'\n")
        decoder.reload_requested = True
        decoder.step(0.0)
        assert decoder.forwarder is not None
        for d in datagrams_of(motion, 4):
            decoder.feed(d, now=0.0)
        decoder.service_sessions(0.0)
        messages = [json.loads(d) for d, _ in viewer.receive(1.0, limit=10_000)]
    finally:
        decoder.receiver.close()
        viewer.close()
    frames = [m for m in messages if m["type"] == "frame"]
    assert [m["frame"] for m in frames] == list(range(motion.frames))
    assert messages[0]["type"] == "skeleton" and messages[0]["stream"] == "00000004"
