"""Reading Leap recordings: the three layouts, the absent-hand mask, and malformed input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gateway.cli import main
from gateway.errors import FormatError
from gateway.formats import detect_format, read_leap
from gateway.formats.leap import FINGER_JOINTS, FINGERS, parse_leap

LEFT, RIGHT = 0, 1


def _doc(fixtures, name):
    return json.loads((fixtures / name).read_text())


def test_packed_format_version_2_unpacks_into_named_joints(fixtures):
    rec = read_leap(fixtures / "leap_pinch57_v2_short.json")
    assert rec.format_version == 2
    assert rec.frames == 50 and rec.has_carp
    assert rec.present[:, RIGHT].all() and not rec.present[:, LEFT].any()
    assert set(rec.hand_ids[:, RIGHT]) == {87}
    # first packed frame, straight from the file: palmPosition, and finger 870's joints
    np.testing.assert_allclose(rec.palm_position[0, RIGHT], [39.3046, 166.016, 16.4911])
    thumb = rec.joints[0, RIGHT, FINGERS.index("thumb")]
    np.testing.assert_allclose(thumb[FINGER_JOINTS.index("pip")], [-10.491, 143.188, 24.6367])
    # the tip is the distal bone's end (btipPosition), not the padded tipPosition
    np.testing.assert_allclose(thumb[FINGER_JOINTS.index("tip")], [-42.4127, 159.228, -18.056])
    # the service models the thumb with a zero-length metacarpal: carp == mcp
    np.testing.assert_allclose(thumb[0], thumb[1])
    assert rec.timestamps_us[0] == 11086766568
    assert rec.fps == pytest.approx(56.5, abs=0.5)


def test_decoded_v01_recording_with_both_hands(fixtures):
    rec = read_leap(fixtures / "leap_three_claps_short.json")
    assert rec.frames == 15 and not rec.has_carp
    assert rec.present.all()
    assert rec.hands_seen() == {"left": [23], "right": [10]}
    assert np.isnan(rec.joints[..., 0, :]).all()  # no carpPosition in 0.1 recordings
    assert np.isfinite(rec.joints[..., 1:, :]).all()
    np.testing.assert_allclose(np.linalg.norm(rec.palm_normal, axis=-1), 1, atol=1e-4)
    # fingers are numbered thumb..pinky by the service's "type"
    doc = _doc(fixtures, "leap_three_claps_short.json")
    pointable = next(p for p in doc["frames"][0]["pointables"] if p["handId"] == 10
                     and p["type"] == 3)
    np.testing.assert_allclose(rec.joints[0, RIGHT, 3, 2], pointable["pipPosition"])


def test_raw_websocket_batches_without_hands(fixtures):
    rec = read_leap(fixtures / "leap_gun_raw.json")
    assert rec.frames == 50 and rec.format_version is None
    assert not rec.present.any() and np.isnan(rec.palm_position).all()
    assert (rec.hand_ids == -1).all()
    assert rec.fps == pytest.approx(37.0, abs=0.5)
    assert rec.points().shape == (0, 3)


def test_absent_hand_is_masked_not_invented(fixtures):
    doc = _doc(fixtures, "leap_three_claps_short.json")
    frame = doc["frames"][4]
    frame["hands"] = [h for h in frame["hands"] if h["type"] != "left"]
    rec = parse_leap(doc, "claps")
    assert not rec.present[4, LEFT] and rec.present[4, RIGHT]
    assert rec.hand_ids[4, LEFT] == -1
    assert np.isnan(rec.palm_position[4, LEFT]).all() and np.isnan(rec.joints[4, LEFT]).all()
    assert rec.present[[3, 5], LEFT].all()


def test_raw_capture_skips_the_version_header_and_events(fixtures):
    batches = _doc(fixtures, "leap_gun_raw.json")
    batches.insert(0, [{"serviceVersion": "2.3.1+33747", "version": 6}])
    batches.insert(3, [{"event": {"type": "deviceEvent", "state": {"streaming": True}}}])
    rec = parse_leap({"name": "gun", "frames": batches}, "gun")
    assert rec.frames == 50 and rec.meta["skipped_messages"] == 2


def _break(doc, frame, mutate):
    mutate(doc["frames"][frame])
    return doc


@pytest.mark.parametrize(
    "mutate, expected",
    [
        (lambda f: f["hands"][0].pop("palmNormal"), r"frame 3: hands\[0\]\.palmNormal: missing"),
        (lambda f: f["hands"][1]["palmPosition"].__setitem__(1, float("nan")),
         r"frame 3: hands\[1\]\.palmPosition: expected a finite number, got nan"),
        (lambda f: f["pointables"][2].__setitem__("dipPosition", [1, "2", 3]),
         r"frame 3: pointables\[2\]\.dipPosition: expected a number, got str"),
        (lambda f: f["hands"][0].__setitem__("id", True),
         r"frame 3: hands\[0\]\.id: expected a number, got bool"),
        (lambda f: f["hands"][0].__setitem__("type", "middle"),
         r"frame 3: hands\[0\]\.type: expected 'left' or 'right'"),
        (lambda f: f.__setitem__("timestamp", 1), r"frame 3: timestamp 1 goes back"),
        (lambda f: f["pointables"][0].__setitem__("tipPosition", [0, 0]),
         r"frame 3: pointables\[0\]\.tipPosition: expected 3 numbers"),
    ],
)
def test_malformed_frame_names_file_frame_and_field(fixtures, mutate, expected):
    doc = _break(_doc(fixtures, "leap_three_claps_short.json"), 3, mutate)
    with pytest.raises(FormatError, match=r"^claps\.json: " + expected):
        parse_leap(doc, "claps.json")


def test_malformed_packed_frame(fixtures):
    doc = _doc(fixtures, "leap_pinch57_v2_short.json")
    doc["frames"][7] = doc["frames"][7][:3]
    with pytest.raises(FormatError, match=r"frame 7: frame: expected a list of 5 packed values"):
        parse_leap(doc, "pinch")


def test_not_json_is_a_format_error_with_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"frames": [\n{"id": 1,,}]}')
    with pytest.raises(FormatError, match=r"bad\.json:2: invalid JSON"):
        read_leap(bad)


def test_inspect_json_for_a_leap_recording(fixtures, capsys):
    path = fixtures / "leap_three_claps_short.json"
    assert detect_format(path) == "leap"
    assert main(["inspect", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "leap"
    assert info["frames"] == 15 and info["joints"] == 42
    assert info["fps"] == pytest.approx(110.7, abs=0.5)
    assert info["duration_s"] == pytest.approx(15 / info["fps"], abs=1e-5)
    assert info["hands_seen"] == {"left": [23], "right": [10]}
    lo, hi = np.array(info["bbox"]["min"]), np.array(info["bbox"]["max"])
    assert (hi - lo > 50).all() and (hi - lo < 400).all()  # two hands' span in mm


def test_inspect_reports_a_malformed_recording_in_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"frames": [{"id": 1, "timestamp": 5, "hands": "none"}]}))
    assert main(["inspect", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("bad.json: frame 0: frame.hands: expected a list, got str")


def test_every_shared_recording_reads(shared_data):
    leap = shared_data / "leap"
    paths = sorted((leap / "raw").glob("*.json")) + sorted((leap / "decoded").glob("*.json"))
    assert len(paths) >= 10
    for path in paths:
        rec = read_leap(path)
        assert rec.frames > 0, path
        assert np.all(np.diff(rec.timestamps_us) >= 0), path
        tracked = rec.present.any(axis=1)
        if tracked.any():
            assert 20 < rec.fps < 130, path
            joints = rec.joints[..., 1:, :][rec.present]
            assert np.isfinite(joints).all(), path


def test_lz_storage_decodes_to_the_same_recording(shared_data):
    leap = shared_data / "leap"
    lz = read_leap(leap / "lz" / "wave.json.lz")
    plain = read_leap(leap / "decoded" / "wave.json")
    assert detect_format(leap / "lz" / "wave.json.lz") == "leap"
    np.testing.assert_array_equal(lz.timestamps_us, plain.timestamps_us)
    np.testing.assert_array_equal(lz.joints, plain.joints)
    packed = read_leap(leap / "lz" / "pinch-57fps.json.lz")
    assert packed.format_version == 2 and packed.has_carp and packed.frames == 133


def test_bad_lz_storage_is_a_format_error(tmp_path):
    bad = tmp_path / "x.json.lz"
    bad.write_text("N4Ig*gTghgtgpgZ")
    with pytest.raises(FormatError, match=r"x\.json\.lz at byte 4: neither JSON nor LZ-String "
                                          r"base64: '\*' is not a base64 character"):
        read_leap(bad)
    bad.write_text("N4IgZgTghgtgpgZxALgNqg")  # the start of a real recording, cut short
    with pytest.raises(FormatError, match="truncated"):
        read_leap(bad)
