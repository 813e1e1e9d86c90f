"""A fleet on loopback: 4 gateways replaying different clips, one decoder with 2 worker
processes, one mosquitto: every stream decoded exactly once, whole, in one file; the broker
sees every daemon's status."""

from __future__ import annotations

import json

import pytest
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


def test_the_kernel_steers_each_stream_to_socket_id_mod_n():
    """A SO_REUSEPORT group of 3 on loopback with the steering program: real datagrams of wire
    v1, v2 and v3 reach socket (stream id % 3), the id read back by the packet parser (the
    independent reference for the offset); [auth] envelopes, encrypted or not, reach socket
    (salt's first word % 3); short and foreign datagrams are each received exactly once."""
    import os
    import socket
    import time

    from gateway.auth import Sealer, generate_key
    from gateway.daemon.workers import steer
    from gateway.stream.encoder import StreamEncoder
    from gateway.stream.packet import peek_stream_id
    from gateway.stream.params import StreamParams
    from gateway.stream.transport import reuseport_group

    clip = resample(read_bvh(FIXTURES / CLIPS[0]), 30.0)
    group = reuseport_group("127.0.0.1:0", 3)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        steer(group)
        for sock in group:
            sock.setblocking(False)
        address = group[0].getsockname()
        expected: dict[bytes, int] = {}
        for k, method in enumerate(("interleaved", "v2", "v3", "v2", "v3", "interleaved")):
            encoder = StreamEncoder(clip.skeleton, clip.fps, StreamParams(method=method),
                                    0x7000 + 37 * k, seed=k)
            datagrams = [d for row in clip.channels[:12] for d in encoder.push(row)]
            datagrams += encoder.header_datagrams()[:1]
            for d in datagrams[:20]:
                assert peek_stream_id(d) == 0x7000 + 37 * k
                expected[d] = (0x7000 + 37 * k) % 3
        plain = list(expected)[:40]
        for k in range(6):
            sealer = Sealer(generate_key(9), encrypt=k % 2 == 0)
            for d in plain[k::6][:3]:
                sealed = sealer.seal(d)
                expected[sealed] = int.from_bytes(sealer.salt[:4], "big") % 3
        assert len(set(expected.values())) == 3
        foreign = [b"", b"MG", b"MA\x02\x00\x00\x01abc", os.urandom(60), b"GET / HTTP/1.1\r\n"]
        for d in list(expected) + foreign:
            tx.sendto(d, address)
        got: list[list[bytes]] = [[], [], []]
        end = time.monotonic() + 5.0
        while sum(map(len, got)) < len(expected) + len(foreign) and time.monotonic() < end:
            for k, sock in enumerate(group):
                try:
                    got[k].append(sock.recv(2048))
                except BlockingIOError:
                    time.sleep(0.001)
        for k, received in enumerate(got):
            ours = [d for d in received if d in expected]
            assert ours and all(expected[d] == k for d in ours), f"socket {k}"
        others = sorted(d for received in got for d in received if d not in expected)
        assert others == sorted(foreign)  # each once, on whichever socket the hash chose
    finally:
        tx.close()
        for sock in group:
            sock.close()


def test_what_a_full_socket_dropped_is_counted_per_socket_of_the_group():
    """The status's socket_full: the kernel's drop count of each socket (/proc/net/udp),
    against what was sent and not received on loopback, where nothing else loses a datagram."""
    import socket
    import struct
    import time

    from gateway.daemon.workers import steer
    from gateway.stream.transport import reuseport_group, socket_drops

    group = reuseport_group("127.0.0.1:0", 2, receive_buffer_bytes=4096)  # the kernel's least
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        steer(group)
        assert socket_drops(group) == [0, 0]
        datagram = b"MG\x02\x04" + struct.pack(">I", 0x5101) + bytes(400)  # to socket 1
        for _ in range(300):
            tx.sendto(datagram, group[0].getsockname())
        time.sleep(0.05)
        group[1].setblocking(False)
        received = 0
        while True:
            try:
                group[1].recv(1024)
            except BlockingIOError:
                break
            received += 1
        assert 0 < received < 300
        assert socket_drops(group) == [0, 300 - received]
    finally:
        tx.close()
        for sock in group:
            sock.close()
    assert socket_drops(group) == [None, None]  # closed: not listed


def test_a_second_group_on_a_port_in_use_is_refused_not_joined():
    import errno
    import socket

    from gateway.stream.transport import reuseport_group

    first = reuseport_group("127.0.0.1:0", 2)
    plain = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    plain.bind(("127.0.0.1", 0))
    try:
        for port in (first[0].getsockname()[1], plain.getsockname()[1]):
            try:
                reuseport_group(f"127.0.0.1:{port}", 2)
            except OSError as exc:
                assert exc.errno == errno.EADDRINUSE
            else:
                raise AssertionError(f"a group joined port {port}, in use")
    finally:
        plain.close()
        for sock in first:
            sock.close()


def test_a_killed_worker_comes_back_on_its_socket_with_its_streams(tmp_path):
    """Steered, 2 workers, 4 streams (ids 0x5100..0x5103: even ones on worker 0): worker 1 is
    SIGKILLed mid-stream and forked again on its socket; its streams' later datagrams reach the
    new worker 1 (the session it opens at their next header is its, never worker 0's), worker
    0's streams end whole in one file each.  Dying a third time within the window stops the
    service (exit 1), worker 0 with it."""
    import os
    import re
    import signal
    import socket
    import time

    import numpy as np

    from gateway.stream.encoder import StreamEncoder
    from gateway.stream.params import StreamParams

    port = free_udp_port()
    out = tmp_path / "decoded"
    (tmp_path / "decoder.toml").write_text(decoder_toml_local(port, out, idle=60.0))
    notify = NotifyListener(tmp_path / "notify.sock")
    log = tmp_path / "decoder.log"
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")], daemon_env(notify),
                    log)
    clip = resample(read_bvh(FIXTURES / CLIPS[0]), 30.0)
    laps = np.concatenate([clip.channels] * 2)  # 240 frames: headers at every 30
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
    encoders = [StreamEncoder(clip.skeleton, clip.fps, StreamParams(), 0x5100 + k, seed=k)
                for k in range(4)]

    def send(frames: range, end: bool = False) -> None:
        for row in laps[frames.start:frames.stop]:
            for sock, encoder in zip(senders, encoders, strict=True):
                for datagram in encoder.push(row):
                    sock.sendto(datagram, ("127.0.0.1", port))
            time.sleep(0.002)
        for sock, encoder in zip(senders, encoders, strict=True):
            for datagram in encoder.flush() if end else ():
                sock.sendto(datagram, ("127.0.0.1", port))

    def worker_pids() -> list[int]:
        found = re.findall(r"2 decoder workers \(steered\): (\d+), (\d+)", log.read_text())
        return [int(p) for p in found[-1]]

    def restarted(count: int) -> bool:
        return log.read_text().count("decoder worker 1: exited (status -9); forked again") \
            >= count

    try:
        notify.wait("READY=1", 30)
        first = worker_pids()
        send(range(0, 90))
        wait_for(lambda: all(list(out.glob(f".stream-{0x5100 + k:08x}-*.part")) for k in (1, 3)),
                 20, "worker 1's two session files begun")
        os.kill(first[1], signal.SIGKILL)
        wait_for(lambda: restarted(1), 10, "worker 1 forked again")
        new = int(re.search(r"forked again as (\d+)", log.read_text()).group(1))
        assert new != first[1] and os.path.exists(f"/proc/{first[0]}")
        send(range(90, 240), end=True)
        wait_for(lambda: len(list(out.glob("stream-*.json"))) >= 4, 20, "four sessions closed")
        text = log.read_text()
        for k in range(4):
            opened = re.findall(rf"gateway\.decoder\.worker(\d): stream {0x5100 + k:08x}: "
                                "new session", text)
            assert set(opened) == {str(k % 2)}, (k, opened)  # only ever its own worker
            assert len(opened) == 1 + k % 2  # worker 1's streams: before and after the kill
        for path in sorted(out.glob("stream-*.bvh")):
            summary = json.loads(path.with_suffix(".json").read_text())
            assert summary["closed"] == "end of stream"
            stream = int(summary["stream_id"], 16) - 0x5100
            decoded = read_bvh(path)
            start_at = summary["first_frame"]
            if stream % 2 == 0:  # worker 0's: whole, in one file
                assert start_at == 0 and decoded.frames == 240
            else:  # worker 1's: from a header its new process read (queued ones too), on
                assert 0 < start_at <= 150 and start_at + decoded.frames == 240
            assert_lossless(decoded.channels, laps[start_at:], clip.skeleton)
        # the killed sessions' frames stay in hidden parts, finished at the next start
        assert len(list(out.glob(".stream-*.part"))) == 2
        os.kill(new, signal.SIGKILL)
        wait_for(lambda: restarted(2), 10, "worker 1 forked again, twice")
        third = int(re.findall(r"forked again as (\d+)", log.read_text())[-1])
        os.kill(third, signal.SIGKILL)
        assert decoder.wait(10) == 1
        assert "decoder worker 1: exited (status -9), 3 times in 30 s; stopping" in \
            log.read_text()
        time.sleep(0.2)
        assert not os.path.exists(f"/proc/{first[0]}") or \
            "zombie" in open(f"/proc/{first[0]}/status").read()
    finally:
        shut_down(decoder, senders, notify)


def test_sealed_streams_are_steered_by_salt_and_each_worker_keeps_its_replay_windows(tmp_path):
    """[auth] with 2 steered workers: the stream ids hide in the (encrypted) payload, so the
    salt steers; 4 sealed streams decode whole, each opened by worker (salt % 2) only, and at a
    clean stop each worker's replay state file holds exactly the sessions it opened."""
    import socket
    import time

    from gateway import auth
    from gateway.stream.authlink import LinkSealer, stream_max_payload
    from gateway.stream.encoder import StreamEncoder
    from gateway.stream.params import StreamParams

    key = auth.generate_key(0x77)
    auth.write_key_file(tmp_path / "link.key", key)
    port = free_udp_port()
    out = tmp_path / "decoded"
    (tmp_path / "decoder.toml").write_text(
        decoder_toml_local(port, out, idle=60.0)
        + f'[auth]\nkey_file = "{tmp_path / "link.key"}"\n')
    # two sessions on each worker: random salts, drawn until each parity has two (the odds
    # that 64 draws leave a parity short are 2⁻⁵⁸)
    by_worker: list[list] = [[], []]
    for _ in range(64):
        sealer = LinkSealer(key)
        if len(by_worker[sealer.session % 2]) < 2:
            by_worker[sealer.session % 2].append(sealer)
    sealers = by_worker[0] + by_worker[1]
    assert len(sealers) == 4
    notify = NotifyListener(tmp_path / "notify.sock")
    log = tmp_path / "decoder.log"
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")], daemon_env(notify),
                    log)
    clip = resample(read_bvh(FIXTURES / CLIPS[2]), 30.0)
    params = StreamParams(max_payload=stream_max_payload(True))
    encoders = [StreamEncoder(clip.skeleton, clip.fps, params, 0x8100 + k, seed=k)
                for k in range(4)]
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
    try:
        notify.wait("READY=1", 30)
        for row in [*clip.channels, None]:
            for sock, encoder, sealer in zip(senders, encoders, sealers, strict=True):
                plain = encoder.push(row) if row is not None else encoder.flush()
                for datagram in sealer.seal(plain):
                    sock.sendto(datagram, ("127.0.0.1", port))
            time.sleep(0.002)
        wait_for(lambda: len(list(out.glob("stream-*.json"))) >= 4, 20, "four sessions closed")
        decoder.terminate()
        assert decoder.wait(10) == 0
    finally:
        shut_down(decoder, senders, notify)
    text = log.read_text()
    assert "2 decoder workers (steered)" in text
    for k, sealer in enumerate(sealers):
        worker = sealer.session % 2
        assert f"worker{worker}: stream {0x8100 + k:08x}: new session" in text
        assert f"worker{1 - worker}: stream {0x8100 + k:08x}" not in text
    for path in sorted(out.glob("stream-*.bvh")):
        summary = json.loads(path.with_suffix(".json").read_text())
        assert summary["first_frame"] == 0 and summary["closed"] == "end of stream"
        assert_lossless(read_bvh(path).channels, clip.channels, clip.skeleton)
    for worker in (0, 1):
        state = json.loads((out / f".auth-replay-worker{worker}.json").read_text())
        assert state["clean"] is True
        # (a sealer's session number is its salt's first 4 bytes)
        assert sorted(int(r["salt"][:8], 16) for r in state["sessions"]) == \
            sorted(s.session for s in by_worker[worker])


def test_workers_stop_when_their_service_process_is_killed(tmp_path):
    """SIGKILL to the service process (outside systemd, which kills the whole unit): its
    workers get SIGTERM from the kernel and exit, leaving neither processes nor the port."""
    import os
    import re
    import signal

    from gateway.stream.transport import reuseport_group

    port = free_udp_port()
    (tmp_path / "decoder.toml").write_text(decoder_toml_local(port, tmp_path / "out", idle=5.0))
    notify = NotifyListener(tmp_path / "notify.sock")
    log = tmp_path / "decoder.log"
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")], daemon_env(notify),
                    log)
    pids: list[int] = []

    def gone(pid: int) -> bool:
        try:
            return "zombie" in open(f"/proc/{pid}/status").read().lower()
        except OSError:
            return True

    try:
        notify.wait("READY=1", 30)
        pids = [int(p) for p in re.search(r"2 decoder workers \(steered\): (\d+), (\d+)",
                                          log.read_text()).groups()]
        decoder.kill()
        decoder.wait(10)
        wait_for(lambda: all(gone(p) for p in pids), 10, "the workers gone")
        for sock in reuseport_group(f"127.0.0.1:{port}", 2):  # the port is free again
            sock.close()
    finally:
        if decoder.poll() is None:
            decoder.kill()
            decoder.wait()
        for pid in pids:
            if not gone(pid):
                os.kill(pid, signal.SIGKILL)
        notify.close()


@pytest.mark.parametrize("passed", [1, 2])
def test_socket_activated_workers_steer_on_the_units_sockets_or_dispatch_from_one(tmp_path,
                                                                                   passed):
    """What systemd passes: one socket (workers = 2 dispatched from it) or a ReusePort=yes
    unit's two (workers = the sockets, steered); 4 streams decoded exactly once, whole, each
    on one worker."""
    import socket
    import subprocess
    import sys
    import time

    from gateway.stream.encoder import StreamEncoder
    from gateway.stream.params import StreamParams
    from gateway.stream.transport import reuseport_group

    out = tmp_path / "decoded"
    (tmp_path / "decoder.toml").write_text(decoder_toml_local(1, out, idle=60.0, workers=2))
    if passed == 1:
        group = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM)]
        group[0].bind(("127.0.0.1", 0))
    else:
        group = reuseport_group("127.0.0.1:0", passed)
    port = group[0].getsockname()[1]
    notify = NotifyListener(tmp_path / "n.sock")
    # what systemd does: the sockets become fds 3, 4... and LISTEN_PID names the exec'd process
    # (moved above 100 first, so that no dup2 overwrites a socket still to be placed)
    shim = ("import fcntl, os, sys; "
            "fds = [fcntl.fcntl(int(f), fcntl.F_DUPFD, 100) for f in sys.argv[1].split(',')]; "
            "[os.dup2(fd, 3 + k) for k, fd in enumerate(fds)]; [os.close(fd) for fd in fds]; "
            "os.environ['LISTEN_PID'] = str(os.getpid()); "
            "os.execv(sys.executable, [sys.executable] + sys.argv[2:])")
    fds = [s.fileno() for s in group]
    decoder = subprocess.Popen(
        [sys.executable, "-c", shim, ",".join(map(str, fds)), "-m", "gateway", "decode",
         "--config", str(tmp_path / "decoder.toml")],
        env=daemon_env(notify, LISTEN_FDS=str(passed)), pass_fds=fds, cwd=ROOT,
        stdout=open(tmp_path / "decoder.log", "wb"), stderr=subprocess.STDOUT)
    for sock in group:
        sock.close()
    clip = resample(read_bvh(FIXTURES / CLIPS[0]), 30.0)
    senders = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
    encoders = [StreamEncoder(clip.skeleton, clip.fps, StreamParams(), 0x6100 + k, seed=k)
                for k in range(4)]
    try:
        notify.wait("READY=1", 30)
        for row in clip.channels:
            for sock, encoder in zip(senders, encoders, strict=True):
                for datagram in encoder.push(row):
                    sock.sendto(datagram, ("127.0.0.1", port))
            time.sleep(0.002)
        for sock, encoder in zip(senders, encoders, strict=True):
            for datagram in encoder.flush():
                sock.sendto(datagram, ("127.0.0.1", port))
        wait_for(lambda: len(list(out.glob("stream-*.json"))) >= 4, 20, "four sessions closed")
        time.sleep(0.3)  # a fifth (a stream split over two workers) would show by now
        decoder.terminate()
        assert decoder.wait(10) == 0
    finally:
        shut_down(decoder, senders, notify)
    text = (tmp_path / "decoder.log").read_text()
    mode = "dispatched" if passed == 1 else "steered"
    assert f"2 decoder workers ({mode})" in text and "socket-activated fd" in text
    files = sorted(out.glob("stream-*.bvh"))
    assert sorted(json.loads(p.with_suffix(".json").read_text())["stream_id"] for p in files) \
        == [f"{0x6100 + k:08x}" for k in range(4)]
    for path in files:
        summary = json.loads(path.with_suffix(".json").read_text())
        assert summary["first_frame"] == 0 and summary["closed"] == "end of stream"
        decoded = read_bvh(path)
        assert decoded.frames == clip.frames
        assert_lossless(decoded.channels, clip.channels, clip.skeleton)
    if passed == 2:  # steered: stream id % 2 chose the worker
        for k in range(4):
            assert f"worker{k % 2}: stream {0x6100 + k:08x}: new session" in text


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


def shut_down(decoder, senders, notify) -> None:
    """A test's teardown after streaming to the decoder it started: the senders' sockets
    closed, the decoder killed if it still runs (a failed test must not leave it), the
    notify socket closed."""
    for sock in senders:
        sock.close()
    if decoder.poll() is None:
        decoder.kill()
        decoder.wait()
    notify.close()


def decoder_toml_local(port, out, idle, workers=2) -> str:
    idle_text = f'"{idle}"' if isinstance(idle, str) else idle
    return (f'[network]\nlisten = "127.0.0.1:{port}"\nworkers = {workers}\n'
            f'[sessions]\noutput_dir = "{out}"\nidle_timeout_s = {idle_text}\n'
            f'[log]\nstatus_interval_s = 0.1\nreport_interval_s = 30.0\n')
