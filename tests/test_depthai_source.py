"""The depthai pose source: keypoint streams, the shared fit path, the real backend's pieces."""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import pytest

from gateway.errors import FormatError
from gateway.formats import read_motion
from gateway.formats.keypoints import LAYOUTS, KeypointFrame, iter_stream, read_stream
from gateway.skeleton.body_fit import JOINT_KEYPOINTS
from gateway.skeleton.kinematics import forward_kinematics
from gateway.skeleton.resample import resample
from gateway.sources.base import SourceError, SourceUnavailable, create_source
from gateway.sources.depthai import (
    DepthAIFeed,
    DepthAISettings,
    KeypointSource,
    StreamFeed,
    nearest_in_time,
    spatial_from_depth,
)
from gateway.testing.keypoint_synth import camera_facing, world_keypoints_cm

FIXTURE = "cmu_60_01_keypoints.jsonl"


def truth_keypoints(fixtures):
    motion = resample(read_motion(fixtures / "cmu_60_01_short.bvh"), 30.0)
    truth = world_keypoints_cm(motion)
    camera = camera_facing(truth, distance_cm=350.0, height_cm=100.0)
    return truth - camera.position_cm * np.array([1.0, 0.0, 1.0])


def test_replay_fixture_fits_the_clip_it_was_made_from(fixtures):
    source = create_source("depthai-replay", path=fixtures / FIXTURE, camera_height_mm=1000.0)
    source.open()
    frames = []
    while (frame := source.read()) is not None:
        frames.append(frame)
    assert len(frames) == 120
    assert source.nominal_fps == pytest.approx(30.0, rel=1e-3)
    assert all(f.valid for f in frames)
    channels = np.stack([f.channels for f in frames])
    assert channels.shape == (120, source.skeleton.num_channels)
    fitted = forward_kinematics(source.skeleton, channels)
    joints = [source.skeleton.index(j) for j in JOINT_KEYPOINTS]
    kps = [LAYOUTS["coco17"].index(k) for k in JOINT_KEYPOINTS.values()]
    err = np.linalg.norm(fitted[:, joints] - truth_keypoints(fixtures)[:, kps], axis=-1)
    # 1 cm noise per axis is ~1.6 cm per keypoint; the fit must do better than the raw data.
    assert err.mean() < 1.6
    assert np.percentile(err, 99) < 6.0


def test_gating_matters(fixtures):
    """Without the confidence gate the dropped keypoints (off by decimetres) pull the fit."""
    errors = {}
    for threshold in (0.5, 0.0):
        settings = DepthAISettings(confidence_threshold=threshold, camera_height_mm=1000.0)
        source = KeypointSource(StreamFeed(fixtures / FIXTURE), settings)
        source.open()
        frames = []
        while (frame := source.read()) is not None:
            frames.append(frame)
        fitted = forward_kinematics(source.skeleton, np.stack([f.channels for f in frames]))
        joints = [source.skeleton.index(j) for j in JOINT_KEYPOINTS]
        kps = [LAYOUTS["coco17"].index(k) for k in JOINT_KEYPOINTS.values()]
        errors[threshold] = np.linalg.norm(
            fitted[:, joints] - truth_keypoints(fixtures)[:, kps], axis=-1).mean()
    assert errors[0.0] > 2 * errors[0.5]


def test_stream_round_trip(tmp_path, fixtures):
    header, frames = read_stream(fixtures / FIXTURE)
    assert header.layout == "coco17" and header.image_size == (512, 288)
    from gateway.formats.keypoints import StreamWriter

    with StreamWriter(tmp_path / "copy.jsonl", header) as writer:
        for f in frames[:5]:
            writer.write(f)
        writer.write(KeypointFrame.empty(1.0, 17, seq=99))
    _, again = read_stream(tmp_path / "copy.jsonl")
    assert len(again) == 6 and not again[-1].detected and again[-1].seq == 99
    np.testing.assert_allclose(again[0].spatial_mm, frames[0].spatial_mm, atol=0.01)


def test_malformed_lines_are_named_and_skipped_on_replay(tmp_path, fixtures):
    lines = (fixtures / FIXTURE).read_text().splitlines()[:40]
    bad = json.loads(lines[3])
    bad["kp"][2][5] = 1.7
    lines[3] = json.dumps(bad)
    lines[5] = "{not json"
    path = tmp_path / "bad.jsonl"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"bad.jsonl:4: kp\[2\] confidence 1.7"):
        read_stream(path)
    errors: list[FormatError] = []
    _, frames = iter_stream(path, errors)
    assert len(list(frames)) == 37
    assert [e.line for e in errors] == [4, 6]
    source = KeypointSource(StreamFeed(path), DepthAISettings())
    source.open()
    count = 0
    while source.read() is not None:
        count += 1
    assert count == 37


def test_an_endless_line_is_one_error_not_held_whole_and_bad_bytes_end_the_file(tmp_path,
                                                                                fixtures):
    from gateway.formats.keypoints import MAX_LINE_BYTES
    lines = (fixtures / FIXTURE).read_text().splitlines()[:20]
    path = tmp_path / "long.jsonl"
    with open(path, "wb") as out:
        out.write(("\n".join(lines[:5]) + "\n").encode())
        out.write(b"[" * (3 * MAX_LINE_BYTES) + b"\n")      # one line 3x the bound
        out.write(("\n".join(lines[5:]) + "\n").encode())
    errors: list[FormatError] = []
    _, frames = iter_stream(path, errors)
    assert len(list(frames)) == 19
    assert [e.line for e in errors] == [6]
    assert f"longer than {MAX_LINE_BYTES} bytes" in str(errors[0])
    with pytest.raises(FormatError, match=r"long.jsonl:6: line longer than"):
        read_stream(path)
    with open(path, "ab") as out:
        out.write(b'{"t": \xff\xfe}\n')                     # not UTF-8: line 22
    _, frames = iter_stream(path, errors)
    with pytest.raises(FormatError,
                       match=r"long.jsonl:22: not UTF-8 text \(byte b'\\xff' at column 7\)"):
        list(frames)
    head = tmp_path / "head.jsonl"
    head.write_bytes(b"{" + b" " * (2 * MAX_LINE_BYTES))          # a header with no end
    with pytest.raises(FormatError, match=r"head.jsonl:1: line longer than"):
        read_stream(head)
    errors.clear()
    with pytest.raises(FormatError, match=r"head.jsonl:1: line longer than"):
        iter_stream(head, errors)  # a replaying daemon cannot go on without the header
    assert errors == []


def test_each_endless_frame_line_is_reported_once_where_it_stands(tmp_path, fixtures):
    from gateway.formats.keypoints import MAX_LINE_BYTES
    lines = (fixtures / FIXTURE).read_text().splitlines()[:8]
    path = tmp_path / "long.jsonl"
    long = b"[" * (MAX_LINE_BYTES + 1)  # one byte past the bound, then its newline
    with open(path, "wb") as out:
        out.write(("\n".join(lines[:3]) + "\n").encode())
        out.write(long + b"\n" + long + b"\n")               # lines 4 and 5
        out.write(("\n".join(lines[3:]) + "\n").encode())
        out.write(long)                                     # the last line, with no newline
    errors: list[FormatError] = []
    _, frames = iter_stream(path, errors)
    assert len(list(frames)) == 7
    assert [e.line for e in errors] == [4, 5, 11]
    assert all("line longer than 65536 bytes: not a keypoint stream line" in str(e)
               for e in errors)


def test_bad_header_and_settings(tmp_path):
    path = tmp_path / "h.jsonl"
    path.write_text('{"format": "mocap-keypoints", "version": 1, "layout": "coco99"}\n')
    with pytest.raises(FormatError, match="h.jsonl:1: layout 'coco99' unknown"):
        read_stream(path)
    toml = tmp_path / "pose.toml"
    toml.write_text("[fit]\nconfidence_threshold = 1.5\n")
    with pytest.raises(FormatError, match=r"confidence_threshold = 1.5: must be within"):
        DepthAISettings.load(toml)
    toml.write_text("[camera]\nfsp = 10\n")
    with pytest.raises(FormatError, match="no setting 'fsp'"):
        DepthAISettings.load(toml)


def test_shipped_settings_load(fixtures):
    from gateway.sources.depthai import load_settings

    settings = load_settings()
    assert settings.model.startswith("luxonis/yolov8") and settings.layout == "coco17"


def test_unplug_raises_unavailable_and_reopen_keeps_the_skeleton(fixtures, flaky_feed):
    _, frames = read_stream(fixtures / FIXTURE)
    source = KeypointSource(flaky_feed(frames, fail_at=60), DepthAISettings())
    source.open()
    skeleton = source.skeleton
    got = 0
    with pytest.raises(SourceUnavailable):
        while source.read() is not None:
            got += 1
    assert source.state == "reconnecting"
    source.open()
    assert source.skeleton is skeleton and source.stats["reopened"] == 1
    while source.read() is not None:
        got += 1
    assert got > 100


def test_spatial_from_depth_backprojects_the_median():
    depth = np.full((40, 60), 2000, dtype=np.uint16)
    depth[10:13, 20:23] = [[0, 2500, 2500], [2500, 2500, 9000], [2500, 2500, 2500]]
    K = np.array([[50.0, 0, 30.0], [0, 50.0, 20.0], [0, 0, 1]])
    pts, ok = spatial_from_depth(depth, np.array([[21.0, 11.0], [30.0, 20.0], [-5.0, 3.0]]), K,
                                 1, 200, 8000)
    assert ok.tolist() == [True, True, False]
    np.testing.assert_allclose(pts[0], [2500 * (21 - 30) / 50, 2500 * (11 - 20) / 50, 2500])
    np.testing.assert_allclose(pts[1], [0, 0, 2000])
    assert nearest_in_time([(0.0, "a"), (0.03, "b"), (0.1, "c")], 0.04, 0.02) == "b"
    assert nearest_in_time([(0.0, "a")], 0.5, 0.04) is None


def test_depthai_backend_without_the_library(monkeypatch):
    """The package imports without depthai; opening the real backend says what to install."""
    monkeypatch.setitem(sys.modules, "depthai", None)
    feed = DepthAIFeed(DepthAISettings())
    with pytest.raises(SourceError, match=r"pip install 'mocap-gateway\[board\]'"):
        feed.open()


@pytest.mark.skipif(not os.environ.get("MOCAP_TEST_OAK"),
                    reason="set MOCAP_TEST_OAK=1 (or a device MXID/IP) with an OAK attached")
def test_real_oak_streams_skeleton_frames():
    device = os.environ["MOCAP_TEST_OAK"]
    source = create_source("depthai", **({} if device == "1" else {"device": device}))
    source.open()
    try:
        frames = [source.read(timeout=5.0) for _ in range(30)]
    finally:
        source.close()
    assert all(f is not None and f.channels.shape == (source.skeleton.num_channels,)
               for f in frames)


def test_keypoints_fit_command_writes_a_bvh(tmp_path, fixtures):
    from gateway.cli import main
    from gateway.formats import read_bvh

    out = tmp_path / "walker.bvh"
    assert main(["keypoints", "fit", str(fixtures / FIXTURE), "-o", str(out)]) == 0
    motion = read_bvh(out)
    assert motion.frames == 120 and motion.fps == pytest.approx(30.0, rel=1e-3)
    from gateway.sources.depthai import DepthAIReplaySource

    source = DepthAIReplaySource(fixtures / FIXTURE)
    source.open()
    assert motion.skeleton.names == source.skeleton.names
    frames = [source.read() for _ in range(120)]
    direct = forward_kinematics(source.skeleton, np.stack([f.channels for f in frames]))
    np.testing.assert_allclose(forward_kinematics(motion), direct, atol=1e-3)


def test_the_daemon_hands_the_board_accelerometer_to_the_camera_source(monkeypatch, tmp_path,
                                                                     fixtures):
    """[board] imu_bus opens the accelerometer in the daemon (smbus2's SMBus replaced by a
    recording of a tilted MPU-6050) and the source levels its world with it."""
    import smbus2

    from gateway.board.i2c import RecordedBus, pitch_roll
    from gateway.config import ConfigError, load_gateway_config
    from gateway.daemon.board import open_mount_imu
    from gateway.daemon.gateway import build_source

    recording = fixtures / "mpu6050_tilt.jsonl"
    header = json.loads(recording.read_text().splitlines()[0])
    opened = []
    monkeypatch.setattr(smbus2, "SMBus", lambda bus: opened.append(bus) or RecordedBus(recording))
    config = tmp_path / "gateway.toml"
    config.write_text(f'[source]\nkind = "depthai-replay"\n[source.depthai-replay]\n'
                      f'path = "{fixtures / FIXTURE}"\n[board]\nimu_bus = 3\n'
                      f'imu_axes = "{header["axes"]}"\n')
    gateway = load_gateway_config(config)
    imu = open_mount_imu(gateway.board)
    source = build_source(gateway, imu)
    source.open()
    assert source.read() is not None and opened == [3]
    # the mount's up is the recording's tilt, not the level default
    assert pitch_roll(source.mount.up_camera) == pytest.approx(
        (header["pitch_deg"], header["roll_deg"]), abs=1.0)
    imu.close()
    config.write_text(config.read_text().replace("depthai-replay", "replay").replace(
        f'path = "{fixtures / FIXTURE}"', f'path = "{fixtures / "cmu_60_01_short.bvh"}"'))
    with pytest.raises(ConfigError, match=r"\[board\] imu_bus = 3: the replay source has no "
                                          "camera mount to level"):
        build_source(load_gateway_config(config))
