"""The live view without a browser: [view] settings, the loss meter against a second count, the
decoder's keyframe marks, and the server's protocol and refusals through a real WebSocket."""

from __future__ import annotations

import json
import re
import socket
import struct
import time

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from gateway.config import ConfigError, parse_decoder_config
from gateway.daemon.decoder import DecoderService
from gateway.daemon.systemd import Notifier
from gateway.formats import read_bvh, write_bvh
from gateway.formats.events import parse_event
from gateway.outputs import view as view_module
from gateway.outputs.view import skeleton_unit_cm
from gateway.outputs.viewstats import LossMeter
from gateway.skeleton.kinematics import forward_kinematics
from gateway.stream.compact import MARK_INTERPOLATED, MARK_RECEIVED
from gateway.stream.decoder import StreamDecoder
from gateway.stream.encoder import StreamEncoder
from gateway.stream.params import StreamParams

TOKEN = "correct-horse-battery-staple"
LOCAL = {"network": {"listen": "127.0.0.1:0"}}


@pytest.fixture
def motion(fixtures):
    return read_bvh(fixtures / "10_01_makehuman19.bvh").slice(0, 90)


def datagrams_of(motion, stream_id, method="v2"):
    encoder = StreamEncoder(motion.skeleton, motion.fps, StreamParams(method=method), stream_id)
    out = [d for row in motion.channels for d in encoder.push(row)]
    return out + encoder.flush()


# ------------------------------------------------------------------ settings

def test_view_settings_default_to_loopback_and_refuse_an_open_address_without_a_token():
    view = parse_decoder_config(LOCAL).view
    assert (view.enabled, view.listen, view.token) == (False, "127.0.0.1:8870", "")
    with pytest.raises(ConfigError, match=r"\[view\] listen = '0.0.0.0:8870'.*token"):
        parse_decoder_config({**LOCAL, "view": {"enabled": True, "listen": "0.0.0.0:8870"}})
    with pytest.raises(ConfigError, match="token"):
        parse_decoder_config({**LOCAL, "view": {"enabled": True, "listen": "[::]:8870",
                                                "token": "short"}})
    ok = parse_decoder_config({**LOCAL, "view": {"enabled": True, "listen": "0.0.0.0:8870",
                                        "token": TOKEN}})
    assert ok.view.token == TOKEN
    with pytest.raises(ConfigError, match=r"\[view\] unknown key 'fps'"):
        parse_decoder_config({**LOCAL, "view": {"fps": 30}})
    with pytest.raises(ConfigError, match=r"\[view\] events_listen = '0.0.0.0:9999'.*sealed"):
        parse_decoder_config({**LOCAL, "view": {"events_listen": "0.0.0.0:9999"}})
    with pytest.raises(ConfigError, match=r"\[view\] max_clients = 0"):
        parse_decoder_config({**LOCAL, "view": {"max_clients": 0}})


# ------------------------------------------------------------------ the loss meter

def runs_of(lost: np.ndarray) -> int:
    """Bursts counted a second way: rising edges of the loss indicator."""
    edges = np.diff(np.concatenate([[0], lost.astype(np.int8)]))
    return int(np.count_nonzero(edges == 1))


@pytest.mark.parametrize("per_slot", [1, 5])
def test_loss_meter_matches_a_direct_count_of_the_dropped_datagrams(per_slot):
    rng = np.random.default_rng(per_slot)
    slots = 3000
    # Gilbert-like bursts: the same trace a relay would apply, in send order
    lost = np.zeros(slots * per_slot, dtype=bool)
    state = False
    for i in range(len(lost)):
        state = rng.random() < (0.85 if state else 0.06)
        lost[i] = state
    lost[per_slot - 1] = False  # the first slot shows how many packets a slot holds
    sent = np.flatnonzero(~lost)
    kept = [(i // per_slot, i % per_slot) for i in sent]
    # arrivals reordered by up to 3 slots' worth of datagrams, as a network may
    order = sent + rng.integers(0, 3 * per_slot, len(kept))
    meter = LossMeter()
    for k in np.argsort(order, kind="stable"):
        meter.seen(*kept[k])
    meter.flush()
    last_kept = kept[-1][0] * per_slot + per_slot  # slots after the last one seen: unjudged
    judged = lost[:last_kept]
    assert meter.lost == int(judged.sum())
    assert meter.received == len(kept)
    assert meter.bursts == runs_of(judged)
    assert meter.loss_rate == pytest.approx(judged.mean())
    assert 0.25 < meter.loss_rate < 0.45 and meter.mean_burst > 3


def test_loss_meter_restarts_on_a_forged_jump_instead_of_counting_it_lost():
    meter = LossMeter()
    for slot in range(100):
        meter.seen(slot, 0)
    meter.seen(10_000_000, 0)
    meter.seen(10_000_001, 0)
    assert meter.lost == 0 and meter.restarts == 1 and len(meter.pending) <= 2


# ------------------------------------------------------------------ the decoder's marks

def test_joint_marks_are_the_worst_of_each_joints_channels_or_its_parents(motion, fixtures):
    for skeleton in (motion.skeleton, read_bvh(fixtures / "12_03.bvh").skeleton):
        marks_of = view_module.joint_marks(skeleton)
        rng = np.random.default_rng(5)
        channels = sum(len(j.channels) for j in skeleton.joints)
        for _ in range(20):
            marks = rng.choice([0, 0, 0, 1, 2], channels).astype(np.uint8)
            expected, at = [], 0  # a joint at a time, in file order
            for j, joint in enumerate(skeleton.joints):
                n = len(joint.channels)
                expected.append(int(marks[at:at + n].max()) if n else
                                expected[int(skeleton.parents[j])])
                at += n
            assert marks_of(marks).tolist() == expected
        assert not marks_of(np.zeros(channels + 1, np.uint8)).any()  # a wrong length: none


@pytest.mark.parametrize("method", ["v2", "ildpc", "v3"])
def test_marks_say_which_keyframes_were_received_repaired_or_interpolated(motion, method):
    datagrams = datagrams_of(motion, 9, method)
    clean = StreamDecoder()
    for d in datagrams:
        clean.feed(d, now=0.0)
    clean.finish()
    assert all(not m.any() for m in clean.ready_marks)

    rng = np.random.default_rng(3)
    decoder = StreamDecoder()
    marks, frames = [], []
    for d in datagrams:
        if rng.random() < 0.35 and d[3] in (1, 4):  # drop keyframe data only
            continue
        decoder.feed(d, now=0.0)
        frames += decoder.pop_ready()
        marks += decoder.ready_marks
    frames += decoder.finish()
    marks += decoder.ready_marks
    assert len(marks) == len(frames) == motion.frames
    marks = np.array(marks)
    assert marks.shape == (motion.frames, motion.skeleton.num_channels)
    assert marks.max() <= MARK_INTERPOLATED and (marks != MARK_RECEIVED).any()
    if method != "ildpc":  # one mark per channel: the counters count the same cells
        assert np.count_nonzero(marks) == decoder.counters["lost"]
        assert np.count_nonzero(marks == MARK_INTERPOLATED) == decoder.counters["interpolated"]


def test_send_origin_dates_frames_by_their_arrival(motion):
    decoder = StreamDecoder()
    fps = motion.fps
    encoder = StreamEncoder(motion.skeleton, fps, StreamParams(), 4)
    rng = np.random.default_rng(0)
    for n, row in enumerate(motion.channels):  # frame n sent at 100 + n/fps, 3-8 ms in transit
        for d in encoder.push(row):
            decoder.feed(d, now=100.0 + n / fps + rng.uniform(0.003, 0.008))
    for d in encoder.flush():  # the end: slots ahead of their time, at once
        decoder.feed(d, now=100.0 + motion.frames / fps + 0.003)
    assert decoder.ended
    assert 100.003 <= decoder.send_origin <= 100.0035


# ------------------------------------------------------------------ events

def test_event_datagrams_are_checked_field_by_field():
    good = parse_event(json.dumps({"event": "gait_match", "subject": "S07", "score": 2,
                                   "score_kind": "llr", "time": 4.5, "stream": "00000005",
                                   "cycles": [2, 2], "extra": "dropped"}).encode())
    assert good == {"event": "gait_match", "subject": "S07", "score": 2.0,
                    "score_kind": "llr", "time": 4.5, "stream": 5, "cycles": [2, 2]}
    for bad in (b"not json", b"[1]", json.dumps({"event": "reboot"}).encode(),
                json.dumps({"event": "gait_match", "subject": 7}).encode(),
                json.dumps({"event": "gait_match", "score": 1.0}).encode(),
                b'{"event": "gait_match", "subject": "x", "score": NaN}',
                json.dumps({"event": "gait_match", "subject": "x" * 5000}).encode(),
                json.dumps({"event": "gait_match", "subject": "x", "stream": 5}).encode(),
                json.dumps({"event": "gait_match", "subject": "x", "stream": "5"}).encode()):
        assert parse_event(bad) is None, bad



def test_a_gateways_gait_match_record_is_what_the_view_accepts():
    """The gateway's own record (its tap's ``event_record``), not a hand-written one: the
    stream named in 8 hex digits reaches the page as its number."""
    from gateway.daemon.events import event_record
    from gateway.gait.watch import MatchEvent

    record = event_record(MatchEvent("S07", 3.5, 12.25, (2, 2), "llr").as_dict(), 0x5EED)
    shown = parse_event(json.dumps(record).encode())
    assert shown is not None and shown["stream"] == 0x5EED and shown["subject"] == "S07"


# ------------------------------------------------------------------ the server

def view_service(tmp_path, **view):
    config = parse_decoder_config({
        "network": {"listen": "127.0.0.1:0"},
        "sessions": {"output_dir": str(tmp_path)},
        "view": {"enabled": True, "listen": "127.0.0.1:0", "events_listen": "127.0.0.1:0",
                 **view}})
    return DecoderService(config, Notifier(""))


@pytest.fixture
def served(tmp_path):
    services = []

    def make(**view):
        service = view_service(tmp_path, **view)
        services.append(service)
        live = service.outputs.outputs[0]
        return service, live, f"ws://127.0.0.1:{live.address[1]}/ws"

    yield make
    for service in services:
        service.outputs.close()
        service.receiver.close()


def receive_json(ws, kind, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        message = ws.recv(timeout=max(0.01, end - time.monotonic()))
        if isinstance(message, str):
            parsed = json.loads(message)
            if parsed["type"] == kind:
                return parsed
    raise AssertionError(f"no {kind} message")


def receive_binary(ws, kind, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        message = ws.recv(timeout=max(0.01, end - time.monotonic()))
        if isinstance(message, bytes) and message[0] == kind:
            return message
    raise AssertionError(f"no binary message of kind {kind}")


def test_page_and_vendored_three_are_served_from_the_decoder(served):
    import urllib.request

    _, live, _ = served()
    base = f"http://127.0.0.1:{live.address[1]}"
    page = urllib.request.urlopen(base + "/").read().decode()
    assert "view.js" in page and "importmap" in page and "http" not in page.split("<body")[0] \
        .replace("http-equiv", "")
    three = urllib.request.urlopen(base + "/vendor/three/three.bundle.min.js").read()
    assert b"SPDX-License-Identifier: MIT" in three[:300]
    # every name the page takes from three is in the bundle's export list
    exports = urllib.request.urlopen(base + "/vendor/three/exports.js").read().decode()
    script = urllib.request.urlopen(base + "/view.js").read().decode()
    used = set(re.findall(r"THREE\.(\w+)", script)) | {"OrbitControls"}
    assert used <= set(re.findall(r"\b([A-Z]\w+)\b", exports)), used
    with pytest.raises(urllib.error.HTTPError, match="404"):
        urllib.request.urlopen(base + "/../decoder.toml")
    assert live.refused["not_found"] == 1
    # a reload revalidates: the same entity tag gets 304 and no body, another one the file
    response = urllib.request.urlopen(base + "/vendor/three/three.bundle.min.js")
    etag = response.headers["ETag"]
    assert etag.startswith('"') and response.read() == three
    again = urllib.request.Request(base + "/vendor/three/three.bundle.min.js",
                                   headers={"If-None-Match": etag})
    with pytest.raises(urllib.error.HTTPError, match="304") as not_modified:
        urllib.request.urlopen(again)
    assert not_modified.value.read() == b""
    other = urllib.request.Request(base + "/vendor/three/three.bundle.min.js",
                                   headers={"If-None-Match": '"0123"'})
    assert urllib.request.urlopen(other).read() == three


def test_decoded_frames_reach_the_browser_with_what_its_kinematics_needs(served, motion):
    service, live, url = served()
    with connect(url) as ws:
        hello = receive_json(ws, "hello")
        assert hello["protocol"] == 2 and hello["units"] == "cm"
        # max_fps 30 in messages 5 a second: 6 frames a stream and message at most
        assert hello["message_interval_s"] == 0.2 and hello["frames_per_message"] == 6
        for d in datagrams_of(motion, 0x51):
            service.feed(d, now=time.monotonic(), peer=("127.0.0.9", 4000))
            service.service_sessions(time.monotonic())
        skeleton = receive_json(ws, "skeleton")
        pose = receive_binary(ws, view_module.POSE)
        later = receive_binary(ws, view_module.POSE)  # the playout carries on where it was
    assert skeleton["stream"] == 0x51 and skeleton["joints"] == motion.skeleton.names
    assert skeleton["channels"] == [list(j.channels) for j in motion.skeleton.joints]
    assert np.allclose(skeleton["offsets"], motion.skeleton.offsets, atol=1e-6)
    assert skeleton["unit_cm"] == skeleton_unit_cm(motion.skeleton)
    records, at = [], 0
    while at < len(pose):  # one stream: its records in frame order, each 4-byte padded
        kind, version, joints, stream, frame, delay, channels, _ = struct.unpack_from(
            "<BBHIIfHH", pose, at)
        assert (kind, version, joints, stream) == (1, 2, len(motion.skeleton), 0x51)
        assert channels == motion.skeleton.num_channels
        records.append((frame, delay, at))
        at += 20 + 4 * channels + joints + (-joints % 4)
    assert at == len(pose) and 1 <= len(records) <= 6
    frames = [r[0] for r in records]
    assert frames == list(range(frames[0], frames[0] + len(frames)))
    assert struct.unpack_from("<I", later, 8)[0] == frames[-1] + 1  # the next frame, next
    for frame, _delay, at in records:
        decoded = np.frombuffer(pose, "<f4", channels, at + 20).astype(np.float64)
        # the reference: the clip's frame through the scipy (non-fast) kinematics; v2
        # quantises angles to 360/65536°, so the joints are within 0.1 cm of it
        expected = forward_kinematics(motion.skeleton, motion.channels[frame:frame + 1])[0]
        got = forward_kinematics(motion.skeleton, decoded[None])[0]
        assert np.abs(got - expected).max() * skeleton_unit_cm(motion.skeleton) < 0.1
        assert np.frombuffer(pose, np.uint8, joints, at + 20 + 4 * channels).max() == 0
    state = live.streams[0x51]
    assert state.source == "127.0.0.9:4000" and state.method == "v2"


def test_a_finished_session_is_listed_and_sent_for_playback(served, motion):
    service, live, url = served()
    for d in datagrams_of(motion, 0x52):
        service.feed(d, now=time.monotonic())
    service.service_sessions(time.monotonic())
    assert service.completed
    bvh = service.completed[0]
    with connect(url) as ws:
        receive_json(ws, "hello")
        deadline = time.monotonic() + 5
        files = []
        while not files and time.monotonic() < deadline:
            files = receive_json(ws, "sessions")["files"]
        assert [f["bvh"] for f in files] == [bvh.name]
        assert files[0]["summary"]["frames"] == motion.frames
        ws.send(json.dumps({"type": "play", "file": bvh.name, "id": 7}))
        header = receive_json(ws, "clip")
        data = receive_binary(ws, view_module.CLIP)
    assert header["frames"] == motion.frames and header["id"] == 7
    kind, _, joints, request, frames, fps = struct.unpack_from("<BBHIIf", data)
    assert (request, frames, joints) == (7, motion.frames, len(motion.skeleton))
    assert fps == pytest.approx(motion.fps)
    clip = np.frombuffer(data, "<f4", frames * joints * 3, 16).reshape(frames, joints, 3)
    expected = forward_kinematics(read_bvh(bvh)) * skeleton_unit_cm(motion.skeleton)
    assert np.abs(clip - expected).max() < 1e-3


def test_bad_messages_wrong_tokens_and_extra_clients_are_refused_and_counted(served, motion):
    service, live, url = served(token=TOKEN, max_clients=2)
    for wrong in ("", "?token=nope", f"?token={TOKEN}x"):
        with pytest.raises(InvalidStatus, match="403"):
            connect(url + wrong).close()
    assert live.refused["token"] == 3
    with connect(f"{url}?token={TOKEN}") as first, connect(f"{url}?token={TOKEN}") as second:
        with pytest.raises(InvalidStatus, match="503"):
            connect(f"{url}?token={TOKEN}").close()
        assert live.refused["clients"] == 1
        receive_json(first, "hello")
        for bad in ("{not json", "[]", json.dumps({"type": "shutdown"}), b"\x00\x01",
                    json.dumps({"type": "play", "file": "../../etc/passwd", "id": 1})):
            first.send(bad)
            error = receive_json(first, "error")
            assert error["reason"] in ("malformed", "play")
        assert live.refused["malformed"] == 4 and live.refused["play"] == 1
        first.send("x" * (view_module.MAX_MESSAGE_BYTES + 1))  # over the size limit: closed
        with pytest.raises(ConnectionClosed):
            for _ in range(100):
                first.recv(timeout=5)
        # the other browser and the decoder carry on
        for d in datagrams_of(motion, 0x53):
            service.feed(d, now=time.monotonic())
            service.service_sessions(time.monotonic())
        assert receive_json(second, "skeleton")["stream"] == 0x53
        receive_binary(second, view_module.POSE)
    assert service.completed


def closed_code(ws, timeout=5.0) -> int:
    """Read until the server closes ``ws``; the close code it sent."""
    end = time.monotonic() + timeout
    try:
        while time.monotonic() < end:
            ws.recv(timeout=max(0.01, end - time.monotonic()))
    except ConnectionClosed as closed:
        return closed.rcvd.code if closed.rcvd else -1
    raise AssertionError("not closed")


def test_a_bad_tab_id_is_refused_and_a_tabs_new_page_replaces_its_old_one(served):
    _, live, url = served(max_clients=2)
    for bad in ("xyz", "0123456789ABCDEF", "0" * 17, "0123456789abcdef&tab=0123456789abcdef",
                "0123456789abcde%00"):
        with pytest.raises(InvalidStatus, match="400"):
            connect(f"{url}?tab={bad}").close()
    assert live.refused["tab"] == 5 and not live.clients
    tab_a, tab_b = "0123456789abcdef", "fedcba9876543210"
    with connect(f"{url}?tab={tab_a}") as a, connect(f"{url}?tab={tab_b}") as b:
        receive_json(b, "hello")
        with pytest.raises(InvalidStatus, match="503"):  # another tab counts
            connect(f"{url}?tab=00000000000000aa").close()
        with pytest.raises(InvalidStatus, match="503"):  # so does a page naming none
            connect(url).close()
        assert live.refused["clients"] == 2
        # tab a reloaded: its new page is let in, its old connection closed and counted
        with connect(f"{url}?tab={tab_a}") as again:
            receive_json(again, "hello")
            assert closed_code(a) == view_module.CLOSE_REPLACED
            assert live.served["replaced"] == 1 and len(live.clients) == 2
            assert live.counters()["served_replaced"] == 1
        receive_json(b, "stats", timeout=3)  # the other tab's page is untouched
    assert live.refused["clients"] == 2 and live.refused["tab"] == 5


def test_a_flood_of_messages_is_rate_limited(served):
    _, live, url = served()
    with connect(url) as ws:
        receive_json(ws, "hello")
        for _ in range(view_module.MESSAGE_BURST + 10):
            ws.send(json.dumps({"type": "ping"}))
        errors = 0
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and errors < 5:
            message = ws.recv(timeout=3)
            if isinstance(message, str) and json.loads(message)["type"] == "error":
                errors += 1
    assert live.refused["rate"] >= 5


def test_a_browser_that_stops_reading_is_dropped(served, motion, monkeypatch, tmp_path):
    monkeypatch.setattr(view_module, "SEND_TIMEOUT_S", 0.5)
    name = "stream-00000054-20261224T120000.bvh"  # a long session: 1.3 MB to send per play
    long = motion.with_channels(np.tile(motion.channels, (60, 1)))
    write_bvh(long, tmp_path / name)
    service, live, url = served()
    port = live.address[1]
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(("127.0.0.1", port))
    stalled.sendall(b"GET /ws HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                    b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                    b"Sec-WebSocket-Version: 13\r\n\r\n")
    assert b"101" in stalled.recv(12)
    for k in range(12):  # clips it never reads (masked client frames, as a browser sends)
        payload = json.dumps({"type": "play", "file": name, "id": k}).encode()
        try:
            stalled.sendall(bytes([0x81, 0x80 | len(payload)]) + b"\0\0\0\0" + payload)
        except OSError:  # dropped already
            break
        time.sleep(0.12)
    deadline = time.monotonic() + 10
    while live.clients and time.monotonic() < deadline:
        time.sleep(0.05)
    stalled.close()
    assert not live.clients and live.refused["slow"] >= 1
    with connect(url) as ws:  # the view still serves
        receive_json(ws, "hello")


def test_the_gateway_sends_clip_store_events_the_view_accepts(tmp_path, motion):
    from gateway.config import ClipSettings
    from gateway.daemon.clips import ClipTap

    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.settimeout(10)
    settings = ClipSettings(enabled=True, directory=str(tmp_path / "clips"), segment_s=1.0,
                            events_to=f"127.0.0.1:{listener.getsockname()[1]}")
    tap = ClipTap(settings, motion.skeleton, motion.fps, None, 0x77)
    try:
        for row in motion.channels[:45]:  # one 30-frame segment, then a part
            tap.push(row)
        record = parse_event(listener.recv(4096))
    finally:
        tap.close()
        listener.close()
    stored = sorted(p.name for p in (tmp_path / "clips").glob("*.mgc"))
    assert record["event"] == "clip_stored" and record["stream"] == 0x77
    assert record["clip"] == stored[0] and record["frames"] == 30
    assert record["bytes"] == (tmp_path / "clips" / stored[0]).stat().st_size


def test_with_a_key_only_sealed_events_are_shown(tmp_path):
    from gateway.auth import generate_key
    from gateway.config import ViewSettings
    from gateway.outputs.view import LiveView
    from gateway.stream.authlink import LinkSealer

    key = generate_key(3)
    live = LiveView(ViewSettings(enabled=True, listen="127.0.0.1:0",
                                 events_listen="127.0.0.1:0"), tmp_path, key)
    try:
        record = {"event": "gait_match", "subject": "S01", "score": 1.5, "time": 2.0}
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(json.dumps(record).encode(), live.events_address)  # clear: refused
            sealed = LinkSealer(key, True, "events").seal([json.dumps(record).encode()])[0]
            s.sendto(sealed, live.events_address)
            s.sendto(sealed, live.events_address)  # replayed: refused
            wrong = LinkSealer(key, True, "stream").seal([json.dumps(record).encode()])[0]
            s.sendto(wrong, live.events_address)  # sealed for another purpose: refused
        deadline = time.monotonic() + 5
        while live.refused["events"] < 3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert live.refused["events"] == 3
        assert [e["subject"] for e in live.recent_events] == ["S01"]
    finally:
        live.close()
