"""The authenticated link between transport and codec: seal what a gateway sends, open what a
decoder receives, say once per source address per interval why datagrams were refused, and
keep the replay windows in a state file so a restart does not accept recorded traffic again.

The envelope (``gateway.auth``) adds ``auth.OVERHEAD`` bytes, so a stream sent over an
authenticated link is encoded with :func:`stream_max_payload` and its datagrams stay within
the same UDP budget (512 bytes) as an unauthenticated one.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import Counter, OrderedDict
from pathlib import Path

from gateway import auth
from gateway.errors import GatewayError
from gateway.fileio import write_atomic
from gateway.stream import packet

#: The UDP payload budget of every datagram on the link.
DATAGRAM_LIMIT = 512
#: Seconds between two lines about the same source address.
LOG_INTERVAL_S = 10.0
#: Source addresses remembered for rate limiting; a flood of spoofed ones evicts the oldest.
MAX_SOURCES = 1024
#: Seconds between two saves of the replay state while authentic datagrams arrive (a new
#: session is saved at once).
STATE_SAVE_INTERVAL_S = 1.0
#: After a crash (the state file not marked clean), a restored session refuses what was
#: sealed up to this long after its last saved sender time: the counters accepted between
#: that save and the crash are unknown.  One save interval, plus a service step and
#: reordering on the path.
CRASH_GUARD_S = STATE_SAVE_INTERVAL_S + 2.0
#: A replay state file larger than this is not ours (256 sessions take about 40 kB).
MAX_STATE_FILE_BYTES = 1 << 20
STATE_FORMAT = "mocap-gateway/replay-state"
#: Where a credential of the key file's name replaces the key file (systemd LoadCredential=).
CREDENTIALS_ENV = "CREDENTIALS_DIRECTORY"

#: What each refusal means to the person reading the log.
HINTS = {
    "unknown_key": "a key id we do not have: that sender uses another key file",
    "forged": "failed authentication: a wrong key with our key id, corruption or forgery",
    "unauthenticated": "plain stream datagrams: that gateway has no [auth] key_file",
    "wrong_mode": "sealed without encryption while we require it (or the reverse): "
                  "set the same [auth] encrypt on both ends",
    "replayed": "datagrams seen before (replayed or duplicated on the path)",
    "too_old": "counters older than the replay window",
    "stale": "sealed more than [auth] max_skew_s from our clock: old traffic replayed, or a "
             "sender whose clock is off (check NTP on both ends)",
    "before_restart": "sealed before this decoder restarted after a crash: replays of traffic "
                      "it may already have accepted",
    "bad_magic": "not our envelope",
    "bad_version": "an envelope version we do not speak",
    "short": "shorter than the envelope",
}


def stream_max_payload(authenticated: bool, datagram_limit: int = DATAGRAM_LIMIT) -> int:
    """The ``max_payload`` a stream may use so its datagrams, sealed or not, fit the budget."""
    return datagram_limit - auth.OVERHEAD if authenticated else datagram_limit


def key_path(key_file: str, environ: dict | None = None) -> Path:
    """Where ``[auth] key_file`` is read from.  The rule for services: when systemd passes
    credentials (``$CREDENTIALS_DIRECTORY``, from ``LoadCredential=link.key:...``) and one
    has the key file's name, that copy is read, so a ``DynamicUser=`` service can read a
    key that stays root-only on disk."""
    environ = os.environ if environ is None else environ
    credentials = environ.get(CREDENTIALS_ENV, "")
    if credentials:
        candidate = Path(credentials) / Path(key_file).name
        if candidate.is_file():
            return candidate
    return Path(key_file)


def load_key(key_file: str) -> auth.Key | None:
    """The key of ``[auth] key_file`` (None when empty), refusing a file others can read."""
    if not key_file:
        return None
    try:
        return auth.read_key_file(key_path(key_file))
    except auth.KeyFileError as exc:
        raise auth.KeyFileError(f"[auth] key_file: {exc}") from None


class LinkSealer:
    """Gateway side: every datagram leaves sealed under the pre-shared key (``purpose``
    ``events`` for gait match events, which a stream opener never accepts)."""

    def __init__(self, key: auth.Key, encrypt: bool = True, purpose: str = "stream") -> None:
        self._sealer = auth.Sealer(key, encrypt=encrypt, purpose=purpose)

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
    """Decoder side: verify, decrypt, de-duplicate; count and (rate-limited) log refusals.

    With ``state_path`` the replay windows survive a restart: the session table is saved
    (atomically) when a session appears and at most every :data:`STATE_SAVE_INTERVAL_S`
    while datagrams arrive, marked clean by :meth:`close`, and restored at start (after a
    crash with the :data:`CRASH_GUARD_S` guard)."""

    def __init__(self, key: auth.Key, encrypt: bool = True, logger: logging.Logger | None = None,
                 log_interval_s: float = LOG_INTERVAL_S,
                 state_path: str | os.PathLike | None = None,
                 max_skew_s: float = auth.DEFAULT_MAX_SKEW_S, clock=time.time) -> None:
        # Strict: with encryption on, an HMAC-only datagram is refused (no silent downgrade).
        self._opener = auth.Opener(key, require_encryption=encrypt, max_skew_s=max_skew_s,
                                   clock=clock)
        self.log = logger or logging.getLogger(__name__)
        self.failures = FailureLog(self.log, log_interval_s)
        self.accepted = 0
        self.refused: Counter = Counter()
        self.state_path = Path(state_path) if state_path else None
        self.state_errors = 0
        self.restored = 0
        self._dirty = False
        self._saved_at = -float("inf")
        self._known_sessions = 0
        if self.state_path is not None:
            self._restore()

    def open(self, datagram: bytes, address: object, now: float) -> bytes | None:
        """The stream datagram inside, or ``None`` (counted under its reason) when refused."""
        payload, reason = self._opener.open(datagram)
        if payload is not None:
            self.accepted += 1
            if self.state_path is not None:
                self._dirty = True
                if self._opener.new_sessions != self._known_sessions:
                    self.save(now)  # a new session is on disk before we act on it further
            return payload
        if reason == "bad_magic" and packet.peek_stream_id(datagram) is not None:
            reason = "unauthenticated"
        self.refused[reason] += 1
        self.failures.note(address, reason, now)
        return None

    def screen(self, view, size: int, address: object) -> bool:
        """A receiver's early check (``UdpReceiver(screen=...)``): False, counted and noted
        like :meth:`open`'s refusals, for a datagram its first bytes already refuse."""
        reason = self._opener.prefix_refusal(view, size)
        if reason is None:
            return True
        if reason == "bad_magic" and packet.has_stream_prefix(view, size):
            reason = "unauthenticated"
        self.refused[reason] += 1
        self.failures.note(address, reason, time.monotonic())
        return False

    def counters(self) -> dict[str, int]:
        return {"auth_accepted": self.accepted,
                **{f"auth_{k}": v for k, v in sorted(self.refused.items())}}

    # -- the replay state ----------------------------------------------------------------------

    def maybe_save(self, now: float) -> None:
        """Save the replay state if it changed and the interval has passed (each step)."""
        if self._dirty and now - self._saved_at >= STATE_SAVE_INTERVAL_S:
            self.save(now)

    def save(self, now: float, clean: bool = False) -> bool:
        if self.state_path is None:
            return False
        doc = {"format": STATE_FORMAT, "version": 1, "clean": clean,
               "saved": round(self._opener.clock(), 3), "sessions": self._opener.export_state()}
        self._known_sessions = self._opener.new_sessions
        self._saved_at, self._dirty = now, False
        try:
            write_atomic(self.state_path, json.dumps(doc, separators=(",", ":")).encode(),
                         mode=0o600)
        except OSError as exc:
            self.state_errors += 1
            if self.state_errors == 1:
                self.log.error("cannot save the replay state %s (%s): a restart would accept "
                               "up to [auth] max_skew_s of recorded traffic again",
                               self.state_path, exc.strerror or exc)
            return False
        return True

    def close(self, now: float) -> None:
        """A clean shutdown: the saved counters are exact, no crash guard is needed."""
        self.save(now, clean=True)

    def _restore(self) -> None:
        path = self.state_path
        try:
            if path.stat().st_size > MAX_STATE_FILE_BYTES:
                raise ValueError(f"larger than {MAX_STATE_FILE_BYTES} bytes")
            doc = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(doc, dict) or doc.get("format") != STATE_FORMAT \
                    or not isinstance(doc.get("sessions"), list):
                raise ValueError("not a replay state file")
        except FileNotFoundError:
            return
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            self.log.error("%s: cannot restore the replay state (%s); starting without it: "
                           "traffic sealed in the last [auth] max_skew_s could be accepted again",
                           path, exc)
            return
        crashed = doc.get("clean") is not True
        guard_ms = int(CRASH_GUARD_S * 1000) if crashed else 0
        self.restored = self._opener.restore_state(doc["sessions"], guard_ms)
        self._known_sessions = self._opener.new_sessions
        if self.restored:
            self.log.info("replay state: %d sessions restored from %s%s", self.restored, path,
                          f" after a crash (their next {CRASH_GUARD_S:g} s of traffic refused)"
                          if crashed else "")
        # from now on a crash must not find a file saying "clean"
        if not crashed:
            self._dirty = True
            self.save(-float("inf"))


def _address_text(address: object) -> str:
    if isinstance(address, tuple) and len(address) >= 2:
        host = f"[{address[0]}]" if ":" in str(address[0]) else str(address[0])
        return f"{host}:{address[1]}"
    return str(address)
