"""The wire-format test vectors of docs/wire.md (tests/fixtures/wire/), as the encoders make them.

The two-joint skeleton and three frames of the worked example go through the real encoders
(v1 ``ildpc``, v2 and v3), and the first datagram of each kind is kept; the invalid vectors are
those datagrams with one field broken (then resealed where the check behind the CRC is meant).
``vectors.json`` lists every file with its expected fields or the reason word it is refused
with.  ``python -m tools.make_wire_vectors`` writes them; run it only when the wire format
changes on purpose: the tests compare what the encoders make now against the committed files.
"""

from __future__ import annotations

import struct

from gateway import auth
from gateway.formats.bvh import parse_bvh
from gateway.stream import packet
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams

#: The worked example of docs/wire.md: a root with six channels and a knee with three.
EXAMPLE_BVH = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.0333333
1.5 90.0 -2.25 10.0 -20.0 30.0 45.0 0.5 -179.5
1.6 90.1 -2.20 11.0 -19.0 31.0 44.0 0.6 179.9
1.7 90.2 -2.15 12.0 -18.0 32.0 43.0 0.7 179.3
"""
STREAM_ID = 0x0A0B0C0D
V2_PARAMS = dict(method="v2", interleave_window=2, lookahead=0, packets_per_frame=1,
                 budget=1500.0, header_interval_s=60.0)
V3_PARAMS = dict(V2_PARAMS, method="v3")
V1_PARAMS = dict(method="ildpc", interleave_window=4, syndrome_offset=2, lookahead=0,
                 header_interval_s=60.0)
#: The envelope vectors' key (never a real one), session salt and sender clock.
KEY = auth.Key(0x1234, bytes(range(32)))
SALT = bytes(range(0xA0, 0xB0))
SENT_S = 1_766_534_400.0  # 2025-12-24 00:00 UTC


def encode(params: dict) -> list[bytes]:
    motion = parse_bvh(EXAMPLE_BVH, "<example>")
    encoder = StreamEncoder(motion.skeleton, 30.0, StreamParams(**params), STREAM_ID)
    out = []
    for row in motion.channels:
        out += encoder.push(row)
    return out + encoder.flush()


def first(datagrams: list[bytes], version: int, kind: int, after: int = 0) -> bytes:
    """The first datagram of ``version`` and ``kind`` (skipping ``after`` of them)."""
    found = [d for d in datagrams if d[2] == version and d[3] == kind]
    return found[after]


def fields(p: packet.Packet) -> dict:
    if isinstance(p, packet.DataPacket):
        return {"kind": "data", "stream_id": p.stream_id, "sequence": p.sequence,
                "clock": p.clock, "syndrome_bytes": p.syndrome_bytes,
                "fragments": [{"joint_id": int(f["joint_id"]), "key_time": int(f["key_time"]),
                               "key_type": int(f["key_type"]),
                               "values": [float(v) for v in f["values"]],
                               "syndrome": bytes(f["syndrome"]).hex()}
                              for f in p.fragments]}
    if isinstance(p, packet.HeaderPart):
        return {"kind": "stream_header", "stream_id": p.stream_id, "sequence": p.sequence,
                "clock": p.clock, "part": p.part, "parts": p.parts, "blob_crc": p.blob_crc,
                "chunk_bytes": len(p.chunk)}
    if isinstance(p, packet.EndOfStream):
        return {"kind": "end", "stream_id": p.stream_id, "sequence": p.sequence,
                "clock": p.clock, "frames": p.frames}
    return {"kind": "compact", "stream_id": p.stream_id, "frame": p.frame, "index": p.index,
            "tail": p.tail, "skeleton_hash": p.skeleton_hash, "body": p.body.hex()}


def vectors() -> dict[str, tuple[bytes, dict]]:
    v1, v2, v3 = encode(V1_PARAMS), encode(V2_PARAMS), encode(V3_PARAMS)
    valid = {
        "v1_data.bin": first(v1, 1, packet.DATA),
        "v1_stream_header.bin": first(v1, 1, packet.STREAM_HEADER),
        "v1_end.bin": first(v1, 1, packet.END_OF_STREAM),
        "v2_compact_frame1.bin": first(v2, 2, packet.COMPACT, after=1),
        "v2_stream_header.bin": first(v2, 2, packet.STREAM_HEADER),
        "v2_end.bin": first(v2, 2, packet.END_OF_STREAM),
        "v3_compact_frame1.bin": first(v3, 2, packet.COMPACT, after=1),
    }
    out: dict[str, tuple[bytes, dict]] = {}
    for name, data in valid.items():
        out[name] = data, {"valid": True, **fields(packet.parse(data))}

    def broken(name: str, data: bytes, reason: str, reseal: bool = True) -> None:
        out[name] = (packet.reseal(data) if reseal else data), {"valid": False, "reason": reason}

    end, data, head = valid["v1_end.bin"], valid["v1_data.bin"], valid["v1_stream_header.bin"]
    compact = valid["v2_compact_frame1.bin"]
    broken("bad_magic.bin", b"XG" + end[2:], "magic")
    broken("bad_version.bin", end[:2] + b"\x07" + end[3:], "version")
    broken("bad_crc.bin", end[:-1] + bytes([end[-1] ^ 0x01]), "checksum", reseal=False)
    broken("short.bin", end[:21], "short", reseal=False)
    broken("unknown_type.bin", end[:3] + b"\x09" + end[4:], "type")
    broken("data_in_v2.bin", data[:2] + b"\x02" + data[3:], "version")
    broken("data_ragged.bin", data[:-1], "length")
    broken("data_empty.bin", data[:16] + b"\x00\x00" + data[18:22], "empty")
    broken("header_part_out_of_range.bin",
           head[:16] + struct.pack(">H", 5) + head[18:22] + struct.pack(">H", 5) + head[24:],
           "header_part")
    broken("end_long.bin", end + b"\x00", "length")
    broken("compact_in_v1.bin", compact[:2] + b"\x01" + compact[3:], "version")
    broken("compact_short.bin", compact[:19], "short", reseal=False)
    broken("compact_bad_crc.bin", compact[:-1] + bytes([compact[-1] ^ 0x80]), "checksum",
           reseal=False)

    inner = valid["v2_end.bin"]
    for mode, encrypt in (("aead", True), ("hmac", False)):
        sealed = seal(inner, encrypt)
        out[f"auth_{mode}.bin"] = sealed, {
            "valid": True, "kind": "envelope", "encrypted": encrypt, "key_id": KEY.key_id,
            "salt": SALT.hex(), "sent_ms": int(SENT_S * 1000), "counter": 0,
            "payload": "v2_end.bin"}
        out[f"auth_{mode}_forged.bin"] = sealed[:-1] + bytes([sealed[-1] ^ 0x01]), {
            "valid": False, "kind": "envelope", "reason": "forged"}
    out["auth_bad_magic.bin"] = b"MB" + sealed[2:], {"valid": False, "kind": "envelope",
                                                      "reason": "bad_magic"}
    out["auth_stale.bin"] = seal(inner, False, SENT_S - 3600.0), {
        "valid": False, "kind": "envelope", "reason": "stale"}
    return out


def seal(datagram: bytes, encrypt: bool, sent_s: float = SENT_S) -> bytes:
    """``datagram`` in the envelope: the vectors' key and salt, counter 0, sent at ``sent_s``."""
    return auth.Sealer(KEY, encrypt=encrypt, salt=SALT, clock=lambda: sent_s).seal(datagram)
