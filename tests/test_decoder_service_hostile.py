"""The decoder service against what a hostile network sends: forged stream headers that the
codec cannot use, an exception in a datagram's handling, datagrams over the wire's maximum,
decoding grids over the shared budget and decode work spread over steps."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest
from test_decoder_service import datagrams_of, service
from test_stream_bounds import big_skeleton
from wire_helpers import assert_lossless, forged_header

from gateway.config import parse_decoder_config
from gateway.daemon import decoder as service_module
from gateway.daemon.decoder import DecoderService
from gateway.daemon.systemd import Notifier
from gateway.formats import read_bvh
from gateway.stream import packet
from gateway.stream import params as bounds
from gateway.stream.params import StreamParams
from gateway.stream.transport import UdpReceiver


@pytest.fixture
def motion(fixtures):
    return read_bvh(fixtures / "10_01_makehuman19.bvh").slice(0, 60)


def test_three_forged_datagrams_neither_half_join_a_session_nor_stop_the_service(tmp_path,
                                                                                  motion):
    # the finding: a v2 header StreamParams passes and the codec refuses (translation_step 0),
    # then one datagram of it; at the idle timeout finish() raised out of close_session
    params = {**StreamParams().to_dict(), "translation_step": 0.0}
    forged = forged_header(0x77, motion.skeleton, motion.fps, params)
    data = next(d for d in datagrams_of(motion, 0x77) if packet.is_data(d))
    decoder = service(tmp_path, idle_timeout_s=1.0)
    try:
        for d in forged + [data]:
            decoder.feed(d, now=0.0)
        decoder.service_sessions(0.0)
        session = decoder.sessions[0x77]
        assert session.decoder.skeleton is None  # refused whole, never half joined
        assert session.decoder.counters["malformed_header_unusable"] == 1
        decoder.service_sessions(5.0)  # idle: closes, nothing raises
        assert 0x77 not in decoder.sessions and decoder.internal == 0
        # a real stream on the same id later is served as if nothing had happened
        for d in datagrams_of(motion, 0x78):
            decoder.feed(d, now=6.0)
        decoder.service_sessions(6.0)
    finally:
        decoder.receiver.close()
    (path,) = tmp_path.glob("stream-00000078-*.bvh")
    assert_lossless(read_bvh(path).channels, motion.channels, motion.skeleton)


def test_an_exception_handling_one_datagram_drops_it_counted_and_the_step_goes_on(
        tmp_path, motion, monkeypatch):
    decoder = service(tmp_path)
    real = datagrams_of(motion, 0x21)
    poison = b"MG" + bytes(40)
    original = decoder.feed

    def feed(datagram, now, peer=None):
        if datagram == poison:
            raise RuntimeError("a bug a datagram found")
        original(datagram, now, peer)

    monkeypatch.setattr(decoder, "feed", feed)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for d in [poison] + real[:40] + [poison] + real[40:]:
            sender.sendto(d, decoder.receiver.address)
        for _ in range(20):
            decoder.step(0.05)
    finally:
        sender.close()
        decoder.receiver.close()
    assert decoder.internal == 2
    (path,) = tmp_path.glob("stream-00000021-*.bvh")
    assert read_bvh(path).frames == motion.frames


def test_the_receiver_drops_datagrams_over_the_wires_maximum_counted(tmp_path):
    decoder = service(tmp_path)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for size in (bounds.MAX_DATAGRAM_BYTES + 1, 9000, 65_507, bounds.MAX_DATAGRAM_BYTES):
            sender.sendto(b"MG" + bytes(size - 2), decoder.receiver.address)
        got = []
        for _ in range(5):
            got += decoder.receiver.receive(0.2)
    finally:
        sender.close()
        decoder.receiver.close()
    assert [len(d) for d, _ in got] == [bounds.MAX_DATAGRAM_BYTES]
    assert decoder.receiver.oversized == 3
    assert "oversized 3" in decoder.status_line(0.0)
    viewer = UdpReceiver("127.0.0.1:0")  # other receivers keep the UDP maximum
    try:
        assert viewer.max_datagram == 65_535
    finally:
        viewer.close()


def _send_and_read(decoder, datagrams):
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for d in datagrams:
            sender.sendto(d, decoder.receiver.address)
        got = []
        for _ in range(5):
            got += decoder.receiver.receive(0.2)
        return got
    finally:
        sender.close()


def test_the_receiver_screens_what_is_not_a_stream_before_it_is_read_out(tmp_path, motion):
    decoder = service(tmp_path)
    real = datagrams_of(motion, 0x41)[:3]
    try:
        got = _send_and_read(decoder, [b"GET / HTTP/1.1\r\n\r\n", *real, b"MG", bytes(64)])
    finally:
        decoder.receiver.close()
    # only the stream's datagrams come out, in order; the rest counted where peek_stream_id
    # would have put them (unknown), none of them copied out of the receive buffer
    assert [d for d, _ in got] == real
    assert decoder.receiver.screened == decoder.unknown == 3
    assert "dropped 3 unknown" in decoder.status_line(0.0)


def test_with_auth_the_receiver_refuses_unsealed_datagrams_before_the_opener(tmp_path, motion):
    from gateway import auth

    key_file = tmp_path / "link.key"
    auth.write_key_file(key_file, auth.generate_key())
    config = parse_decoder_config({"network": {"listen": "127.0.0.1:0"},
                                   "sessions": {"output_dir": str(tmp_path / "out")},
                                   "auth": {"key_file": str(key_file)}})
    decoder = DecoderService(config, Notifier(""))
    forged = datagrams_of(motion, 0x42)[:20]  # CRC-valid stream datagrams, not sealed
    try:
        got = _send_and_read(decoder, forged + [bytes(100)])
    finally:
        decoder.receiver.close()
    assert got == [] and decoder.receiver.screened == 21
    assert decoder.opener.counters() == {"auth_accepted": 0, "auth_bad_magic": 1,
                                         "auth_unauthenticated": 20}
    assert "refused 21 unauthenticated or forged" in decoder.status_line(0.0)


def test_the_receiver_never_shrinks_a_larger_buffer_systemd_passed(tmp_path):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    receiver = UdpReceiver(sock=sock, receive_buffer_bytes=65536)
    try:
        # (mocap-decoder.socket says ReceiveBuffer=4M; [network] receive_buffer_bytes is 1 MiB)
        assert receiver.receive_buffer_bytes == granted >= 1 << 20
    finally:
        receiver.close()


def test_decoding_grids_of_all_streams_share_one_budget(tmp_path, motion):
    # forged headers each asking for a grid just under the per-stream bound (sized for v2's
    # grid; any method's headers share the budget alike)
    params = {**StreamParams(method="v2").to_dict(), "interleave_window": 100, "lookahead": 0,
              "translation_step": 0.02, "budget": 4e5, "packets_per_frame": 64}
    skeleton = big_skeleton(85)
    decoder = service(tmp_path, max_streams=64)
    try:
        for sid in range(1, 41):
            for d in forged_header(sid, skeleton, 30.0, params):
                decoder.feed(d, now=0.0)
        grids = decoder.budgets[1]
        joined = [s for s in decoder.sessions.values() if s.decoder.skeleton is not None]
        refused = [s for s in decoder.sessions.values()
                   if s.decoder.counters.get("malformed_header_budget")]
        assert joined and refused and len(joined) + len(refused) == 40
        one = joined[0].decoder.held_bytes
        assert 4 << 20 < one <= bounds.MAX_STREAM_GRID_BYTES
        assert grids.used == len(joined) * one <= bounds.MAX_TOTAL_GRID_BYTES
        decoder.service_sessions(100.0)  # all idle: closed, their bytes given back
        for _ in range(10):
            decoder.service_sessions(100.0)
        assert not decoder.sessions and grids.used == 0
    finally:
        decoder.receiver.close()


def test_many_forged_streams_get_decode_work_a_share_per_step(tmp_path, motion, monkeypatch):
    """Datagrams whose frame indices make ~250 frames due at once in each of 8 streams: a step
    decodes at most its share of cells per stream (here 600: 10 frames), the rest waits for
    later steps (and a step stops handing out work after STEP_DECODE_S, not timed here); in
    the end every frame is decoded and written."""
    monkeypatch.setattr(service_module, "STEP_DECODE_S", 1e9)
    monkeypatch.setattr(service_module, "STEP_CELLS", 600)
    decoder = service(tmp_path, idle_timeout_s=1.0)
    per_step = 600 // motion.skeleton.num_channels + 4  # 4: a decode batch
    try:
        fars = {}
        for sid in range(1, 9):
            real = datagrams_of(motion, sid, flush=False)
            p = packet.parse(next(d for d in reversed(real) if packet.is_data(d)))
            fars[sid] = packet.serialize_compact(packet.CompactPacket(
                sid, p.frame + 250, p.index, 0, p.skeleton_hash, p.body))
            for d in real:
                decoder.feed(d, now=0.0)
        for _ in range(20):
            decoder.service_sessions(0.0)
        for d in fars.values():
            decoder.feed(d, now=0.0)
        deltas = []
        steps = 0
        while decoder.sessions and steps < 200:
            before = {sid: s.frames for sid, s in decoder.sessions.items()}
            decoder.service_sessions(0.5 if steps < 20 else 5.0)
            deltas.append(max(s.frames - before[sid] for sid, s in decoder.sessions.items()
                              if sid in before) if decoder.sessions else 0)
            steps += 1
    finally:
        decoder.receiver.close()
    assert deltas[0] <= 2 * per_step and max(deltas[1:]) <= per_step
    assert not decoder.sessions and steps > 20
    files = sorted(tmp_path.glob("stream-*.json"))
    assert len(files) == 8
    for f in files:
        info = json.loads(f.read_text())
        # the real frames, then the ones bridged up to the far frame's, all written
        assert info["frames"] >= motion.frames + 150 and "gap_frames" not in info["counters"]
    for path in tmp_path.glob("stream-*.bvh"):
        decoded = read_bvh(path).channels
        assert_lossless(decoded[:motion.frames - 40], motion.channels[:motion.frames - 40],
                        motion.skeleton)
        assert np.isfinite(decoded).all()
