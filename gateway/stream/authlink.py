"""The authenticated link between transport and codec: seal what a gateway sends, open what a
decoder receives, and say once per source address per interval why datagrams were refused.

The envelope (``gateway.auth``) adds ``auth.OVERHEAD`` bytes, so a stream sent over an
authenticated link is encoded with :func:`stream_max_payload` and its datagrams stay within
the same UDP budget (512 bytes) as an unauthenticated one.
"""

from __future__ import annotations

import logging
from collections import Counter, OrderedDict

from gateway import auth
from gateway.errors import GatewayError
from gateway.stream import packet

#: The UDP payload budget of every datagram on the link.
DATAGRAM_LIMIT = 512
#: Seconds between two lines about the same source address.
LOG_INTERVAL_S = 10.0
#: Source addresses remembered for rate limiting; a flood of spoofed ones evicts the oldest.
MAX_SOURCES = 1024

#: What each refusal means to the person reading the log.
HINTS = {
    "unknown_key": "a key id we do not have: that sender uses another key file",
    "forged": "failed authentication: a wrong key with our key id, corruption or forgery",
    "unauthenticated": "plain stream datagrams: that gateway has no [auth] key_file",
    "wrong_mode": "sealed without encryption while we require it (or the reverse): "
                  "set the same [auth] encrypt on both ends",
    "replayed": "datagrams seen before (replayed or duplicated on the path)",
    "too_old": "counters older than the replay window",
    "bad_magic": "not our envelope",
    "bad_version": "an envelope version we do not speak",
    "short": "shorter than the envelope",
}


def stream_max_payload(authenticated: bool, datagram_limit: int = DATAGRAM_LIMIT) -> int:
    """The ``max_payload`` a stream may use so its datagrams, sealed or not, fit the budget."""
    return datagram_limit - auth.OVERHEAD if authenticated else datagram_limit


def load_key(key_file: str) -> auth.Key | None:
    """The key of ``[auth] key_file`` (None when empty), refusing a file others can read."""
    if not key_file:
        return None
    try:
        return auth.read_key_file(key_file)
    except auth.KeyFileError as exc:
        raise auth.KeyFileError(f"[auth] key_file: {exc}") from None


class LinkSealer:
    """Gateway side: every datagram leaves sealed under the pre-shared key."""

    def __init__(self, key: auth.Key, encrypt: bool = True) -> None:
        self._sealer = auth.Sealer(key, encrypt=encrypt)

    @property
    def session(self) -> int:
        return self._sealer.session

    def seal(self, datagrams: list[bytes]) -> list[bytes]:
        out = [self._sealer.seal(d) for d in datagrams]
        for d in out:
            if len(d) > DATAGRAM_LIMIT:
                raise GatewayError(f"a sealed datagram of {len(d)} bytes exceeds {DATAGRAM_LIMIT}:"
                                   " encode the stream with authlink.stream_max_payload(True)")
        return out


class FailureLog:
    """One log line per source address per interval, with the counts by reason since the last."""

    def __init__(self, logger: logging.Logger, interval_s: float = LOG_INTERVAL_S,
                 max_sources: int = MAX_SOURCES) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self.max_sources = max_sources
        self.lines = 0
        # address -> (time of its last line, refusals not yet reported)
        self._sources: OrderedDict[object, tuple[float, Counter]] = OrderedDict()

    def note(self, address: object, reason: str, now: float) -> None:
        entry = self._sources.get(address)
        if entry is None:
            while len(self._sources) >= self.max_sources:
                self._sources.popitem(last=False)
            entry = self._sources[address] = (now - self.interval_s, Counter())
        else:
            self._sources.move_to_end(address)
        last, pending = entry
        pending[reason] += 1
        if now - last >= self.interval_s:
            self._line(address, pending)
            self._sources[address] = (now, Counter())

    def _line(self, address: object, pending: Counter) -> None:
        reason = pending.most_common(1)[0][0]
        counts = ", ".join(f"{k} {v}" for k, v in pending.most_common())
        self.logger.warning("datagrams from %s refused (%s): %s; at most one line per %g s",
                            _address_text(address), counts, HINTS.get(reason, reason),
                            self.interval_s)
        self.lines += 1


class LinkOpener:
    """Decoder side: verify, decrypt, de-duplicate; count and (rate-limited) log refusals."""

    def __init__(self, key: auth.Key, encrypt: bool = True, logger: logging.Logger | None = None,
                 log_interval_s: float = LOG_INTERVAL_S) -> None:
        # Strict: with encryption on, an HMAC-only datagram is refused (no silent downgrade).
        self._opener = auth.Opener(key, require_encryption=encrypt)
        self.failures = FailureLog(logger or logging.getLogger(__name__), log_interval_s)
        self.accepted = 0
        self.refused: Counter = Counter()

    def open(self, datagram: bytes, address: object, now: float) -> bytes | None:
        """The stream datagram inside, or ``None`` (counted under its reason) when refused."""
        payload, reason = self._opener.open(datagram)
        if payload is not None:
            self.accepted += 1
            return payload
        if reason == "bad_magic" and packet.peek_stream_id(datagram) is not None:
            reason = "unauthenticated"
        self.refused[reason] += 1
        self.failures.note(address, reason, now)
        return None

    def counters(self) -> dict[str, int]:
        return {"auth_accepted": self.accepted,
                **{f"auth_{k}": v for k, v in sorted(self.refused.items())}}


def _address_text(address: object) -> str:
    if isinstance(address, tuple) and len(address) >= 2:
        host = f"[{address[0]}]" if ":" in str(address[0]) else str(address[0])
        return f"{host}:{address[1]}"
    return str(address)
