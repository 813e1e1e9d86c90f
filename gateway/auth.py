"""Datagram authentication: pre-shared key files, a MAC or AEAD envelope, and a replay window.

Envelope (big-endian), wrapped around every stream datagram::

    magic  b"MA"      2 bytes
    version           1 byte   (1)
    flags             1 byte   bit 0: payload encrypted (ChaCha20-Poly1305), else HMAC only
    key_id            2 bytes  which pre-shared key
    session           4 bytes  random per sender start: keeps nonces unique across restarts
    counter           8 bytes  per-session datagram counter (the nonce's low part)
    payload           n bytes  the stream datagram, or its ciphertext
    tag              16 bytes  Poly1305 tag, or HMAC-SHA256 truncated to 16 bytes

The 18-byte header is authenticated with the payload.  The receiver keeps, per (key id,
session), a sliding window of seen counters and drops repeats and datagrams older than the
window.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from gateway.errors import GatewayError
from gateway.fileio import write_atomic

MAGIC = b"MA"
VERSION = 1
FLAG_ENCRYPTED = 0x01
HEADER = struct.Struct(">2sBBHIQ")
TAG_BYTES = 16
#: bytes the envelope adds to each datagram
OVERHEAD = HEADER.size + TAG_BYTES
KEY_BYTES = 32
KEY_FILE_TAG = "mocap-gateway-key"


class KeyFileError(GatewayError):
    """A key file that is missing, malformed or readable by others."""


@dataclass(frozen=True)
class Key:
    key_id: int
    secret: bytes

    def __post_init__(self) -> None:
        if not 0 <= self.key_id <= 0xFFFF:
            raise KeyFileError(f"key id must be 0..65535, got {self.key_id}")
        if len(self.secret) != KEY_BYTES:
            raise KeyFileError(f"a key is {KEY_BYTES} bytes, got {len(self.secret)}")

    def _subkey(self, label: bytes) -> bytes:
        return hmac.new(self.secret, label, hashlib.sha256).digest()

    @property
    def mac_key(self) -> bytes:
        return self._subkey(b"mocap-gateway mac v1")

    @property
    def aead_key(self) -> bytes:
        return self._subkey(b"mocap-gateway aead v1")


def generate_key(key_id: int | None = None) -> Key:
    return Key(secrets.randbelow(0x10000) if key_id is None else key_id,
               secrets.token_bytes(KEY_BYTES))


def write_key_file(path: str | os.PathLike, key: Key, force: bool = False) -> None:
    """Write a key file with mode 0600 (set before any secret byte is written)."""
    target = Path(path)
    if target.exists() and not force:
        raise KeyFileError(f"{target}: already exists; refusing to overwrite a key (use --force)")
    text = f"{KEY_FILE_TAG} v1\nkey_id = {key.key_id}\nkey = {key.secret.hex()}\n"
    write_atomic(target, text.encode("ascii"), mode=0o600)


def read_key_file(path: str | os.PathLike) -> Key:
    """Read a key file; refuse one that group or others can read or write."""
    target = Path(path)
    try:
        info = target.stat()
        text = target.read_text(encoding="ascii")
    except FileNotFoundError:
        raise KeyFileError(f"{target}: key file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"{target}: cannot read key file: {exc}") from None
    mode = stat.S_IMODE(info.st_mode)
    if mode & 0o077:
        raise KeyFileError(
            f"{target}: key file has mode {mode:04o}; it must be 0600 (chmod 600 {target})"
        )
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    if not lines or lines[0] != f"{KEY_FILE_TAG} v1":
        raise KeyFileError(f"{target}:1: expected '{KEY_FILE_TAG} v1' (made by keygen)")
    fields: dict[str, str] = {}
    for n, line in enumerate(lines[1:], start=2):
        name, sep, value = (part.strip() for part in line.partition("="))
        if not sep or name not in ("key_id", "key"):
            raise KeyFileError(f"{target}: line {n}: expected 'key_id = N' or 'key = HEX'")
        fields[name] = value
    try:
        key_id = int(fields["key_id"])
        secret = bytes.fromhex(fields["key"])
    except KeyError as exc:
        raise KeyFileError(f"{target}: missing field {exc.args[0]!r}") from None
    except ValueError:
        raise KeyFileError(f"{target}: key_id must be an integer and key {KEY_BYTES} "
                           "bytes of hex") from None
    return Key(key_id, secret)


class Sealer:
    """Sender side: wraps each datagram in the envelope, counting from a random session."""

    def __init__(self, key: Key, encrypt: bool = True, session: int | None = None) -> None:
        self.key = key
        self.encrypt = encrypt
        self.session = secrets.randbits(32) if session is None else session
        self.counter = 0
        self._mac_key = key.mac_key
        self._aead = None
        if encrypt:
            from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

            self._aead = ChaCha20Poly1305(key.aead_key)

    def seal(self, payload: bytes) -> bytes:
        if self.counter >= 2**64:
            raise GatewayError("datagram counter exhausted for this session; restart the sender")
        flags = FLAG_ENCRYPTED if self.encrypt else 0
        header = HEADER.pack(MAGIC, VERSION, flags, self.key.key_id, self.session, self.counter)
        nonce = struct.pack(">IQ", self.session, self.counter)
        self.counter += 1
        if self._aead is not None:
            return header + self._aead.encrypt(nonce, payload, header)
        tag = hmac.new(self._mac_key, header + payload, hashlib.sha256).digest()[:TAG_BYTES]
        return header + payload + tag


class ReplayWindow:
    """Sliding window over a session's counters (like IPsec's): accept each counter once."""

    def __init__(self, size: int = 1024) -> None:
        self.size = size
        self.highest = -1
        self.bits = 0  # bit k set: counter (highest - k) was seen

    def check(self, counter: int) -> str | None:
        """``None`` if fresh, else the drop reason (does not record)."""
        if counter > self.highest:
            return None
        age = self.highest - counter
        if age >= self.size:
            return "too_old"
        return "replayed" if (self.bits >> age) & 1 else None

    def record(self, counter: int) -> None:
        if counter > self.highest:
            shift = counter - self.highest
            self.bits = ((self.bits << shift) | 1) & ((1 << self.size) - 1)
            self.highest = counter
        else:
            self.bits |= 1 << (self.highest - counter)


class Opener:
    """Receiver side: verifies, decrypts and de-duplicates; never raises on bad input.

    ``open`` returns ``(payload, None)`` or ``(None, reason)`` with reason one of
    ``short``, ``bad_magic``, ``bad_version``, ``unknown_key``, ``wrong_mode``, ``forged``,
    ``replayed``, ``too_old``.  Sessions are kept in a bounded LRU table.
    """

    def __init__(self, keys: list[Key] | Key, require_encryption: bool | None = None,
                 window: int = 1024, max_sessions: int = 256) -> None:
        keys = [keys] if isinstance(keys, Key) else list(keys)
        self.keys = {k.key_id: k for k in keys}
        self.require_encryption = require_encryption
        self.window = window
        self.max_sessions = max_sessions
        self._sessions: OrderedDict[tuple[int, int], ReplayWindow] = OrderedDict()
        self._aeads: dict[int, object] = {}
        self._mac_keys = {k.key_id: k.mac_key for k in keys}

    def _aead_for(self, key_id: int):
        if key_id not in self._aeads:
            from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

            self._aeads[key_id] = ChaCha20Poly1305(self.keys[key_id].aead_key)
        return self._aeads[key_id]

    def open(self, datagram: bytes) -> tuple[bytes | None, str | None]:
        if len(datagram) < OVERHEAD:
            return None, "short"
        magic, version, flags, key_id, session, counter = HEADER.unpack_from(datagram)
        if magic != MAGIC:
            return None, "bad_magic"
        if version != VERSION:
            return None, "bad_version"
        if key_id not in self.keys:
            return None, "unknown_key"
        encrypted = bool(flags & FLAG_ENCRYPTED)
        if flags & ~FLAG_ENCRYPTED or (
            self.require_encryption is not None and encrypted != self.require_encryption
        ):
            return None, "wrong_mode"
        slot = (key_id, session)
        window = self._sessions.get(slot)
        if window is not None:
            reason = window.check(counter)
            if reason:
                return None, reason
        header = datagram[: HEADER.size]
        body = datagram[HEADER.size:]
        if encrypted:
            from cryptography.exceptions import InvalidTag

            nonce = struct.pack(">IQ", session, counter)
            try:
                payload = self._aead_for(key_id).decrypt(nonce, body, header)
            except InvalidTag:
                return None, "forged"
        else:
            payload, tag = body[:-TAG_BYTES], body[-TAG_BYTES:]
            want = hmac.new(self._mac_keys[key_id], header + payload, hashlib.sha256).digest()
            if not hmac.compare_digest(tag, want[:TAG_BYTES]):
                return None, "forged"
        # Only authentic datagrams create or advance sessions, so forgeries cannot evict them.
        if window is None:
            window = self._sessions[slot] = ReplayWindow(self.window)
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        else:
            self._sessions.move_to_end(slot)
        window.record(counter)
        return payload, None
