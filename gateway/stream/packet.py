"""The whole wire format in one place: fragments, data packets, stream headers, end of stream.

Every datagram starts with the same 22-byte header (big-endian)::

    magic u16 'MG' | version u8 | type u8 | stream_id u32 | sequence u32 | clock u32 |
    count u16 | crc32c u32

``clock`` is the encoder's frame index when the datagram was sent; it tells the decoder which
interleave windows have closed without relying on wall-clock arrival times.  ``count`` is the
number of fragments (DATA), or the part index (STREAM_HEADER).  The CRC-32C covers the whole
datagram with the CRC field zeroed.

Wire version 2 (the compact methods, see ``compact.py``) keeps the first 8 bytes (magic,
version 2, type, stream id) so one socket can route both, uses the same STREAM_HEADER and
END_OF_STREAM layouts (with version 2), and has its own 20-byte COMPACT data header::

    magic u16 | version u8 = 2 | type u8 = COMPACT | stream_id u32 | frame u32 | index u8 |
    tail u8 | skeleton_hash u16 | crc32c u32

``frame`` is the frame index (the send clock) and ``index`` the packet's place among that
frame's packets; together with the stream parameters they fix which keyframe bits the body
carries, so the body is only those bits (no ids, no timestamps).  ``tail`` > 0 marks the
packets sent after the last frame: frames ≥ ``frame − tail + 1`` are absent.  The skeleton
hash is the low 16 bits of the CRC-32C of the skeleton fingerprint.

A fragment (the thesis's keyframe of one joint at one time) is::

    joint_id u16 | key_time u32 | key_type u8 | val_x, val_y, val_z f32 | [syndrome bytes]

``key_type`` is ROTATION or TRANSLATION; bit 7 (``HAS_SYNDROME``) says the syndrome bytes carry
the syndrome of the same joint and type at ``key_time + syndrome_offset``.  Fragments of one
packet all have the same width (the stream header fixes the syndrome length).
"""

from __future__ import annotations

import json
import re
import struct
import zlib
from dataclasses import dataclass, field

import crc32c
import numpy as np

from gateway.stream.params import (
    MAX_CHANNELS,
    MAX_DATAGRAM_BYTES,
    MAX_DESCRIPTION_BYTES,
    MAX_FPS,
    MAX_INFLATED_BYTES,
    MAX_JOINTS,
)

MAGIC = 0x4D47  # "MG"
VERSION = 1
COMPACT_VERSION = 2
VERSIONS = (VERSION, COMPACT_VERSION)

DATA = 1
STREAM_HEADER = 2
END_OF_STREAM = 3
COMPACT = 4
PACKET_TYPES = (DATA, STREAM_HEADER, END_OF_STREAM, COMPACT)
#: Types a lossy channel may drop (keyframe data); headers and end markers are control.
DATA_TYPES = (DATA, COMPACT)

ROTATION = 0
TRANSLATION = 1
KEY_TYPE_MASK = 0x03
HAS_SYNDROME = 0x80

HEADER = struct.Struct(">HBBIIIHI")
HEADER_SIZE = HEADER.size  # 22
_CRC_OFFSET = HEADER_SIZE - 4
FRAGMENT_BASE_SIZE = 2 + 4 + 1 + 12
# STREAM_HEADER body: part count u16, blob crc32c u32, then a chunk of the compressed blob.
_HEADER_PART = struct.Struct(">HI")
HEADER_PART_SIZE = _HEADER_PART.size
# END_OF_STREAM body: number of frames the stream had.
_END = struct.Struct(">I")
COMPACT_HEADER = struct.Struct(">HBBIIBBHI")
COMPACT_HEADER_SIZE = COMPACT_HEADER.size  # 20
_COMPACT_CRC = COMPACT_HEADER_SIZE - 4


class PacketError(ValueError):
    """A datagram that is not a valid packet; ``reason`` is one short word for counters."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


def fragment_dtype(syndrome_bytes: int) -> np.dtype:
    """Numpy record type of one fragment on the wire (big-endian, packed)."""
    fields = [("joint_id", ">u2"), ("key_time", ">u4"), ("key_type", "u1"), ("values", ">f4", (3,))]
    if syndrome_bytes:
        fields.append(("syndrome", "u1", (syndrome_bytes,)))
    return np.dtype(fields)


def fragments_per_packet(max_payload: int, syndrome_bytes: int) -> int:
    size = FRAGMENT_BASE_SIZE + syndrome_bytes
    return (max_payload - HEADER_SIZE) // size


@dataclass(eq=False)
class DataPacket:
    """Fragments sent together; ``fragments`` is a record array of :func:`fragment_dtype`."""

    stream_id: int
    sequence: int
    clock: int
    fragments: np.ndarray
    syndrome_bytes: int = 0

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, DataPacket)
            and (self.stream_id, self.sequence, self.clock, self.syndrome_bytes)
            == (other.stream_id, other.sequence, other.clock, other.syndrome_bytes)
            and self.fragments.tobytes() == other.fragments.tobytes()
        )


@dataclass
class HeaderPart:
    """One part of the compressed stream description (skeleton, fps, parameters)."""

    stream_id: int
    sequence: int
    clock: int
    part: int
    parts: int
    blob_crc: int
    chunk: bytes = field(repr=False)


@dataclass
class EndOfStream:
    stream_id: int
    sequence: int
    clock: int
    frames: int


@dataclass(eq=False)
class CompactPacket:
    """Wire v2 keyframe bits of packet ``index`` at frame ``frame``; ``body`` as sent."""

    stream_id: int
    frame: int
    index: int
    tail: int
    skeleton_hash: int
    body: bytes = field(repr=False)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CompactPacket) and (
            self.stream_id, self.frame, self.index, self.tail, self.skeleton_hash, self.body) == (
            other.stream_id, other.frame, other.index, other.tail, other.skeleton_hash,
            other.body)


Packet = DataPacket | HeaderPart | EndOfStream | CompactPacket


def skeleton_hash(fingerprint: str) -> int:
    return crc32c.crc32c(fingerprint.encode()) & 0xFFFF


def _seal(kind: int, stream_id: int, sequence: int, clock: int, count: int, body: bytes,
          version: int = VERSION) -> bytes:
    head = bytearray(HEADER.pack(MAGIC, version, kind, stream_id, sequence, clock, count, 0))
    datagram = head + body
    crc = crc32c.crc32c(bytes(datagram))
    datagram[_CRC_OFFSET:HEADER_SIZE] = crc.to_bytes(4, "big")
    return bytes(datagram)


def serialize_compact(p: CompactPacket) -> bytes:
    head = bytearray(COMPACT_HEADER.pack(MAGIC, COMPACT_VERSION, COMPACT, p.stream_id, p.frame,
                                         p.index, p.tail, p.skeleton_hash, 0))
    datagram = head + p.body
    datagram[_COMPACT_CRC:COMPACT_HEADER_SIZE] = crc32c.crc32c(bytes(datagram)).to_bytes(4, "big")
    return bytes(datagram)


def reseal(datagram: bytes | bytearray) -> bytes:
    """The datagram with its CRC-32C recomputed over what it now holds (the CRC closes the
    20-byte header of a v2 keyframe datagram, the 22-byte header of every other one): the
    fuzzing tools and tests use it to make checksum-valid garbage that reaches the checks
    behind the checksum.  Datagrams shorter than their header are returned unchanged."""
    d = bytearray(datagram)
    compact = len(d) > 3 and d[2] == COMPACT_VERSION and d[3] == COMPACT
    end = COMPACT_HEADER_SIZE if compact else HEADER_SIZE
    if len(d) < end:
        return bytes(d)
    d[end - 4:end] = b"\0\0\0\0"
    d[end - 4:end] = crc32c.crc32c(bytes(d)).to_bytes(4, "big")
    return bytes(d)


def serialize(packet: Packet, version: int = VERSION) -> bytes:
    """One packet as a datagram; ``version`` 2 for the header and end of a compact stream."""
    if isinstance(packet, CompactPacket):
        return serialize_compact(packet)
    if isinstance(packet, DataPacket):
        frags = np.ascontiguousarray(packet.fragments, dtype=fragment_dtype(packet.syndrome_bytes))
        return _seal(DATA, packet.stream_id, packet.sequence, packet.clock, len(frags),
                     frags.tobytes())
    if isinstance(packet, HeaderPart):
        body = _HEADER_PART.pack(packet.parts, packet.blob_crc) + packet.chunk
        return _seal(STREAM_HEADER, packet.stream_id, packet.sequence, packet.clock, packet.part,
                     body, version)
    if isinstance(packet, EndOfStream):
        return _seal(END_OF_STREAM, packet.stream_id, packet.sequence, packet.clock, 0,
                     _END.pack(packet.frames), version)
    raise TypeError(f"not a packet: {packet!r}")


def serialize_fragments(stream_id: int, sequence: int, clock: int, fragments: np.ndarray) -> bytes:
    """DATA datagram straight from a record array (the encoder's hot path)."""
    return _seal(DATA, stream_id, sequence, clock, len(fragments), fragments.tobytes())


def peek_stream_id(datagram: bytes) -> int | None:
    """The stream id of something that looks like our packet, without checking the CRC."""
    if len(datagram) < HEADER_SIZE or int.from_bytes(datagram[:2], "big") != MAGIC:
        return None
    return int.from_bytes(datagram[4:8], "big")


def has_stream_prefix(view, size: int) -> bool:
    """Whether the first ``size`` bytes of ``view`` (a receive buffer) could be our packet:
    what :func:`peek_stream_id` checks, on the buffer in place, allocating nothing."""
    return size >= HEADER_SIZE and view[0] == MAGIC >> 8 and view[1] == MAGIC & 0xFF


def peek_send_position(datagram: bytes) -> tuple[int, int] | None:
    """Where a datagram stands in its stream's send order, without checking the CRC: wire v1's
    ``(sequence, 0)`` (every packet type), wire v2 keyframe data's ``(frame slot, packet
    index)``; None for anything else.  For loss measurement (a forged one only skews that)."""
    if len(datagram) < COMPACT_HEADER_SIZE or int.from_bytes(datagram[:2], "big") != MAGIC:
        return None
    if datagram[2] == VERSION:
        return int.from_bytes(datagram[8:12], "big"), 0
    if datagram[2] == COMPACT_VERSION and datagram[3] == COMPACT:
        return int.from_bytes(datagram[8:12], "big"), datagram[12]
    return None


def is_data(datagram: bytes) -> bool:
    """Keyframe data (either version), as opposed to a stream header or end marker."""
    return len(datagram) > 3 and datagram[3] in DATA_TYPES


def _parse_compact(data: bytes) -> CompactPacket:
    if len(data) < COMPACT_HEADER_SIZE:
        raise PacketError("short", f"compact datagram of {len(data)} bytes")
    _, _, _, stream_id, frame, index, tail, skel, crc = COMPACT_HEADER.unpack_from(data)
    zeroed = data[:_COMPACT_CRC] + b"\0\0\0\0" + data[COMPACT_HEADER_SIZE:]
    if crc32c.crc32c(zeroed) != crc:
        raise PacketError("checksum", "CRC-32C mismatch")
    return CompactPacket(stream_id, frame, index, tail, skel, data[COMPACT_HEADER_SIZE:])


def parse(datagram: bytes, syndrome_bytes: int | None = None) -> Packet:
    """Parse one datagram; raises :class:`PacketError` with a reason word when it is invalid.

    DATA fragments are decoded with ``syndrome_bytes`` when given (the stream header says it);
    otherwise the width is inferred from the body length and fragment count.
    """
    if len(datagram) > MAX_DATAGRAM_BYTES:
        raise PacketError("oversized", f"datagram of {len(datagram)} bytes is larger than the "
                          f"wire's {MAX_DATAGRAM_BYTES}")
    data = bytes(datagram)
    if len(data) >= 4 and data[3] == COMPACT and int.from_bytes(data[:2], "big") == MAGIC:
        if data[2] != COMPACT_VERSION:
            raise PacketError("version", f"compact data in version {data[2]}")
        return _parse_compact(data)
    if len(data) < HEADER_SIZE:
        raise PacketError("short", f"datagram of {len(data)} bytes is shorter than the header")
    magic, version, kind, stream_id, sequence, clock, count, crc = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise PacketError("magic", f"bad magic 0x{magic:04x}")
    if version not in VERSIONS:
        raise PacketError("version", f"unsupported version {version}")
    zeroed = data[:_CRC_OFFSET] + b"\0\0\0\0" + data[HEADER_SIZE:]
    if crc32c.crc32c(zeroed) != crc:
        raise PacketError("checksum", "CRC-32C mismatch")
    body = data[HEADER_SIZE:]
    if kind == DATA and version != VERSION:
        raise PacketError("version", f"version-1 data in version {version}")
    if kind == DATA:
        if count == 0:
            raise PacketError("empty", "data packet without fragments")
        if len(body) % count:
            raise PacketError("length", f"{len(body)} body bytes do not split into {count}")
        width = len(body) // count
        if syndrome_bytes is None:
            syndrome_bytes = width - FRAGMENT_BASE_SIZE
        if syndrome_bytes < 0 or width != FRAGMENT_BASE_SIZE + syndrome_bytes:
            raise PacketError("length", f"fragments of {width} bytes, expected "
                              f"{FRAGMENT_BASE_SIZE + max(syndrome_bytes, 0)}")
        frags = np.frombuffer(body, dtype=fragment_dtype(syndrome_bytes))
        return DataPacket(stream_id, sequence, clock, frags, syndrome_bytes)
    if kind == STREAM_HEADER:
        if len(body) < _HEADER_PART.size:
            raise PacketError("length", "stream header part too short")
        parts, blob_crc = _HEADER_PART.unpack_from(body)
        if not 0 <= count < parts:
            raise PacketError("header_part", f"part {count} of {parts}")
        return HeaderPart(stream_id, sequence, clock, count, parts, blob_crc,
                          body[_HEADER_PART.size:])
    if kind == END_OF_STREAM:
        if len(body) != _END.size:
            raise PacketError("length", "end-of-stream body must be 4 bytes")
        return EndOfStream(stream_id, sequence, clock, _END.unpack(body)[0])
    raise PacketError("type", f"unknown packet type {kind}")


# -- the stream description a STREAM_HEADER carries ---------------------------------------------

def describe_stream(skeleton, fps: float, params) -> bytes:
    """zlib-compressed JSON: fps, stream parameters and the skeleton as BVH HIERARCHY text."""
    from gateway.formats.bvh import format_bvh
    from gateway.skeleton.model import Motion

    hierarchy = format_bvh(Motion(skeleton, np.zeros((0, skeleton.num_channels)), 1.0 / fps))
    doc = {"fps": fps, "params": params.to_dict(), "skeleton": skeleton.name,
           "fingerprint": skeleton.fingerprint(), "bvh": hierarchy}
    return zlib.compress(json.dumps(doc, separators=(",", ":")).encode(), 9)


def inflate_description(blob: bytes) -> bytes:
    """The description's JSON, inflated to at most ``MAX_INFLATED_BYTES`` (more is refused,
    never allocated); raises PacketError."""
    if len(blob) > MAX_DESCRIPTION_BYTES:
        raise PacketError("header_bounds", f"a stream description of {len(blob)} bytes (at most "
                          f"{MAX_DESCRIPTION_BYTES})")
    inflater = zlib.decompressobj()
    try:
        text = inflater.decompress(blob, MAX_INFLATED_BYTES)
        if inflater.unconsumed_tail or not inflater.eof:
            if inflater.unconsumed_tail:
                raise PacketError("header_bounds", f"a stream description inflating beyond "
                                  f"{MAX_INFLATED_BYTES} bytes")
            raise PacketError("header_content", "a truncated stream description")
    except zlib.error as exc:
        raise PacketError("header_content", f"unreadable stream description: {exc}") from None
    return text


#: BVH keywords that each make one joint (an end site is one too), in the JSON-escaped text.
_JOINT_WORDS = re.compile(rb"(?:ROOT|JOINT) |End Site")


#: Descriptions read lately (their blob → the result or the refusal): a header repeated under
#: many stream ids (a real one every second, or a flood of one forged one) is parsed once.
_READ: dict[bytes, tuple] = {}
_READ_KEEP = 32


def read_stream_description(blob: bytes):
    """Inverse of :func:`describe_stream` → ``(skeleton, fps, params)``; raises PacketError.

    Everything a decoder would allocate from is bounded here first: the inflated size, the
    joints (counted in the text before it is parsed), the channels and the fps; the stream
    parameters are bounded by ``StreamParams``.  The skeleton may be shared with other
    readers of the same blob: it is not to be changed."""
    blob = bytes(blob)
    known = _READ.pop(blob, None)
    if known is None:
        try:
            known = (_read_stream_description(blob), None)
        except PacketError as exc:
            known = (None, exc)
    _READ[blob] = known
    while len(_READ) > _READ_KEEP:
        del _READ[next(iter(_READ))]
    result, refusal = known
    if refusal is not None:
        raise PacketError(refusal.reason, str(refusal))
    return result


def _read_stream_description(blob: bytes):
    from gateway.formats.bvh import parse_bvh
    from gateway.stream.params import StreamParams

    text = inflate_description(blob)
    joints = len(_JOINT_WORDS.findall(text))
    if joints > MAX_JOINTS:
        raise PacketError("header_bounds", f"a stream description of {joints} joints (at most "
                          f"{MAX_JOINTS})")
    try:
        doc = json.loads(text)
        motion = parse_bvh(doc["bvh"], "<stream header>")
        params = StreamParams.from_dict(doc["params"])
        fps = float(doc["fps"])
    except Exception as exc:  # any defect in a header is one kind of malformed input
        raise PacketError("header_content", f"unreadable stream description: {exc}") from None
    if not (0 < fps <= MAX_FPS):
        raise PacketError("header_content", f"stream description has fps {fps} (expected "
                          f"0..{MAX_FPS:g})")
    skeleton = motion.skeleton
    if len(skeleton.joints) > MAX_JOINTS or skeleton.num_channels > MAX_CHANNELS:
        raise PacketError("header_bounds", f"a skeleton of {len(skeleton.joints)} joints and "
                          f"{skeleton.num_channels} channels (at most {MAX_JOINTS} and "
                          f"{MAX_CHANNELS})")
    skeleton.name = str(doc.get("skeleton", skeleton.name))
    return skeleton, fps, params


def header_parts(blob: bytes, max_payload: int) -> list[tuple[int, int, int, bytes]]:
    """Split a description into ``(part, parts, blob_crc, chunk)`` fitting ``max_payload``."""
    room = max_payload - HEADER_SIZE - _HEADER_PART.size
    chunks = [blob[i:i + room] for i in range(0, len(blob), room)] or [b""]
    crc = crc32c.crc32c(blob)
    return [(i, len(chunks), crc, c) for i, c in enumerate(chunks)]


def blob_crc(blob: bytes) -> int:
    return crc32c.crc32c(blob)
