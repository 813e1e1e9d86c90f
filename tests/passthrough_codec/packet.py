"""Passthrough wire format: MAGIC, stream id (u32), kind (u8), then the kind's payload."""

from __future__ import annotations

import struct

MAGIC = b"PTC1"
HEAD = struct.Struct("!4sIB")
HEADER, FRAME, END = 0, 1, 2


def pack(stream_id: int, kind: int, payload: bytes) -> bytes:
    return HEAD.pack(MAGIC, stream_id, kind) + payload


def unpack(datagram: bytes) -> tuple[int, int, bytes] | None:
    if len(datagram) < HEAD.size or datagram[:4] != MAGIC:
        return None
    _, stream_id, kind = HEAD.unpack_from(datagram)
    return stream_id, kind, datagram[HEAD.size:]


def peek_stream_id(datagram: bytes) -> int | None:
    parsed = unpack(datagram)
    return None if parsed is None else parsed[0]
