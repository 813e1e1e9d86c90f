"""Gateway events (gait matches, clip-store events) as JSON datagrams to an ``events_to``
address: each names its stream in the one notation (8 hex digits), is sealed under ``[auth]``
(biometric data never goes out in clear beyond loopback) after padding to a fixed bucket,
and a send that fails costs one journal line, never the stream."""

from __future__ import annotations

import json
import logging
import threading

from gateway.daemon.codec import stream_id_text
from gateway.errors import GatewayError
from gateway.formats.events import MAX_EVENT_BYTES
from gateway.stream.authlink import LinkSealer
from gateway.stream.transport import UdpSender

log = logging.getLogger("gateway.events")

#: A sealed event's record is padded with JSON white space (which every reader's JSON parser
#: skips) to a multiple of this, so that the datagram's length does not tell the subject id's:
#: a gait match with the longest id (64 characters) and the longest score, time and cycles is
#: 255 B, so every match seals to the same length.
EVENT_BUCKET_BYTES = 256


def pad_event(payload: bytes) -> bytes:
    """``payload`` (a JSON record) with trailing spaces up to the next bucket, never past the
    largest record a reader accepts (:data:`~gateway.formats.events.MAX_EVENT_BYTES`): one
    whose bucket would be is left as it is (adds at most ``EVENT_BUCKET_BYTES - 1``)."""
    size = -(-len(payload) // EVENT_BUCKET_BYTES) * EVENT_BUCKET_BYTES
    if size > MAX_EVENT_BYTES:
        return payload
    return payload.ljust(size, b" ")


def event_record(fields: dict, stream_id: int) -> dict:
    """``fields`` with the stream they came from, as events and logs name it."""
    return {**fields, "stream": stream_id_text(stream_id)}


class EventSender:
    """Sends event records to one address; safe from several threads (the clip store's
    worker and the live loop both send, and a sealer's counter must not be shared unlocked)."""

    def __init__(self, sender: UdpSender, sealer: LinkSealer | None, what: str) -> None:
        self._sender = sender
        self._sealer = sealer
        self._what = what
        self._lock = threading.Lock()

    @classmethod
    def open(cls, section: str, address: str, sealer: LinkSealer | None,
             what: str) -> EventSender | None:
        """None when ``address`` is empty, or (one error line) when it cannot be opened: the
        events then go to the journal only."""
        if not address:
            return None
        try:
            return cls(UdpSender(address), sealer, what)
        except OSError as exc:
            log.error("[%s] events_to = %s: %s; %s go to the journal only", section, address,
                      exc, what)
            return None

    def send(self, record: dict) -> None:
        datagrams = [json.dumps(record).encode()]
        try:
            with self._lock:
                if self._sealer is not None:
                    datagrams = self._sealer.seal([pad_event(d) for d in datagrams])
                self._sender.send(datagrams)
        except (GatewayError, OSError) as exc:
            log.error("%s not sent: %s", self._what, exc)

    def close(self) -> None:
        self._sender.close()
