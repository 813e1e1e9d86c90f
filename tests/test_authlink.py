"""The authenticated link: a real stream sealed and opened decodes as before; refusals are
counted and logged once per source address per interval."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest
from wire_helpers import assert_lossless

from gateway import auth
from gateway.formats import read_bvh
from gateway.stream import StreamParams, authlink
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder

PEER = ("192.0.2.7", 40000)


@pytest.fixture(scope="module")
def stream():
    motion = read_bvh(Path(__file__).parent / "fixtures" / "cmu_60_01_short.bvh").slice(0, 90)
    params = StreamParams(max_payload=authlink.stream_max_payload(True), interleave_window=10,
                          syndrome_offset=4, lookahead=4)
    encoder = StreamEncoder(motion.skeleton, motion.fps, params, stream_id=77)
    return motion, [d for f in motion.channels for d in encoder.push(f)] + encoder.flush()


def _decode(datagrams):
    decoder = StreamDecoder()
    for d in datagrams:
        decoder.feed(d)
    return decoder, dict(decoder.finish())


@pytest.mark.parametrize("encrypt", [True, False])
def test_sealed_stream_fits_512_bytes_and_decodes_bit_exact(stream, encrypt):
    motion, datagrams = stream
    key = auth.generate_key()
    sealed = authlink.LinkSealer(key, encrypt).seal(datagrams)
    assert max(len(d) for d in sealed) <= 512
    assert max(len(d) for d in datagrams) > 512 - 2 * auth.OVERHEAD  # the budget is used
    opener = authlink.LinkOpener(key, encrypt)
    opened = [opener.open(d, PEER, 0.0) for d in sealed]
    assert opened == datagrams and opener.accepted == len(sealed)
    decoder, frames = _decode(opened)
    assert decoder.counters["malformed"] == 0
    assert_lossless(np.stack([frames[i] for i in range(motion.frames)]), motion.channels,
                    motion.skeleton)


def test_sealing_a_full_size_stream_datagram_is_refused_clearly(stream):
    with pytest.raises(auth.GatewayError, match="stream_max_payload"):
        authlink.LinkSealer(auth.generate_key()).seal([b"x" * 500])


def test_forged_and_replayed_datagrams_are_dropped_and_counted(stream):
    _, datagrams = stream
    key = auth.generate_key()
    sealed = authlink.LinkSealer(key).seal(datagrams)
    opener = authlink.LinkOpener(key)
    delivered = []
    for i, d in enumerate(sealed):
        if i % 7 == 3:
            forged = bytearray(d)
            forged[30] ^= 0x10
            assert opener.open(bytes(forged), PEER, 0.0) is None
        delivered.append(opener.open(d, PEER, 0.0))
        if i % 5 == 0:
            assert opener.open(d, PEER, 0.0) is None  # replay
    assert delivered == datagrams
    counts = opener.counters()
    assert counts["auth_forged"] == len(range(3, len(sealed), 7))
    assert counts["auth_replayed"] == len(range(0, len(sealed), 5))


def test_wrong_key_logs_one_line_per_address_per_interval(stream, caplog):
    _, datagrams = stream
    ours, theirs = auth.Key(1, os.urandom(32)), auth.Key(1, os.urandom(32))
    sealed = authlink.LinkSealer(theirs).seal(datagrams)
    log = logging.getLogger("test.authlink")
    opener = authlink.LinkOpener(ours, logger=log, log_interval_s=10.0)
    other = ("2001:db8::5", 5005)
    with caplog.at_level(logging.WARNING, logger="test.authlink"):
        for i, d in enumerate(sealed):
            assert opener.open(d, PEER, now=i * 0.01) is None
            assert opener.open(d, other, now=i * 0.01) is None
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 2 and len(sealed) > 100
        assert lines[0].startswith("datagrams from 192.0.2.7:40000 refused (forged 1)")
        assert "wrong key" in lines[0] and "[2001:db8::5]:5005" in lines[1]
        opener.open(sealed[0], PEER, now=20.0)  # the interval has passed: one summary line
        assert len(caplog.records) == 3
        assert f"forged {len(sealed)}" in caplog.records[-1].getMessage()
    assert opener.counters()["auth_forged"] == 2 * len(sealed) + 1


def test_plain_and_unknown_key_datagrams_get_their_own_hint(stream, caplog):
    _, datagrams = stream
    key = auth.Key(5, os.urandom(32))
    opener = authlink.LinkOpener(key, logger=logging.getLogger("test.authlink2"))
    stranger = authlink.LinkSealer(auth.Key(6, os.urandom(32))).seal(datagrams[:3])
    downgrade = authlink.LinkSealer(key, encrypt=False).seal(datagrams[:1])
    with caplog.at_level(logging.WARNING, logger="test.authlink2"):
        assert opener.open(datagrams[0], ("10.0.0.1", 1), 0.0) is None
        assert opener.open(stranger[0], ("10.0.0.2", 1), 0.0) is None
        assert opener.open(downgrade[0], ("10.0.0.3", 1), 0.0) is None
    text = [r.getMessage() for r in caplog.records]
    assert "no [auth] key_file" in text[0] and "another key file" in text[1]
    assert "encrypt" in text[2]
    assert opener.counters() == {"auth_accepted": 0, "auth_unauthenticated": 1,
                                 "auth_unknown_key": 1, "auth_wrong_mode": 1}


def test_a_flood_of_source_addresses_keeps_the_failure_table_bounded():
    failures = authlink.FailureLog(logging.getLogger("test.authlink3"), max_sources=64)
    for i in range(10_000):
        failures.note(("198.51.100.1", i), "forged", 0.0)
    assert failures.lines == 10_000  # each new address gets its line once ...
    for _ in range(10_000):
        failures.note(("198.51.100.1", 9_999), "forged", 1.0)
    assert failures.lines == 10_000  # ... and a known one stays quiet within its interval


def test_key_file_settings(tmp_path):
    assert authlink.load_key("") is None
    path = tmp_path / "k.key"
    key = auth.generate_key(9)
    auth.write_key_file(path, key)
    assert authlink.load_key(str(path)) == key
    path.chmod(0o644)
    with pytest.raises(auth.KeyFileError, match=r"\[auth\] key_file: .*mode 0644.*0600"):
        authlink.load_key(str(path))


def test_the_receive_screen_refuses_from_the_prefix_what_open_refuses_for_the_same_reason(
        stream):
    _, datagrams = stream
    key = auth.Key(5, os.urandom(32))
    sealed = authlink.LinkSealer(key).seal(datagrams[:2])
    forged = bytearray(sealed[1])
    forged[-1] ^= 1  # our prefix and key id, a bad tag: only the full check can tell
    stranger = authlink.LinkSealer(auth.Key(6, os.urandom(32))).seal(datagrams[:1])[0]
    newer = bytes([*sealed[0][:2], auth.VERSION + 1, *sealed[0][3:]])
    cases = [sealed[0], bytes(forged), datagrams[0], stranger, newer, b"MA", b"\0" * 80]
    screen = authlink.LinkOpener(key, logger=logging.getLogger("test.screen"))
    reference = authlink.LinkOpener(key, logger=logging.getLogger("test.screen"))
    buffer = bytearray(1500)
    kept = []
    for d in cases:
        buffer[:len(d)] = d
        if screen.screen(memoryview(buffer), len(d), PEER):
            kept.append(d)
        reference.open(d, PEER, 0.0)
    # what passes is exactly what the prefix cannot refuse; open() decides the rest
    assert kept == [sealed[0], bytes(forged)]
    for d in kept:
        screen.open(d, PEER, 0.0)
    # the same datagrams in the same buckets as the full check alone
    assert screen.counters() == reference.counters() == {
        "auth_accepted": 1, "auth_bad_magic": 1, "auth_bad_version": 1, "auth_forged": 1,
        "auth_short": 1, "auth_unauthenticated": 1, "auth_unknown_key": 1}
