"""What a hostile network can make one stream decoder hold or do: refused stream headers, the
wire's datagram maximum, byte-bounded buffers, bounded descriptions and grids, frames invented
across gaps and decode work per grant (the bounds in ``gateway.stream.params``)."""

from __future__ import annotations

import tracemalloc
import zlib

import numpy as np
import pytest
from wire_helpers import assert_lossless, forged_header, header_datagrams

from gateway.formats import read_bvh
from gateway.formats.bvh import parse_bvh
from gateway.stream import packet
from gateway.stream import params as bounds
from gateway.stream.decoder import ByteBudget, StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams


@pytest.fixture
def motion(fixtures):
    return read_bvh(fixtures / "10_01_makehuman19.bvh").slice(0, 60)


def stream(motion, stream_id, **params):
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(**params), stream_id)
    return [d for row in motion.channels for d in encoder.push(row)] + encoder.flush()


def data_only(datagrams):
    return [d for d in datagrams if packet.is_data(d)]


def accounted(decoder):
    return sum(decoder.datagram_outcomes().values()) == decoder.counters["datagrams"]


def big_skeleton(joints):
    """A chain of ``joints`` joints of 6 channels each."""
    text = ["HIERARCHY", "ROOT J0"]
    for j in range(joints):
        if j:
            text.append(f"JOINT J{j}")
        text += ["{", "OFFSET 0 1 0",
                 "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    text += ["End Site", "{", "OFFSET 0 1 0", "}"] + ["}"] * joints
    text += ["MOTION", "Frames: 0", "Frame Time: 0.0333333", ""]
    return parse_bvh("\n".join(text)).skeleton


@pytest.mark.parametrize("method", ["v2", "ildpc"])
def test_a_header_the_codec_cannot_use_is_refused_whole_and_the_stream_never_half_joins(
        motion, method):
    # StreamParams passes translation_step = 0 (the encoder resolves it) but a decoder cannot
    # quantise with it; v1's refusal is its grid (a 600-frame window and lookahead)
    params = ({**StreamParams(method="v2").to_dict(), "translation_step": 0.0}
              if method == "v2" else
              {**StreamParams(method="ildpc").to_dict(), "interleave_window": 600,
               "syndrome_offset": 600, "lookahead": 600})
    skeleton = motion.skeleton if method == "v2" else big_skeleton(80)
    real = stream(motion, 5, method=method)
    decoder = StreamDecoder()
    forged = forged_header(5, skeleton, motion.fps, params)
    for d in forged + data_only(real)[:20] + forged:
        decoder.feed(d)
    assert decoder.skeleton is None and decoder.params is None
    refused = "header_unusable" if method == "v2" else "header_budget"
    assert decoder.counters[f"malformed_{refused}"] == 1  # its repeat costs nothing more
    assert decoder.counters.get("malformed_internal", 0) == 0 and accounted(decoder)
    assert decoder.finish() == []  # never raises
    # the same stream's real header then joins it, with what was held before
    for d in real:
        decoder.feed(d)
    frames = decoder.finish()
    assert decoder.counters.get("malformed_internal", 0) == 0 and accounted(decoder)
    assert [i for i, _ in frames] == list(range(motion.frames))
    assert_lossless(np.stack([c for _, c in frames]), motion.channels, motion.skeleton, method)


def test_a_datagram_larger_than_the_wires_maximum_is_dropped_before_parsing(motion):
    decoder = StreamDecoder()
    real = stream(motion, 6)
    big = packet.reseal(real[5] + bytes(bounds.MAX_DATAGRAM_BYTES + 1 - len(real[5])))
    assert len(big) == bounds.MAX_DATAGRAM_BYTES + 1
    for d in [big, bytes(65_507)] + real:
        decoder.feed(d)
    assert decoder.counters["malformed_oversized"] == 2 and accounted(decoder)
    assert len(decoder.finish()) == motion.frames
    with pytest.raises(packet.PacketError, match="larger than the wire"):
        packet.parse(big)
    with pytest.raises(Exception, match="max_payload"):
        StreamParams(max_payload=bounds.MAX_DATAGRAM_BYTES + 1)


def test_datagrams_held_before_the_header_are_bounded_in_bytes_per_stream_and_in_total():
    # 1472-byte datagrams of an unjoined stream: once 4096 of them (6 MB) per stream were kept
    filler = packet.reseal(packet.HEADER.pack(packet.MAGIC, 1, packet.DATA, 7, 0, 0, 1, 0)
                           + bytes(bounds.MAX_DATAGRAM_BYTES - packet.HEADER_SIZE))
    shared = ByteBudget(bounds.MAX_TOTAL_BUFFER_BYTES)
    decoders = [StreamDecoder(buffers=shared) for _ in range(80)]
    for decoder in decoders:
        for _ in range(400):
            decoder.feed(filler)
        assert decoder.held_bytes <= bounds.MAX_PENDING_BYTES and accounted(decoder)
    assert shared.used <= bounds.MAX_TOTAL_BUFFER_BYTES
    assert sum(d.held_bytes for d in decoders) == shared.used
    assert sum(d.counters["pending_overflow"] for d in decoders) > 80 * 200
    for decoder in decoders:
        decoder.release()
    assert shared.used == 0


def test_description_parts_are_bounded_in_bytes():
    decoder = StreamDecoder()
    # parts of 40 different never-completing descriptions, 1400 bytes each
    for crc in range(40):
        for part in range(20):
            decoder.feed(packet.serialize(packet.HeaderPart(3, 0, 0, part, 40, crc,
                                                            bytes(1400)), version=2))
    assert decoder.held_bytes <= bounds.MAX_PARTS_BYTES and accounted(decoder)
    assert decoder.counters["malformed_header_evicted"] > 0


def test_a_header_blob_is_inflated_only_up_to_its_bound():
    bomb = zlib.compress(b'{"fps": 30, "pad": "' + b"0" * (64 << 20) + b'"}', 9)
    assert len(bomb) < bounds.MAX_DESCRIPTION_BYTES
    decoder = StreamDecoder()
    tracemalloc.start()
    try:
        for d in header_datagrams(4, bomb, max_payload=bounds.MAX_DATAGRAM_BYTES):
            decoder.feed(d)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert decoder.counters["malformed_header_bounds"] == 1 and decoder.skeleton is None
    assert peak < 4 * bounds.MAX_INFLATED_BYTES  # not the 64 MiB it inflates to


@pytest.mark.parametrize("what", ["joints", "channels", "fps", "grid"])
def test_a_stream_description_is_bounded_before_anything_is_allocated_from_it(motion, what):
    params = StreamParams().to_dict()
    skeleton, fps, reason = motion.skeleton, motion.fps, "header_bounds"
    if what == "joints":
        skeleton = big_skeleton(bounds.MAX_JOINTS + 1)
    elif what == "channels":
        skeleton = big_skeleton(bounds.MAX_CHANNELS // 6 + 1)
    elif what == "fps":
        fps = bounds.MAX_FPS * 1000
        reason = "header_content"
    else:  # 510 channels, a 250-frame window and 600 frames of lookahead: 27 MB of grid
        skeleton = big_skeleton(85)
        params.update(interleave_window=250, lookahead=600, translation_step=0.02,
                      budget=4e5, packets_per_frame=64)
        reason = "header_budget"
    decoder = StreamDecoder()
    tracemalloc.start()
    try:
        for d in forged_header(8, skeleton, fps, params):
            decoder.feed(d)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert decoder.counters[f"malformed_{reason}"] == 1 and decoder.skeleton is None
    assert peak < bounds.MAX_STREAM_GRID_BYTES


def test_a_v1_end_far_ahead_invents_no_more_than_the_bound(motion):
    real = stream(motion, 9, method="ildpc")
    decoder = StreamDecoder()
    for d in real[:-1]:  # all but its END
        decoder.feed(d)
    end = packet.serialize(packet.EndOfStream(9, 0, 10**5, 100_000))
    decoder.feed(end)
    frames = decoder.finish()
    assert len(frames) <= motion.frames + bounds.bound_frames(bounds.MAX_INVENTED_S, motion.fps)
    assert decoder.counters["skipped"] > 99_000


def test_the_gap_a_v2_stream_bridges_does_not_grow_with_a_forged_fps(motion):
    # a real encoder at a forged 1000 fps: 10 s of it would be 10 000 invented frames
    encoder = StreamEncoder(motion.skeleton, 1000.0, StreamParams(method="v2", budget=1e6), 10)
    datagrams = [d for row in motion.channels for d in encoder.push(row)]
    p = packet.parse(data_only(datagrams)[-1])
    far = packet.serialize_compact(packet.CompactPacket(
        p.stream_id, p.frame + 9000, p.index, 0, p.skeleton_hash, p.body))
    decoder = StreamDecoder()
    for d in datagrams + [far]:
        decoder.feed(d)
    frames = decoder.finish()
    assert len(frames) < motion.frames + 10 * bounds.BOUND_FPS + 1000
    assert decoder.counters["skipped"] > 5000


def test_decode_work_per_grant_is_bounded_and_the_rest_waits_for_the_next(motion):
    real = stream(motion, 11)
    step = 600  # cells: 10 frames of this 60-channel skeleton
    decoder = StreamDecoder(step_cells=step)
    for d in real:
        decoder.feed(d)
    first = decoder.pop_ready()
    assert 0 < len(first) <= 10 + 4 and not decoder.caught_up  # 4: one decode batch more
    grants = 0
    frames = list(first)
    while not decoder.done:
        decoder.grant()
        grants += 1
        got = decoder.pop_ready()
        assert len(got) <= 10 + 4
        frames += got
        assert grants < 100
    assert [i for i, _ in frames] == list(range(motion.frames))
    assert_lossless(np.stack([c for _, c in frames]), motion.channels, motion.skeleton)
