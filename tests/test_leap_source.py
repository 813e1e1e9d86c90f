"""The Leap-style source against its fakes: a loopback WebSocket service and a pty serial
device replaying recordings through the real source code path."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gateway.formats import read_leap
from gateway.skeleton.hand import HandFitter
from gateway.sources import SourceError, SourceUnavailable, create_source
from gateway.sources.leap_fake import FakeLeapService, FakeSerialDevice, recording_lines

FAST = {"calibration_frames": 5, "backoff_initial": 0.02, "backoff_max": 0.1,
        "open_timeout": 2.0}


@pytest.fixture
def claps_path(fixtures):
    return fixtures / "leap_three_claps_short.json"


@pytest.fixture
def claps_lines(claps_path):
    return recording_lines(claps_path)


def _read_all(source, count, timeout=2.0):
    return [source.read(timeout=timeout) for _ in range(count)]


def test_websocket_handshake_and_frames_match_the_file_fit(claps_path, claps_lines):
    rec = read_leap(claps_path)
    with FakeLeapService(claps_lines, speed=4.0) as service:
        source = create_source("leap", url=service.url, **FAST)
        source.open()
        assert source.state == "open"
        frames = _read_all(source, rec.frames)
        source.close()
    assert service.received[:3] == [{"enableGestures": False}, {"background": True},
                                    {"focused": True}]
    expected, valid = HandFitter(source.model).fit(
        rec.present, rec.palm_position, rec.palm_normal, rec.palm_direction, rec.joints)
    np.testing.assert_allclose(np.stack([f.channels for f in frames]), expected, atol=1e-9)
    assert all(f.valid for f in frames) and valid.all()
    assert [f.timestamp for f in frames] == pytest.approx(rec.timestamps_us / 1e6)
    assert frames[0].info["hand_ids"] == {"left": 23, "right": 10}
    assert source.state == "closed"
    assert source.nominal_fps == pytest.approx(110.7, abs=1.0)  # measured while calibrating


def test_websocket_reconnects_after_the_service_restarts(claps_lines):
    service = FakeLeapService(claps_lines, loop=True).start()
    try:
        source = create_source("leap", url=service.url, **FAST)
        source.open()
        _read_all(source, 3)
        service.stop()
        with pytest.raises(SourceUnavailable, match="still reconnecting"):
            _read_all(source, 100, timeout=0.2)  # buffered frames drain, then the link drops
        assert source.state == "reconnecting"
        service.start()
        frame = source.read(timeout=3.0)
        assert frame.valid and source.state == "open"
        assert source.stats["reconnects"] == 1 and source.stats["link_losses"] == 1
        assert service.connections == 2
        assert source.skeleton.fingerprint() == source.model.skeleton.fingerprint()
        source.close()
    finally:
        service.stop()


def test_serial_reconnects_after_the_pty_closes_and_reopens(claps_lines, tmp_path):
    device = FakeSerialDevice(claps_lines, tmp_path / "ttyLEAP0", loop=True).plug()
    try:
        source = create_source("leap", transport="serial", port=str(device.path), **FAST)
        source.open()
        frames = _read_all(source, 5)
        assert all(f.valid for f in frames)
        device.unplug()
        with pytest.raises(SourceUnavailable, match="still reconnecting"):
            _read_all(source, 100, timeout=0.2)
        assert source.state == "reconnecting"
        device.plug()
        frame = source.read(timeout=3.0)
        assert frame.valid and source.state == "open"
        assert source.stats["reconnects"] == 1
        source.close()
    finally:
        device.unplug()


def _corrupt(claps_lines):
    """The recording with four malformed frames in between: missing field, NaN, wrong type,
    and a line that is not JSON."""
    lines = list(claps_lines)
    frame = json.loads(lines[6][1])
    missing = json.loads(lines[6][1])
    del missing["hands"][0]["palmNormal"]
    nan = json.loads(lines[6][1])
    nan["hands"][1]["palmPosition"][0] = float("nan")
    wrong = json.loads(lines[6][1])
    wrong["pointables"][3]["tipPosition"] = "up"
    stamp = frame["timestamp"]
    bad = [(stamp, json.dumps(missing)), (stamp, json.dumps(nan)), (stamp, json.dumps(wrong)),
           (stamp, '{"id": 5, "timestamp": ')]
    return lines[:7] + bad + lines[7:]


def test_malformed_frames_are_skipped_and_counted(claps_lines):
    lines = _corrupt(claps_lines)
    lines.insert(3, (None, json.dumps({"event": {"type": "deviceEvent",
                                                 "state": {"streaming": True}}})))
    with FakeLeapService(lines, speed=4.0) as service:
        source = create_source("leap", url=service.url, **FAST)
        source.open()
        frames = _read_all(source, len(claps_lines))
        with pytest.raises(TimeoutError):
            source.read(timeout=0.2)  # the replay has ended: nothing more
        source.close()
    assert source.stats["malformed"] == 4 and source.stats["events"] == 1
    assert [f.info["frame_id"] for f in frames] == sorted({f.info["frame_id"] for f in frames})
    assert len(frames) == len(claps_lines)


def test_malformed_lines_on_serial_are_skipped_too(claps_lines, tmp_path):
    with FakeSerialDevice(_corrupt(claps_lines), tmp_path / "ttyLEAP1", loop=True) as device:
        source = create_source("leap", transport="serial", port=str(device.path), **FAST)
        source.open()
        _read_all(source, 40)
        source.close()
    # each lap carries the four bad frames; a partial first line may add one more
    assert source.stats["malformed"] >= 4


@pytest.mark.parametrize("event", [
    {"type": "deviceEvent", "state": {"attached": False, "streaming": False}},  # protocol v6
    {"type": "deviceConnect", "state": False},  # the older protocols' form
])
def test_device_unplugged_at_the_service_shows_in_state(claps_lines, event):
    lines = list(claps_lines[:8]) + [(None, json.dumps({"event": event}))]
    with FakeLeapService(lines, speed=4.0) as service:
        source = create_source("leap", url=service.url, **FAST)
        source.open()
        _read_all(source, 8)
        with pytest.raises(TimeoutError):
            source.read(timeout=0.2)
        assert source.state == "no-device"
        source.close()


def test_protocol_version_other_than_6_is_a_configuration_error(claps_lines):
    class OldService(FakeLeapService):
        def _handle(self, ws):
            ws.send(json.dumps({"version": 4}))

    with OldService(claps_lines) as service:
        source = create_source("leap", url=service.url, **FAST)
        with pytest.raises(SourceError, match="speaks protocol version 4"):
            source.open()


def test_no_hand_in_view_cannot_calibrate(fixtures):
    lines = recording_lines(fixtures / "leap_gun_raw.json")
    with FakeLeapService(lines, speed=4.0, loop=True) as service:
        source = create_source("leap", url=service.url, calibration_timeout=0.3,
                               **{k: v for k, v in FAST.items()})
        with pytest.raises(SourceUnavailable, match="needs 5 frames with a hand in view; got 0"):
            source.open()
        assert source.state == "closed"


def test_no_service_is_unavailable_not_fatal():
    source = create_source("leap", url="ws://127.0.0.1:9/v6.json", **FAST)
    with pytest.raises(SourceError, match=r"read\(\) before open\(\)"):
        source.read(timeout=0.1)
    with pytest.raises(SourceUnavailable, match="cannot connect"):
        source.open()
    assert source.state == "closed"


@pytest.mark.parametrize("settings, message", [
    ({"transport": "usb"}, "transport must be one of websocket, serial"),
    ({"transport": "serial"}, "needs a port"),
    ({"calibration_frames": 0}, "calibration_frames must be >= 1"),
])
def test_bad_settings_are_configuration_errors(settings, message):
    with pytest.raises(SourceError, match=message):
        create_source("leap", **settings)
