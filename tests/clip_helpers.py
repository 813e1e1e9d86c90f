"""What the clip tests share: the short CMU walk they compress, and the CRC-32 trailer that
ends a clip file, for the altered files they build (zlib's CRC-32 of everything before it,
little-endian, as the format says: written out here, not borrowed from the writer)."""

from __future__ import annotations

import struct
import zlib

from gateway.formats import read_bvh
from gateway.skeleton.model import Motion
from tests.conftest import FIXTURES

#: CMU 60_01 cut to 240 frames at 60 fps, in CMU units
SHORT_WALK = FIXTURES / "cmu_60_01_short.bvh"


def short_walk(frames: int | None = 120) -> Motion:
    """The first ``frames`` frames of :data:`SHORT_WALK` (all of it with None)."""
    motion = read_bvh(SHORT_WALK)
    return motion if frames is None else motion.slice(0, frames)


def with_crc(body: bytes | bytearray) -> bytes:
    """``body`` with the clip file's CRC-32 trailer."""
    return bytes(body) + struct.pack("<I", zlib.crc32(body))
