"""Both daemons as real processes on loopback with a real mosquitto: their topics, a clip
recorded by MQTT command, refused commands, and a broker that goes away for 5 s."""

from __future__ import annotations

import json
import re
import time

from mqtt_helpers import Recorder
from test_daemons import CLIP, decoded_so_far, stop

from gateway.compress.clipfile import decode_clip
from gateway.testing import harness
from gateway.testing.harness import (
    NotifyListener,
    daemon_env,
    free_udp_port,
    replay_source,
    start,
    wait_for,
)


def mqtt_section(broker, node: str, extra: str = "") -> str:
    """The ``[mqtt]`` table of both daemons here: the test broker, quick status and reconnects
    (``extra``: more keys, then more tables)."""
    return (f'[mqtt]\nenabled = true\nurl = "{broker.url}"\nnode_id = "{node}"\n'
            "status_interval_s = 0.5\nreconnect_min_s = 1.0\nreconnect_max_s = 1.0\n" + extra)


def gateway_toml(port: int, broker, node: str, extra: str = "", loop: bool = True,
                 clip=CLIP, speed: float | None = None) -> str:
    """A gateway replaying ``clip`` at 30 fps to ``port``, publishing as ``node``."""
    return harness.gateway_toml(
        port, source=replay_source(speed, loop, fps=30.0, reconnect_min_s=None, path=clip),
        header_interval_s=None, extra=mqtt_section(broker, node, extra))


def decoder_toml(port: int, out, broker, node: str, network: str = "") -> str:
    """A decoder on ``port`` (``network``: more ``[network]`` keys), publishing as ``node``."""
    return harness.decoder_toml(port, out, network=network,
                                extra=mqtt_section(broker, node, "pose_rate_hz = 2.0\n"))


def last_status(recorder: Recorder, topic: str) -> dict:
    statuses = recorder.json_on(topic)
    return statuses[-1] if statuses else {}


def test_daemons_publish_their_topics_and_ride_out_a_broker_restart(tmp_path, broker):
    port = free_udp_port()
    out = tmp_path / "decoded"
    (tmp_path / "decoder.toml").write_text(decoder_toml(port, out, broker, "host1"))
    # 4 held messages: the ~10 statuses of a 5 s outage overflow it
    (tmp_path / "gateway.toml").write_text(gateway_toml(port, broker, "board1",
                                                        "queue_messages = 4"))
    recorder = Recorder(broker, "mocap/#")
    notify = NotifyListener(tmp_path / "notify.sock")
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")], daemon_env(notify),
                    tmp_path / "decoder.log")
    gateway = start(["run", "--config", str(tmp_path / "gateway.toml")], daemon_env(None),
                    tmp_path / "gateway.log")
    gw, dec = "mocap/gateway/board1/", "mocap/decoder/host1/"
    try:
        recorder.wait(lambda: last_status(recorder, gw + "status").get("frames", 0) > 30, 15,
                      "the gateway's status")
        recorder.wait(lambda: any(e["event"] == "opened"
                                  for e in recorder.json_on(dec + "sessions")), 10,
                      "the decoder's session opened")
        opened = next(e for e in recorder.json_on(dec + "sessions") if e["event"] == "opened")
        assert opened["fps"] == 30.0 and len(opened["labels"]) > 30
        stream = opened["stream"]
        assert last_status(recorder, gw + "status")["stream"] == stream
        pose_topic = f"{dec}stream/{stream}/pose"
        recorder.wait(lambda: len(recorder.on(pose_topic)) >= 2, 10, "two poses")
        pose = recorder.json_on(pose_topic)[-1]
        assert len(pose["channels"]) == len(opened["labels"])
        assert last_status(recorder, dec + "status")["streams"] == 1

        # the broker goes away for 5 s
        before = decoded_so_far(notify)
        broker.stop()
        time.sleep(5.0)
        during = decoded_so_far(notify)
        broker.start()
        # nothing blocked: the stream decoded on through the outage (30 fps, 5 s)
        assert during - before >= 0.8 * 30 * 5
        recorder.connected.wait(10)
        recorder.wait(lambda: last_status(recorder, gw + "status").get("mqtt", {})
                      .get("connects", 0) >= 2, 15, "the gateway reconnected")
        recorder.wait(lambda: last_status(recorder, dec + "status").get("mqtt", {})
                      .get("connects", 0) >= 2, 15, "the decoder reconnected")
        mqtt = last_status(recorder, gw + "status")["mqtt"]
        # a status every 0.5 s for the 5 s outage plus up to ~1.5 s of reconnect delay; 4 of
        # them held, the rest dropped and counted
        assert 10 - 4 - 1 <= mqtt["dropped"] <= 13 - 4 + 1, mqtt
        assert gateway.poll() is None and decoder.poll() is None
        assert stop(gateway) < 3.0
        recorder.wait(lambda: any(e["event"] == "closed"
                                  for e in recorder.json_on(dec + "sessions")), 10,
                      "the session closed")
        closed = next(e for e in recorder.json_on(dec + "sessions") if e["event"] == "closed")
        summary = json.loads((out / closed["bvh"]).with_suffix(".json").read_text())
        # the file alone lists the guessed frame runs (for gait matching)
        assert {k: v for k, v in closed.items() if k not in ("event", "closed_utc")} == \
            {k: v for k, v in summary.items() if k not in ("closed_utc", "guessed_frames")}
        # a clean stop leaves the retained status offline
        recorder.wait(lambda: last_status(recorder, gw + "status").get("state") == "offline", 5,
                      "the gateway offline")
    finally:
        for proc in (gateway, decoder):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        recorder.close()
        notify.close()


def test_a_clip_starts_and_stops_by_mqtt_command_and_bad_commands_are_refused(tmp_path,
                                                                              broker):
    clips = tmp_path / "clips"
    extra = "home_assistant = true\n" + f"""
[clips]
enabled = true
directory = "{clips}"
segment_s = 0.0
"""
    (tmp_path / "gateway.toml").write_text(gateway_toml(9, broker, "board2", extra))
    recorder = Recorder(broker, "#")
    gateway = start(["run", "--config", str(tmp_path / "gateway.toml")], daemon_env(None),
                    tmp_path / "gateway.log")
    gw = "mocap/gateway/board2/"
    try:
        recorder.wait(lambda: last_status(recorder, gw + "status").get("frames", 0) > 10, 15,
                      "the gateway's status")
        assert last_status(recorder, gw + "status")["recording"] is False
        recorder.send(gw + "cmd/clip", "start")
        recorder.wait(lambda: last_status(recorder, gw + "status").get("recording"), 5,
                      "recording")
        began = last_status(recorder, gw + "status")["frames"]
        time.sleep(2.0)
        recorder.send(gw + "cmd/clip", "stop")
        recorder.wait(lambda: last_status(recorder, gw + "status").get("recording") is False, 5,
                      "not recording")
        ended = last_status(recorder, gw + "status")["frames"]
        recorder.wait(lambda: recorder.json_on(gw + "clips"), 10, "the stored clip")
        (info,) = recorder.json_on(gw + "clips")
        path = clips / info["name"]
        clip = decode_clip(path.read_bytes(), path)
        # the file holds the frames between the two commands (the status frame counts are
        # read at most one main-loop step off)
        assert abs(clip.frames - (ended - began)) <= 2
        assert info["frames"] == clip.frames and info["bytes"] == path.stat().st_size
        assert abs(info["duration_s"] - clip.frames / 30.0) < 1e-3
        assert 0 < info["error_cm"] < 3.0

        for topic, payload in ((gw + "cmd/clip", "jump"), (gw + "cmd/clip", b"\xff\xfe"),
                               (gw + "cmd/enrol", "../../etc/passwd")):
            recorder.send(topic, payload)
        recorder.wait(lambda: last_status(recorder, gw + "status")["mqtt"]
                      ["commands_refused"] >= 3, 5, "three refused commands")
        time.sleep(0.6)
        status = last_status(recorder, gw + "status")
        assert status["mqtt"]["commands_refused"] == 3 and status["recording"] is False
        assert len(list(clips.glob("clip-*"))) == 1
        assert gateway.poll() is None
        log = (tmp_path / "gateway.log").read_text()
        assert re.search(r"clip command refused \(expected one of start, stop, toggle\)", log)
        # a well-formed enrol goes to the long press's function, which says [gait] is off here
        recorder.send(gw + "cmd/enrol", "alice")
        wait_for(lambda: "enrolling a walker needs [gait] enabled" in
                 (tmp_path / "gateway.log").read_text(), 5, "the enrol handled")
        assert last_status(recorder, gw + "status")["mqtt"]["commands_refused"] == 3

        # Home Assistant discovery: the board as a device, its sensors reading our topics
        configs = {t: json.loads(p) for t, p, _ in recorder.messages
                   if t.startswith("homeassistant/") and t.endswith("/config")}
        assert set(configs) == {f"homeassistant/{c}/mocap_gateway_board2/{k}/config" for c, k in
                                [("sensor", "state"), ("sensor", "frames_per_s"),
                                 ("sensor", "source"), ("binary_sensor", "recording"),
                                 ("sensor", "gait_match")]}
        for config in configs.values():
            assert config["device"]["identifiers"] == ["mocap_gateway_board2"]
            assert config["state_topic"] in (gw + "status", gw + "gait")
    finally:
        if gateway.poll() is None:
            stop(gateway)
        recorder.close()
