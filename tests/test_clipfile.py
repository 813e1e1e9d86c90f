"""The clip file: round trip, and every corrupt or truncated clip is a FormatError at an offset."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from gateway.compress.clipfile import MAGIC, decode_clip
from gateway.compress.codec import compress, decompress, raw_bytes
from gateway.errors import FormatError
from gateway.metrics import rmse
from gateway.skeleton.model import guess_unit_cm
from tests.clip_helpers import short_walk, with_crc


@pytest.fixture(scope="module")
def motion():
    return short_walk()


@pytest.fixture(scope="module")
def clip(motion):
    return compress(motion, ratio=15, method="fixed")


def test_round_trip_keeps_skeleton_rate_and_meets_ratio(motion, clip):
    decoded = decompress(clip.data)
    assert decoded.skeleton.fingerprint() == motion.skeleton.fingerprint()  # offsets exact
    assert decoded.frames == motion.frames
    assert decoded.frame_time == pytest.approx(motion.frame_time)
    assert raw_bytes(motion) / len(clip.data) >= 15
    assert clip.ratio == pytest.approx(raw_bytes(motion) / len(clip.data))
    unit = guess_unit_cm(motion.skeleton)[0]
    assert rmse(motion, decoded, unit_cm=unit) == pytest.approx(clip.rmse_cm, rel=1e-6)


def test_header_fields(clip):
    data = clip.data
    assert data[:4] == MAGIC and data[4] == 1
    assert struct.unpack("<I", data[-4:])[0] == zlib.crc32(data[:-4])


def test_every_truncation_is_a_format_error(clip):
    data = clip.data
    for n in list(range(0, 40)) + list(range(40, len(data), max(1, len(data) // 60))):
        with pytest.raises(FormatError) as info:
            decode_clip(data[:n], "t.mgc")
        assert info.value.offset is not None


def test_bit_flips_fail_the_checksum(clip):
    data = bytearray(clip.data)
    for pos in range(0, len(data), max(1, len(data) // 50)):
        bad = bytearray(data)
        bad[pos] ^= 0x10
        with pytest.raises(FormatError) as info:
            decode_clip(bytes(bad))
        assert info.value.offset is not None


def test_corruption_behind_a_valid_checksum_never_crashes(clip):
    """A writer bug or a forged file: the checksum passes, the content is garbage.  The reader
    must still answer with a FormatError (or a valid clip), never an IndexError/numpy crash."""
    rng = np.random.default_rng(7)
    body = clip.data[:-4]
    outcomes = {"ok": 0, "error": 0}
    for _ in range(300):
        bad = bytearray(body)
        for pos in rng.integers(6, len(bad), size=rng.integers(1, 4)):
            bad[pos] = int(rng.integers(0, 256))
        try:
            decoded = decode_clip(with_crc(bad))
        except FormatError as exc:
            assert exc.offset is not None and 0 <= exc.offset <= len(bad) + 4
            outcomes["error"] += 1
        else:
            assert decoded.frames > 0
            outcomes["ok"] += 1
    assert outcomes["error"] > 0


def test_wrong_magic_and_version(clip):
    with pytest.raises(FormatError, match="not a clip file"):
        decode_clip(b"HIERARCHY\n" + clip.data[10:])
    body = bytearray(clip.data[:-4])
    body[4] = 9
    with pytest.raises(FormatError, match="version 9") as info:
        decode_clip(with_crc(body), "v.mgc")
    assert info.value.offset == 4


def test_skeleton_with_axes_and_inexact_offsets_round_trips(motion):
    from dataclasses import replace

    from gateway.compress.clipfile import Clip, encode_clip
    from gateway.compress.spline import fit_channel
    from gateway.skeleton.model import Skeleton

    c, s = np.cos(0.3), np.sin(0.3)
    joints = list(motion.skeleton.joints)
    joints[1] = replace(joints[1], offset=(1 / 3, -0.0, 2.0),
                        axis=((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
    joints[2] = replace(joints[2], name="renamed_site_like")
    skeleton = Skeleton(joints, name="odd")
    curves = [fit_channel(motion.channels[:, i], 1.0, 2.0**-7)
              for i in range(skeleton.num_channels)]
    clip = decode_clip(encode_clip(Clip(skeleton, 0.01, motion.frames, None, curves)))
    j1 = clip.skeleton.joints[1]
    assert j1.offset[0] == pytest.approx(1 / 3, rel=1e-7) and np.signbit(j1.offset[1])
    assert np.allclose(j1.axis, joints[1].axis, atol=1e-7)
    assert clip.skeleton.names == skeleton.names and clip.unit_cm is None
    def sites(sk):
        return [(e.name, e.parent, e.offset) for e in sk.joints if e.is_end_site]

    assert sites(clip.skeleton) == sites(skeleton)


def _varint_bytes(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n >> 7 else 0))
        n >>= 7
        if not n:
            return bytes(out)


def test_names_use_the_preset_dictionary_and_clips_without_it_still_decode(motion, clip):
    from gateway.compress.clipfile import FLAG_NAME_DICTIONARY, skeleton_block

    data = clip.data
    assert data[5] & FLAG_NAME_DICTIONARY
    plain = skeleton_block(motion.skeleton)
    assert len(skeleton_block(motion.skeleton, True)) < len(plain) - 50
    # rebuild the same clip as a writer without the dictionary would have (flag 0)
    at = 18 + len(_varint_bytes(motion.frames))
    length, shift, pos = 0, 0, at
    while True:
        byte = data[pos]
        length |= (byte & 0x7F) << shift
        shift += 7
        pos += 1
        if not byte & 0x80:
            break
    old = bytearray(data[:at]) + _varint_bytes(len(plain)) + plain + data[pos + length : -4]
    old[5] &= ~FLAG_NAME_DICTIONARY
    decoded = decode_clip(with_crc(old))
    assert decoded.skeleton.fingerprint() == motion.skeleton.fingerprint()
    assert decoded.skeleton.names == motion.skeleton.names
    new = decode_clip(data)
    assert all(np.array_equal(a.coefficients, b.coefficients)
               for a, b in zip(decoded.curves, new.curves, strict=True))
