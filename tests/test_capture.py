"""Capture files: record writes them, the capture source and ``replay`` play them back."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from gateway.cli import main
from gateway.errors import FormatError
from gateway.formats import read_bvh
from gateway.sources import create_source
from gateway.sources.capture import is_capture, read_capture
from gateway.stream.transport import UdpReceiver
from gateway.testing.harness import ROOT


def record(tmp_path, fixtures, duration=None):
    config = tmp_path / "gateway.toml"
    config.write_text(f'[source.replay]\npath = "{fixtures / "12_03_short.bvh"}"\n')
    out = tmp_path / "walk.capture.jsonl"
    argv = ["record", "--config", str(config), "-o", str(out)]
    if duration is not None:
        argv += ["--duration", str(duration)]
    assert main(argv) == 0
    return out


def test_record_then_capture_source_gives_back_every_frame(tmp_path, fixtures):
    out = record(tmp_path, fixtures)
    motion = read_bvh(fixtures / "12_03_short.bvh")
    assert is_capture(out) and not is_capture(fixtures / "12_03_short.bvh")
    header, skeleton, frames = read_capture(out)
    assert header["source"] == "replay" and header["fps"] == pytest.approx(motion.fps)
    assert skeleton.names == motion.skeleton.names
    assert skeleton.channel_labels == motion.skeleton.channel_labels
    with create_source("capture", path=out) as source:
        replayed = []
        while (frame := source.read()) is not None:
            replayed.append(frame)
    np.testing.assert_array_equal(np.stack([f.channels for f in replayed]), motion.channels)
    assert replayed[5].timestamp == pytest.approx(5 * motion.frame_time)
    assert replayed[5].info == {"frame": 5, "lap": 0}


def test_record_duration_is_in_source_time(tmp_path, fixtures):
    out = record(tmp_path, fixtures, duration=0.505)
    assert len(read_capture(out)[2]) == 61  # 120 fps: t = 0 .. 60/120


def test_a_capture_cut_short_drops_only_the_partial_last_line(tmp_path, fixtures):
    out = record(tmp_path, fixtures)
    text = out.read_text()
    out.write_text(text[: len(text) - 40])
    assert len(read_capture(out)[2]) == 239


def test_malformed_captures_name_file_and_line(tmp_path, fixtures):
    out = record(tmp_path, fixtures)
    lines = out.read_text().splitlines()
    bad = json.loads(lines[3])
    bad["channels"] = bad["channels"][:-1]
    lines[3] = json.dumps(bad)
    out.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"walk\.capture\.jsonl:4: 'channels': expected 96"):
        read_capture(out)
    out.write_text('{"format": "mocap-capture", "version": 9}\n')
    with pytest.raises(FormatError, match=r":1: 'version' is 9: this reader knows capture "):
        read_capture(out)


def test_replay_command_streams_a_capture_to_a_udp_port(tmp_path, fixtures):
    out = record(tmp_path, fixtures)
    receiver = UdpReceiver("127.0.0.1:0")
    port = receiver.address[1]
    replay = subprocess.Popen([sys.executable, "-m", "gateway", "replay", str(out), "--to",
                               f"127.0.0.1:{port}", "--speed", "8"], cwd=ROOT,
                              stderr=subprocess.PIPE, text=True)
    got = 0
    while replay.poll() is None:
        got += len(receiver.receive(0.05))
    got += len(receiver.receive(0.2))
    receiver.close()
    log = replay.stderr.read()
    assert replay.returncode == 0, log
    assert got >= 240  # every frame left in at least one datagram
    assert "capture source" in log


def test_replay_rejects_a_bad_destination(tmp_path, fixtures, capsys):
    assert main(["replay", str(fixtures / "12_03_short.bvh"), "--to", "nowhere"]) == 2
    assert "--to 'nowhere': expected HOST:PORT" in capsys.readouterr().err


@pytest.mark.parametrize("name, kind", [("leap_three_claps_short.json", "replay"),
                                        ("60_01_short.amc", "replay")])
def test_replay_takes_leap_recordings_and_amc_too(fixtures, name, kind):
    import argparse

    from gateway.commands.daemon import replay_config
    from gateway.daemon.gateway import build_source

    args = argparse.Namespace(capture=fixtures / name, to="127.0.0.1:9", speed=2.0, loop=True,
                              asf=fixtures / "60.asf" if name.endswith(".amc") else None,
                              fps=30.0, config=None, amc_fps=None)
    config = replay_config(args)
    assert config.source.kind == kind and config.source.speed == 2.0
    with build_source(config) as source:
        frames = [source.read() for _ in range(3)]
    assert all(f.channels.shape == (source.skeleton.num_channels,) for f in frames)
