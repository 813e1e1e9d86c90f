"""Authenticated datagrams: key files, MAC and AEAD envelopes, forgeries and replays."""

from __future__ import annotations

import os
import stat

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gateway.auth import (
    OVERHEAD,
    KeyFileError,
    Opener,
    ReplayWindow,
    Sealer,
    generate_key,
    read_key_file,
    write_key_file,
)
from gateway.cli import main

KEY = generate_key(7)


def test_keygen_writes_a_0600_file_that_reads_back(tmp_path, capsys):
    path = tmp_path / "stream.key"
    assert main(["keygen", "-o", str(path), "--key-id", "42"]) == 0
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    key = read_key_file(path)
    assert key.key_id == 42 and len(key.secret) == 32
    assert main(["keygen", "-o", str(path)]) == 2  # never overwrites silently
    assert "refusing to overwrite" in capsys.readouterr().err
    assert read_key_file(path) == key


def test_key_file_readable_by_others_is_refused(tmp_path):
    path = tmp_path / "k"
    write_key_file(path, KEY)
    os.chmod(path, 0o644)
    with pytest.raises(KeyFileError, match=r"mode 0644; it must be 0600"):
        read_key_file(path)
    with pytest.raises(KeyFileError, match="not found"):
        read_key_file(tmp_path / "missing")
    bad = tmp_path / "bad"
    bad.write_text("mocap-gateway-key v1\nkey_id = 1\nkey = zz\n")
    os.chmod(bad, 0o600)
    with pytest.raises(KeyFileError, match="bytes of hex"):
        read_key_file(bad)


@pytest.mark.parametrize("encrypt", [True, False])
def test_round_trip_and_overhead(encrypt):
    sealer, opener = Sealer(KEY, encrypt=encrypt), Opener(KEY)
    for payload in (b"", b"x", bytes(range(256)) * 2):
        sealed = sealer.seal(payload)
        assert len(sealed) == len(payload) + OVERHEAD
        assert opener.open(sealed) == (payload, None)
    if encrypt:
        assert bytes(range(256)) not in sealer.seal(bytes(range(256)))


@pytest.mark.parametrize("encrypt", [True, False])
def test_forged_replayed_and_wrong_key_are_dropped(encrypt):
    sealer, opener = Sealer(KEY, encrypt=encrypt), Opener(KEY)
    first = sealer.seal(b"keyframes")
    assert opener.open(first)[1] is None
    assert opener.open(first) == (None, "replayed")
    second = bytearray(sealer.seal(b"keyframes"))
    second[-1] ^= 1
    assert opener.open(bytes(second)) == (None, "forged")
    header_flip = bytearray(sealer.seal(b"keyframes"))
    header_flip[10] ^= 0x80  # the session field is authenticated too
    assert opener.open(bytes(header_flip)) == (None, "forged")
    other = Sealer(generate_key(7), encrypt=encrypt).seal(b"keyframes")
    assert opener.open(other) == (None, "forged")
    assert opener.open(Sealer(generate_key(8)).seal(b"x")) == (None, "unknown_key")
    assert opener.open(b"short") == (None, "short")


def test_mode_can_be_required():
    opener = Opener(KEY, require_encryption=True)
    assert opener.open(Sealer(KEY, encrypt=False).seal(b"p")) == (None, "wrong_mode")
    assert opener.open(Sealer(KEY, encrypt=True).seal(b"p"))[1] is None


def test_reordered_datagrams_inside_the_window_are_accepted_once():
    sealer, opener = Sealer(KEY), Opener(KEY, window=64)
    sealed = [sealer.seal(bytes([i])) for i in range(100)]
    order = list(range(40, 100)) + list(range(40, 50)) + [35, 36]
    results = [opener.open(sealed[i])[1] for i in order]
    assert results[:60] == [None] * 60
    assert results[60:70] == ["replayed"] * 10
    assert results[70:] == ["too_old", None]  # 99-35 = 64 is outside, 99-36 = 63 inside


def test_forgeries_do_not_create_sessions():
    opener = Opener(KEY, max_sessions=4)
    good = Sealer(KEY)
    assert opener.open(good.seal(b"a"))[1] is None
    for _ in range(50):
        forged = bytearray(Sealer(KEY).seal(b"a"))
        forged[-3] ^= 0xFF
        assert opener.open(bytes(forged)) == (None, "forged")
    assert opener.open(good.seal(b"b"))[1] is None
    assert len(opener._sessions) == 1  # noqa: SLF001 - white-box check of the bound


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_opener_never_raises_on_arbitrary_bytes(data):
    payload, reason = Opener(KEY).open(data)
    assert payload is None and reason in {
        "short", "bad_magic", "bad_version", "unknown_key", "wrong_mode", "forged"}


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=1, max_size=200), st.integers(0, 10_000), st.integers(0, 255))
def test_any_single_byte_change_is_caught(payload, position, flip):
    sealed = bytearray(Sealer(KEY).seal(payload))
    position %= len(sealed)
    sealed[position] ^= flip or 1
    assert Opener(KEY).open(bytes(sealed))[0] is None


def test_replay_window_bitmap():
    w = ReplayWindow(8)
    for c in (5, 3, 9):
        assert w.check(c) is None
        w.record(c)
    assert w.check(3) == "replayed" and w.check(1) == "too_old" and w.check(4) is None
