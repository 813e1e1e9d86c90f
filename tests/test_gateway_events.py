"""The gateway's event datagrams under ``[auth]``: padded before sealing, so that a gait match's
length does not give away the subject id's, and read as before by the decoder's event reader
(the live view's ``events_listen``) and by ``mocap-gateway events``."""

from __future__ import annotations

import json
import subprocess
import sys
import time

from gateway import auth
from gateway.daemon.events import EVENT_BUCKET_BYTES, EventSender, event_record, pad_event
from gateway.formats.events import MAX_EVENT_BYTES, parse_event
from gateway.stream.authlink import LinkSealer
from gateway.stream.transport import UdpReceiver, UdpSender

KEY = auth.generate_key(5)
#: ids as the board makes them (a long press: ``walker-<UTC time>``), a short one, the longest
#: a gallery accepts (64 characters)
SUBJECTS = ("08", "walker-20261224T142000Z", "s" * 64)


def match(subject: str) -> dict:
    return event_record({"event": "gait_match", "subject": subject, "score": 3.217519,
                         "score_kind": "llr", "time": 12.533333, "cycles": [4, 5],
                         "low_confidence": False}, 0x1234ABCD)


def test_sealed_matches_of_different_subject_ids_are_one_length_and_still_read():
    records = [match(s) for s in SUBJECTS]
    # unpadded, the envelope shows the id's length to the byte (the README's 208 B and 229 B)
    bare = [len(LinkSealer(KEY, purpose="events").seal([json.dumps(r).encode()])[0])
            for r in records]
    assert [b - bare[0] for b in bare] == [len(s) - 2 for s in SUBJECTS]
    receiver = UdpReceiver("127.0.0.1:0")
    sender = EventSender(UdpSender(f"127.0.0.1:{receiver.address[1]}"),
                         LinkSealer(KEY, purpose="events"), "match events")
    try:
        for record in records:
            sender.send(record)
        sealed = [d for d, _ in receiver.receive(2.0)]
    finally:
        sender.close()
        receiver.close()
    assert [len(d) for d in sealed] == [auth.OVERHEAD + EVENT_BUCKET_BYTES] * 3 == [310] * 3
    opener = auth.Opener(KEY, require_encryption=True, purpose="events")
    opened = [opener.open(d)[0] for d in sealed]
    assert [json.loads(p) for p in opened] == records  # `mocap-gateway events` reads it so
    assert [parse_event(p)["subject"] for p in opened] == list(SUBJECTS)  # the live view
    assert parse_event(opened[0])["stream"] == 0x1234ABCD


def test_the_decoders_live_view_shows_padded_sealed_matches(tmp_path):
    from gateway.config import ViewSettings
    from gateway.outputs.view import LiveView

    live = LiveView(ViewSettings(enabled=True, listen="127.0.0.1:0",
                                 events_listen="127.0.0.1:0"), tmp_path, KEY)
    host, port = live.events_address[:2]
    sender = EventSender(UdpSender(f"{host}:{port}"), LinkSealer(KEY, purpose="events"),
                         "match events")
    try:
        for subject in SUBJECTS:
            sender.send(match(subject))
        deadline = time.monotonic() + 5
        while len(live.recent_events) < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert [e["subject"] for e in live.recent_events] == list(SUBJECTS)
        assert live.refused["events"] == 0
    finally:
        sender.close()
        live.close()


def test_padding_is_white_space_to_the_bucket_and_bounded():
    assert pad_event(b"{}") == b"{}" + b" " * 254
    assert pad_event(b"x" * 256) == b"x" * 256
    assert len(pad_event(b"x" * 257)) == 512
    assert len(pad_event(b"x" * 2000)) == 2048
    assert pad_event(b"x" * 2049) == b"x" * 2049  # past what readers take: as it is


def test_padding_stops_at_the_largest_record_the_live_view_reads():
    """One limit for the writer and the reader: the README's 2048 bytes."""
    assert MAX_EVENT_BYTES == 2048
    rest = len(json.dumps(match("")).encode())  # the record less its subject id

    def record(size: int) -> bytes:
        return json.dumps(match("s" * (size - rest))).encode()

    fits = record(MAX_EVENT_BYTES - 3)
    assert len(pad_event(fits)) == MAX_EVENT_BYTES
    assert parse_event(pad_event(fits))["subject"].startswith("s")
    over = record(MAX_EVENT_BYTES + 1)
    assert pad_event(over) == over and len(over) == MAX_EVENT_BYTES + 1
    assert parse_event(over) is None


def test_the_gateway_sends_events_without_loading_the_live_view():
    code = ("import sys, gateway.daemon.gateway, gateway.daemon.events; "
            "print(sorted(m for m in sys.modules if m == 'gateway.outputs.view' "
            "or m.startswith('websockets')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "[]"


def test_clear_events_on_loopback_are_not_padded():
    receiver = UdpReceiver("127.0.0.1:0")
    sender = EventSender(UdpSender(f"127.0.0.1:{receiver.address[1]}"), None, "match events")
    try:
        sender.send(match("08"))
        got = [d for d, _ in receiver.receive(2.0)]
    finally:
        sender.close()
        receiver.close()
    assert got == [json.dumps(match("08")).encode()]
