"""Datagram authentication: pre-shared key files, a MAC or AEAD envelope under a per-session
subkey, a sealed sender time and a replay window that outlives a restart.

Envelope (big-endian), wrapped around every stream datagram::

    magic  b"MA"      2 bytes
    version           1 byte   (2)
    flags             1 byte   bit 0: payload encrypted (ChaCha20-Poly1305), else HMAC only
    key_id            2 bytes  which pre-shared key
    salt             16 bytes  random per sender start: the session, and its subkey's salt
    sent_ms           8 bytes  the sender's clock, ms since 1970 (replays of old traffic)
    counter           8 bytes  per-session datagram counter (the nonce)
    payload           n bytes  the stream datagram, or its ciphertext
    tag              16 bytes  Poly1305 tag, or HMAC-SHA256 truncated to 16 bytes

Each session seals under its own subkey, HKDF-SHA256(key, salt, purpose): a nonce is the
counter alone, unique within the session, and two sessions share a subkey only if their
128-bit random salts collide (about 2^-65 after 2^32 sender starts).  The 38-byte header
is authenticated with the payload.  The receiver keeps, per (key id, salt), a sliding window
of seen counters, refuses datagrams sealed more than ``max_skew_s`` from its own clock, and
can export and restore that table so a restart does not reopen it to replays.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from gateway.errors import GatewayError
from gateway.fileio import write_atomic

MAGIC = b"MA"
VERSION = 2
FLAG_ENCRYPTED = 0x01
HEADER = struct.Struct(">2sBBH16sQQ")
TAG_BYTES = 16
SALT_BYTES = 16
#: bytes the envelope adds to each datagram
OVERHEAD = HEADER.size + TAG_BYTES
KEY_BYTES = 32
KEY_FILE_TAG = "mocap-gateway-key"
#: A key file is a few lines; anything longer is not one (read no further).
MAX_KEY_FILE_BYTES = 4096
#: What a subkey is for: a stream datagram opener never accepts a sealed gait event.
PURPOSES = ("stream", "events")
#: Default bound on |sender clock - receiver clock| for a datagram to be accepted.
DEFAULT_MAX_SKEW_S = 120.0


def hkdf_sha256(ikm: bytes, salt: bytes, info: bytes, length: int = 32) -> bytes:
    """RFC 5869 HKDF with HMAC-SHA256 (extract, then expand to ``length`` bytes)."""
    prk = hmac.new(salt or bytes(32), ikm, hashlib.sha256).digest()
    out, block = b"", b""
    for i in range(1, -(-length // 32) + 1):
        block = hmac.new(prk, block + info + bytes([i]), hashlib.sha256).digest()
        out += block
    return out[:length]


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

    def subkey(self, salt: bytes, purpose: str, mode: str) -> bytes:
        """The session subkey for ``purpose`` (stream, events) and ``mode`` (aead, mac)."""
        return hkdf_sha256(self.secret, salt,
                           f"mocap-gateway v2 {purpose} {mode}".encode("ascii"))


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
        if info.st_size > MAX_KEY_FILE_BYTES:
            raise KeyFileError(f"{target}: {info.st_size} bytes is not a key file (at most "
                               f"{MAX_KEY_FILE_BYTES})")
        with open(target, "rb") as handle:
            text = handle.read(MAX_KEY_FILE_BYTES).decode("ascii")
    except FileNotFoundError:
        raise KeyFileError(f"{target}: key file not found (make it with `mocap-gateway keygen "
                           f"-o {target}` and copy it to the other end)") from None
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
    """Sender side: wraps each datagram in the envelope under this session's subkey."""

    def __init__(self, key: Key, encrypt: bool = True, salt: bytes | None = None,
                 purpose: str = "stream", clock=time.time) -> None:
        if purpose not in PURPOSES:
            raise ValueError(f"purpose {purpose!r}: expected one of {PURPOSES}")
        self.key = key
        self.encrypt = encrypt
        self.salt = secrets.token_bytes(SALT_BYTES) if salt is None else bytes(salt)
        if len(self.salt) != SALT_BYTES:
            raise ValueError(f"a salt is {SALT_BYTES} bytes")
        self.counter = 0
        self.clock = clock
        self._mac_key = key.subkey(self.salt, purpose, "mac")
        self._aead = None
        if encrypt:
            from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

            self._aead = ChaCha20Poly1305(key.subkey(self.salt, purpose, "aead"))

    @property
    def session(self) -> int:
        """The session as a short number for log lines (the salt's first 4 bytes)."""
        return int.from_bytes(self.salt[:4], "big")

    def seal(self, payload: bytes) -> bytes:
        if self.counter >= 2**64:
            raise GatewayError("datagram counter exhausted for this session; restart the sender")
        flags = FLAG_ENCRYPTED if self.encrypt else 0
        sent_ms = max(0, int(self.clock() * 1000))
        header = HEADER.pack(MAGIC, VERSION, flags, self.key.key_id, self.salt, sent_ms,
                             self.counter)
        nonce = nonce_of(self.counter)
        self.counter += 1
        if self._aead is not None:
            return header + self._aead.encrypt(nonce, payload, header)
        tag = hmac.new(self._mac_key, header + payload, hashlib.sha256).digest()[:TAG_BYTES]
        return header + payload + tag


def nonce_of(counter: int) -> bytes:
    """The 96-bit ChaCha20-Poly1305 nonce of a datagram: its counter (the subkey is per
    session, so the counter alone never repeats under one key)."""
    return struct.pack(">IQ", 0, counter)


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


class _Session:
    """What the receiver keeps per (key id, salt)."""

    __slots__ = ("window", "key", "salt", "purpose", "_aead", "_mac_key", "sent_ms", "seen",
                 "floor_ms")

    def __init__(self, window: ReplayWindow, key: Key, salt: bytes, purpose: str) -> None:
        self.window = window
        self.key, self.salt, self.purpose = key, salt, purpose
        self._aead = None     # subkeys derived when first needed: a forgery costs one HKDF
        self._mac_key = None
        self.sent_ms = 0     # the latest sender time accepted
        self.seen = 0.0      # our clock then
        self.floor_ms = -1   # after a crash: nothing sealed at or before this is accepted

    @property
    def aead(self):
        if self._aead is None:
            from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

            self._aead = ChaCha20Poly1305(self.key.subkey(self.salt, self.purpose, "aead"))
        return self._aead

    @property
    def mac_key(self) -> bytes:
        if self._mac_key is None:
            self._mac_key = self.key.subkey(self.salt, self.purpose, "mac")
        return self._mac_key


class Opener:
    """Receiver side: verifies, decrypts and de-duplicates; never raises on bad input.

    ``open`` returns ``(payload, None)`` or ``(None, reason)`` with reason one of
    ``short``, ``bad_magic``, ``bad_version``, ``unknown_key``, ``wrong_mode``, ``forged``,
    ``replayed``, ``too_old``, ``stale`` (sealed more than ``max_skew_s`` from our clock) and
    ``before_restart`` (sealed before a crash of ours may have lost its counters).  Sessions
    are kept in a bounded LRU table; only authentic datagrams create or move them.
    """

    def __init__(self, keys: list[Key] | Key, require_encryption: bool | None = None,
                 window: int = 1024, max_sessions: int = 256, purpose: str = "stream",
                 max_skew_s: float = DEFAULT_MAX_SKEW_S, clock=time.time) -> None:
        keys = [keys] if isinstance(keys, Key) else list(keys)
        self.keys = {k.key_id: k for k in keys}
        self.require_encryption = require_encryption
        self.window = window
        self.max_sessions = max_sessions
        self.purpose = purpose
        self.max_skew_s = max_skew_s
        self.clock = clock
        self.new_sessions = 0  # authentic sessions seen (a persisted table must learn them)
        self._sessions: OrderedDict[tuple[int, bytes], _Session] = OrderedDict()

    def _new_session(self, key_id: int, salt: bytes) -> _Session:
        return _Session(ReplayWindow(self.window), self.keys[key_id], salt, self.purpose)

    def prefix_refusal(self, view, size: int) -> str | None:
        """Why :meth:`open` would refuse a datagram from its first bytes alone (too short,
        not our magic or version, a key id we lack), read in place from a receive buffer
        without allocating; None when only the full check can tell."""
        if size < OVERHEAD:
            return "short"
        if view[0] != MAGIC[0] or view[1] != MAGIC[1]:
            return "bad_magic"
        if view[2] != VERSION:
            return "bad_version"
        if (view[4] << 8 | view[5]) not in self.keys:
            return "unknown_key"
        return None

    def open(self, datagram: bytes) -> tuple[bytes | None, str | None]:
        if len(datagram) < OVERHEAD:
            return None, "short"
        magic, version, flags, key_id, salt, sent_ms, counter = HEADER.unpack_from(datagram)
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
        slot = (key_id, salt)
        session = self._sessions.get(slot)
        if session is not None:
            reason = session.window.check(counter)
            if reason:
                return None, reason
        candidate = session or self._new_session(key_id, salt)
        header = datagram[: HEADER.size]
        body = datagram[HEADER.size:]
        if encrypted:
            from cryptography.exceptions import InvalidTag

            try:
                payload = candidate.aead.decrypt(nonce_of(counter), body, header)
            except InvalidTag:
                return None, "forged"
        else:
            payload, tag = body[:-TAG_BYTES], body[-TAG_BYTES:]
            want = hmac.new(candidate.mac_key, header + payload, hashlib.sha256).digest()
            if not hmac.compare_digest(tag, want[:TAG_BYTES]):
                return None, "forged"
        # Authentic from here on: the sealed time and the restored floor are trustworthy.
        now = self.clock()
        if self.max_skew_s and abs(sent_ms / 1000.0 - now) > self.max_skew_s:
            return None, "stale"
        if sent_ms <= candidate.floor_ms:
            return None, "before_restart"
        # Only authentic datagrams create or advance sessions, so forgeries cannot evict them.
        if session is None:
            session = self._sessions[slot] = candidate
            self.new_sessions += 1
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        else:
            self._sessions.move_to_end(slot)
        session.window.record(counter)
        session.sent_ms = max(session.sent_ms, sent_ms)
        session.seen = now
        return payload, None

    # -- surviving a restart -------------------------------------------------------------------

    def export_state(self) -> list[dict]:
        """The session table as JSON-able records (oldest first)."""
        return [{"key_id": key_id, "salt": salt.hex(), "highest": s.window.highest,
                 "sent_ms": s.sent_ms, "seen": round(s.seen, 3)}
                for (key_id, salt), s in self._sessions.items()]

    def restore_state(self, records: list[dict], guard_ms: int = 0) -> int:
        """Take over a previous run's table: each session refuses counters up to the highest
        it had accepted, and (``guard_ms`` > 0, after a crash) anything sealed up to
        ``guard_ms`` after the latest time it had accepted, since the counters it accepted
        after its last save are unknown.  Sessions too old for the clock check to let any of
        their datagrams in are dropped.  Returns how many were restored."""
        now = self.clock()
        horizon = 2 * self.max_skew_s + 60.0 if self.max_skew_s else None
        restored = 0
        for record in records[-self.max_sessions:]:
            try:
                key_id, salt = int(record["key_id"]), bytes.fromhex(record["salt"])
                highest, sent_ms = int(record["highest"]), int(record["sent_ms"])
                seen = float(record["seen"])
            except (KeyError, TypeError, ValueError):
                continue
            if key_id not in self.keys or len(salt) != SALT_BYTES or highest < -1:
                continue
            if horizon is not None and now - seen > horizon:
                continue
            session = self._new_session(key_id, salt)
            session.window.highest = highest
            session.window.bits = (1 << self.window) - 1  # everything up to it: seen
            session.sent_ms, session.seen = sent_ms, seen
            session.floor_ms = sent_ms + guard_ms if guard_ms else -1
            self._sessions[(key_id, salt)] = session
            restored += 1
        return restored
