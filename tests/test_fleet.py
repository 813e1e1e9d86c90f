"""A fleet on loopback: 4 gateways replaying different clips, one decoder with 2 worker
processes, one mosquitto: every stream decoded exactly once, whole, in one file; the broker
sees every daemon's status."""

from __future__ import annotations

import json

from mqtt_helpers import Recorder
from test_mqtt_daemons import decoder_toml, gateway_toml, last_status
from wire_helpers import assert_lossless

from gateway.formats import read_bvh
from gateway.skeleton.resample import resample
from gateway.testing.harness import ROOT, NotifyListener, daemon_env, free_udp_port, start, wait_for

FIXTURES = ROOT / "tests" / "fixtures"
CLIPS = ["cmu_60_01_short.bvh", "10_01_makehuman19.bvh", "12_03_short.bvh", "02_02_daz.bvh"]


def test_four_gateways_two_decoder_workers_one_broker(tmp_path, broker):
    port = free_udp_port()
    out = tmp_path / "decoded"
    (tmp_path / "decoder.toml").write_text(
        decoder_toml(port, out, broker, "host1", network="workers = 2"))
    recorder = Recorder(broker, "mocap/#")
    notify = NotifyListener(tmp_path / "notify.sock")
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")], daemon_env(notify),
                    tmp_path / "decoder.log")
    gateways = []
    try:
        notify.wait("READY=1", 30)
        for k, clip in enumerate(CLIPS):
            text = gateway_toml(port, broker, f"board{k}", loop=False, clip=FIXTURES / clip,
                                speed=2.0)
            (tmp_path / f"gateway{k}.toml").write_text(text)
            gateways.append(start(["run", "--config", str(tmp_path / f"gateway{k}.toml")],
                                  daemon_env(None), tmp_path / f"gateway{k}.log"))
        for proc in gateways:
            proc.wait(30)
            assert proc.returncode == 0
        dec = "mocap/decoder/host1/"
        recorder.wait(lambda: len([e for e in recorder.json_on(dec + "sessions")
                                   if e["event"] == "closed"]) >= 4, 20, "4 sessions closed")
        statuses = {k: recorder.json_on(f"mocap/gateway/board{k}/status") for k in range(4)}
        streams = {}
        for k, seen in statuses.items():
            online = [s for s in seen if s.get("state") == "online"]
            assert online, f"board{k} status never seen"
            assert seen[-1] == {"state": "offline"}
            streams[online[-1]["stream"]] = CLIPS[k]  # ids: 8 hex digits everywhere
        assert len(streams) == 4
        status = last_status(recorder, dec + "status")
        assert status["workers"] == 2 and status["state"] == "online"
        closed = [e for e in recorder.json_on(dec + "sessions") if e["event"] == "closed"]
        # exactly once: one session and one file per stream, no other
        assert sorted(e["stream_id"] for e in closed) == sorted(streams)
        files = sorted(out.glob("stream-*.bvh"))
        assert len(files) == 4
        for path in files:
            summary = json.loads(path.with_suffix(".json").read_text())
            sent = resample(read_bvh(FIXTURES / streams[summary["stream_id"]]), 30.0)
            decoded = read_bvh(path)
            # whole: every frame the gateway sent, in one file, each to half a 16-bit step
            assert decoded.frames == sent.frames and summary["first_frame"] == 0
            assert_lossless(decoded.channels, sent.channels, sent.skeleton)
        wait_for(lambda: "2 workers" in " ".join(notify.lines("STATUS=")), 5, "the status")
    finally:
        for proc in [*gateways, decoder]:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(10)
        recorder.close()
        notify.close()
    assert decoder.returncode == 0


def test_senders_are_spread_over_the_workers_and_keep_theirs():
    from gateway.daemon.workers import Routes, frame, pick, unframe

    routes = Routes(2, idle_s=5.0, limit=6)
    peers = [("127.0.0.1", 40000 + k) for k in range(4)]
    first = [routes.worker(p, 0.0) for p in peers]
    assert sorted(first) == [0, 0, 1, 1]  # balanced, whatever the addresses hash to
    assert [routes.worker(p, 1.0) for p in reversed(peers)] == first[::-1]  # sticky
    routes.sweep(4.0)  # heard 3 s ago: kept
    assert len(routes.table) == 4
    routes.worker(peers[0], 5.5)
    routes.sweep(7.0)  # the three silent since t=1 give their routes up
    assert list(routes.table) == [peers[0]] and sorted(routes.load) == [0, 1]
    # a flood of new addresses: the table stops at its limit, the rest go by address hash
    flood = [("10.0.0.1", k) for k in range(100)]
    placed = [routes.worker(p, 7.0) for p in flood]
    assert len(routes.table) == 6 and routes.hashed == 95
    assert placed[10:] == [pick(p, 2) for p in flood[10:]]
    # the framing between dispatcher and worker: several records in one message, each with
    # its sender, byte for byte (a record is 2 bytes of length, then 1 + host + 2, then data)
    message = frame(b"\x01\x02payload", ("::1", 9870)) + frame(b"", ("10.0.0.7", 65535))
    assert message[:6] == b"\x00\x0f\x03::1" and message[6:8] == (9870).to_bytes(2, "big")
    out: list = []
    assert unframe(message, len(message), out) == 0
    assert out == [(b"\x01\x02payload", ("::1", 9870)), (b"", ("10.0.0.7", 65535))]
    # malformed: a length past the end, a sender longer than its record, a torn length
    for bad in (b"\x00\x09ab", b"\x00\x03\x09ab", message + b"\x00"):
        out = []
        assert unframe(bad, len(bad), out) == 1
        assert len(out) == (2 if bad.startswith(message) else 0)
    assert unframe(b"", 0, []) == 0


def test_a_dead_worker_stops_the_decoder_for_systemd_to_restart(tmp_path, broker):
    import os
    import re
    import signal
    import time

    port = free_udp_port()
    (tmp_path / "decoder.toml").write_text(
        decoder_toml(port, tmp_path / "decoded", broker, "host2", network="workers = 2"))
    notify = NotifyListener(tmp_path / "notify.sock")
    log = tmp_path / "decoder.log"
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")], daemon_env(notify),
                    log)
    try:
        notify.wait("READY=1", 30)
        pids = [int(p) for p in re.search(r"2 decoder workers: (\d+), (\d+)",
                                          log.read_text()).groups()]
        os.kill(pids[1], signal.SIGKILL)
        assert decoder.wait(10) == 1
        assert "decoder worker 1: exited; stopping" in log.read_text()
        time.sleep(0.2)
        # the other worker was stopped with it, not left behind
        assert not os.path.exists(f"/proc/{pids[0]}") or \
            "zombie" in open(f"/proc/{pids[0]}/status").read()
    finally:
        if decoder.poll() is None:
            decoder.kill()
            decoder.wait()
        notify.close()


def test_a_reload_reaches_the_workers(tmp_path):
    """SIGHUP with 2 workers: a broken file and a changed worker count are refused (the
    service runs on); a good one is checked by the dispatcher and applied by each worker: the
    sessions they hold close after the new idle timeout, new sessions go to the new output
    directory, decoded whole against the clip they were cut from."""
    import signal
    import socket
    import time

    from gateway.stream.encoder import StreamEncoder
    from gateway.stream.params import StreamParams

    port = free_udp_port()
    first, second = tmp_path / "first", tmp_path / "second"
    config = tmp_path / "decoder.toml"
    config.write_text(decoder_toml_local(port, first, idle=60.0))
    notify = NotifyListener(tmp_path / "notify.sock")
    log = tmp_path / "decoder.log"
    decoder = start(["decode", "--config", str(config)], daemon_env(notify), log)
    clip = resample(read_bvh(FIXTURES / CLIPS[0]), 30.0)
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
    encoders = [StreamEncoder(clip.skeleton, clip.fps, StreamParams(), 0x5100 + k, seed=k)
                for k in range(4)]

    def send(k: int, frames: range, end: bool = False) -> None:
        for row in clip.channels[frames.start:frames.stop]:
            for datagram in encoders[k].push(row):
                senders[k].sendto(datagram, ("127.0.0.1", port))
            time.sleep(0.002)
        if end:
            for datagram in encoders[k].flush():
                senders[k].sendto(datagram, ("127.0.0.1", port))

    def reload(text: str, expect: str, count: int = 1) -> None:
        config.write_text(text)
        decoder.send_signal(signal.SIGHUP)
        wait_for(lambda: log.read_text().count(expect) >= count, 10, repr(expect))
        assert decoder.poll() is None

    try:
        notify.wait("READY=1", 30)
        # two senders: one on each worker, their sessions open under the 60-s idle timeout
        send(0, range(0, 150))
        send(1, range(0, 150))
        wait_for(lambda: (notify.lines("STATUS=") or [""])[-1].count("1 streams") == 2, 10,
                 "a session on each worker")
        wait_for(lambda: len(list(first.glob(".stream-*.part"))) == 2, 10, "their files begun")
        reload(decoder_toml_local(port, second, idle="soon"), "reload failed")
        reload(decoder_toml_local(port, first, idle=60.0, workers=3),
               "[network] workers changed to 3: refused, 2 workers run on")
        # the rest of that file (what already ran) is applied: by the dispatcher and each worker
        wait_for(lambda: log.read_text().count(f"reloaded {config}") == 3, 10, "3 reloads")
        began = time.monotonic()
        reload(decoder_toml_local(port, second, idle=0.5), f"reloaded {config}", count=6)
        assert "reload sent to 2 workers" in log.read_text()
        # the workers' open sessions follow the new idle timeout, not the 60 s they began with
        wait_for(lambda: len(list(first.glob("stream-*.json"))) == 2, 10, "idle sessions closed")
        assert time.monotonic() - began < 10.0
        for path in first.glob("stream-*.bvh"):
            summary = json.loads(path.with_suffix(".json").read_text())
            assert summary["closed"] == "idle 0.5 s" and summary["first_frame"] == 0
            # what the encoder sent of the 150 (it holds its last block until a flush)
            decoded = read_bvh(path)
            assert 90 <= decoded.frames == summary["frames"] <= 150
            assert_lossless(decoded.channels[:90], clip.channels[:90], clip.skeleton)
        # new sessions are written where the reloaded file says, by both workers
        send(2, range(0, clip.frames), end=True)
        send(3, range(0, clip.frames), end=True)
        wait_for(lambda: len(list(second.glob("stream-*.json"))) == 2, 10, "two new sessions")
        assert not list(first.glob("stream-*5102*")) and not list(first.glob("stream-*5103*"))
        for path in sorted(second.glob("stream-*.bvh")):
            summary = json.loads(path.with_suffix(".json").read_text())
            assert summary["closed"] == "end of stream" and summary["first_frame"] == 0
            decoded = read_bvh(path)
            assert decoded.frames == clip.frames
            assert_lossless(decoded.channels, clip.channels, clip.skeleton)
        status = notify.lines("STATUS=")[-1]
        assert status.startswith("STATUS=2 workers")
    finally:
        for s in senders:
            s.close()
        if decoder.poll() is None:
            decoder.terminate()
            decoder.wait(10)
        notify.close()
    assert decoder.returncode == 0
    text = log.read_text()
    # the dispatcher and each worker logged the two reloads they applied (the broken file
    # none; the one changing the worker count applied the rest, which was what ran)
    assert text.count(f"reloaded {config}") == 6, text


def decoder_toml_local(port, out, idle, workers=2) -> str:
    idle_text = f'"{idle}"' if isinstance(idle, str) else idle
    return (f'[network]\nlisten = "127.0.0.1:{port}"\nworkers = {workers}\n'
            f'[sessions]\noutput_dir = "{out}"\nidle_timeout_s = {idle_text}\n'
            f'[log]\nstatus_interval_s = 0.1\nreport_interval_s = 30.0\n')
