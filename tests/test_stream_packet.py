"""The wire format: every packet type round-trips; corrupt datagrams are refused with a reason."""

from __future__ import annotations

import numpy as np
import pytest

from gateway.formats import read_bvh
from gateway.stream import StreamParams, packet


def _fragments(n: int, syndrome_bytes: int) -> np.ndarray:
    rng = np.random.default_rng(3)
    frags = np.zeros(n, dtype=packet.fragment_dtype(syndrome_bytes))
    frags["joint_id"] = rng.integers(0, 31, n)
    frags["key_time"] = rng.integers(0, 2**32 - 1, n)
    frags["key_type"] = packet.ROTATION | packet.HAS_SYNDROME
    frags["values"] = rng.normal(0, 90, (n, 3))
    if syndrome_bytes:
        frags["syndrome"] = rng.integers(0, 256, (n, syndrome_bytes))
    return frags


@pytest.mark.parametrize("syndrome_bytes", [0, 12, 6])
def test_data_packet_round_trips(syndrome_bytes):
    p = packet.DataPacket(0xDEADBEEF, 4_000_000_000, 123456, _fragments(15, syndrome_bytes),
                          syndrome_bytes)
    wire = packet.serialize(p)
    assert packet.parse(wire) == p
    assert packet.parse(wire, syndrome_bytes) == p
    assert packet.peek_stream_id(wire) == 0xDEADBEEF


def test_fragments_fill_but_never_exceed_512_bytes():
    for syndrome_bytes in (0, 12):
        n = packet.fragments_per_packet(512, syndrome_bytes)
        wire = packet.serialize(packet.DataPacket(1, 2, 3, _fragments(n, syndrome_bytes),
                                                  syndrome_bytes))
        assert 512 - (packet.FRAGMENT_BASE_SIZE + syndrome_bytes) < len(wire) <= 512


def test_header_and_end_packets_round_trip(fixtures):
    motion = read_bvh(fixtures / "cmu_60_01_short.bvh")
    params = StreamParams(method="ildpc", interleave_window=20, syndrome_offset=7)
    blob = packet.describe_stream(motion.skeleton, 60.0, params)
    parts = packet.header_parts(blob, 512)
    assert len(parts) > 1  # the skeleton does not fit one datagram
    wires = [packet.serialize(packet.HeaderPart(5, i, 9, *part)) for i, part in enumerate(parts)]
    assert all(len(w) <= 512 for w in wires)
    parsed = [packet.parse(w) for w in wires]
    assert parsed == [packet.HeaderPart(5, i, 9, *part) for i, part in enumerate(parts)]
    skeleton, fps, got = packet.read_stream_description(b"".join(p.chunk for p in parsed))
    assert (fps, got) == (60.0, params)
    assert skeleton.fingerprint() == motion.skeleton.fingerprint()
    end = packet.EndOfStream(5, 77, 1000, 999)
    assert packet.parse(packet.serialize(end)) == end


@pytest.mark.parametrize("mutate, reason", [
    (lambda w: w[:10], "short"),
    (lambda w: b"XX" + w[2:], "magic"),
    (lambda w: w[:2] + b"\x09" + w[3:], "version"),
    (lambda w: w[:-1] + bytes([w[-1] ^ 1]), "checksum"),
])
def test_corrupt_datagrams_raise_packet_error_with_reason(mutate, reason):
    wire = packet.serialize(packet.DataPacket(1, 2, 3, _fragments(4, 12), 12))
    with pytest.raises(packet.PacketError) as info:
        packet.parse(mutate(wire))
    assert info.value.reason == reason


def test_peek_ignores_foreign_datagrams():
    assert packet.peek_stream_id(b"hello world, this is not ours") is None
    assert packet.peek_stream_id(b"MG") is None
