"""End to end: the gateway and decoder services as real processes on loopback."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from wire_helpers import assert_lossless, lossless_rmse_cm

from gateway.formats import read_bvh
from gateway.metrics import rmse
from gateway.skeleton.model import guess_unit_cm
from gateway.skeleton.resample import resample
from gateway.stream.channel import loss_trace
from gateway.stream.params import StreamParams
from gateway.stream.relay import LossyRelay, TraceLoss
from gateway.stream.simulate import simulate
from gateway.testing.harness import (
    CLIP,
    ROOT,
    TIME_SCALE,
    NotifyListener,
    daemon_env,
    decoder_toml,
    free_udp_port,
    gateway_toml,
    replay_source,
    start,
    wait_for,
)


def stop(proc: subprocess.Popen, limit_s: float = 2.0) -> float:
    """SIGTERM; returns how long the exit took, asserting exit status 0."""
    began = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=(limit_s + 3) * TIME_SCALE)
    took = time.monotonic() - began
    assert rc == 0
    return took


def decoded_so_far(notify: NotifyListener) -> int:
    """The largest per-stream frame count the decoder has put in STATUS=."""
    counts = [int(m) for s in notify.lines("STATUS=") for m in re.findall(r": frames (\d+)", s)]
    return max(counts, default=0)


def decoded_files(out):
    return sorted(p for p in out.glob("stream-*.bvh"))


def assert_decoded_losslessly(decoded, original_channels):
    """The daemons' default wire format decodes every channel as closely as it can when
    nothing is lost (v3: within its fine cell, 0.044°; v2: half a 16-bit step)."""
    assert_lossless(decoded, original_channels, read_bvh(CLIP).skeleton)


def test_clip_streams_through_both_services_and_sigterm_stops_them(tmp_path):
    port = free_udp_port()
    out = tmp_path / "decoded"
    (tmp_path / "decoder.toml").write_text(decoder_toml(port, out, idle=3.0))
    # twice real time (120 fps): v3's decoder costs ~2x v2's per frame, and at 4x a loaded
    # 2-core box let the kernel drop a burst of the stream at the decoder's socket
    (tmp_path / "gateway.toml").write_text(gateway_toml(port, speed=2.0))
    dec_notify = NotifyListener(tmp_path / "dec.sock")
    gw_notify = NotifyListener(abstract=f"mocap-test-{os.getpid()}-{port}")
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")],
                    daemon_env(dec_notify), tmp_path / "decoder.log")
    gateway = None
    try:
        dec_notify.wait("READY=1")
        gateway = start(["run", "--config", str(tmp_path / "gateway.toml")],
                        daemon_env(gw_notify), tmp_path / "gateway.log")
        gw_notify.wait("READY=1")
        # more than one lap of the 240-frame clip, so looping is exercised
        wait_for(lambda: decoded_so_far(dec_notify) >= 300, 15, "300 decoded frames")
        # a broken config on SIGHUP is refused and the stream goes on
        (tmp_path / "gateway.toml").write_text(gateway_toml(port, speed=2.0, stream="bogus=1"))
        gateway.send_signal(signal.SIGHUP)
        wait_for(lambda: b"reload failed" in (tmp_path / "gateway.log").read_bytes(), 5,
                 "the reload error in the gateway log")
        assert gateway.poll() is None
        # garbage at the decoder's port: counted, never fatal
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rogue:
            for junk in (b"", b"\x00" * 7, os.urandom(512), b"GET / HTTP/1.0\r\n\r\n"):
                rogue.sendto(junk, ("127.0.0.1", port))
        wait_for(lambda: any("unknown" in s for s in dec_notify.lines("STATUS=")), 5,
                 "the decoder counting the garbage")
        assert decoder.poll() is None
        assert stop(gateway) < 2.0 * TIME_SCALE
        wait_for(lambda: decoded_files(out), 5, "the decoded BVH")
        assert stop(decoder) < 2.0 * TIME_SCALE
    finally:
        for proc in (gateway, decoder):
            if proc is not None and proc.poll() is None:
                proc.kill()
        dec_notify.close()
        gw_notify.close()
    log = (tmp_path / "gateway.log").read_text()
    assert "bogus" in log and "[stream]" in log
    for notify in (dec_notify, gw_notify):
        assert "WATCHDOG=1" in notify.lines()
        assert "STOPPING=1" in notify.lines()
    assert any("frames/s" in s and "datagrams/s" in s for s in gw_notify.lines("STATUS="))
    assert any("received" in s and "lost" in s for s in dec_notify.lines("STATUS="))
    (path,) = decoded_files(out)
    decoded = read_bvh(path)
    original = read_bvh(CLIP)
    assert decoded.skeleton.names == original.skeleton.names
    assert decoded.frames >= 300
    assert decoded.frame_time == pytest.approx(original.frame_time, rel=1e-6)
    # loopback loses nothing unless the decoder fell behind and its socket overflowed
    sent = int(re.findall(r"(\d+) datagrams, [\d.]+ kB sent", log)[-1])
    got = json.loads(path.with_suffix(".json").read_text())["counters"]["datagrams"]
    assert got == sent, f"the decoder's socket dropped {sent - got} of {sent} datagrams"
    laps = np.concatenate([original.channels] * (decoded.frames // original.frames + 1))
    assert_decoded_losslessly(decoded.channels, laps[: decoded.frames])
    assert not list(out.glob(".*")), "no partial files are left behind"


@pytest.mark.parametrize("workers", [1, 2])
def test_socket_activated_decoder_reads_from_fd_3(tmp_path, workers):
    out = tmp_path / "decoded"
    (tmp_path / "decoder.toml").write_text(decoder_toml(1, out, idle=1.0).replace(  # port unused
        "[network]\n", f"[network]\nworkers = {workers}\n"))
    (tmp_path / "gateway.toml").write_text(gateway_toml(0, loop=False, speed=8.0))
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    (tmp_path / "gateway.toml").write_text(gateway_toml(port, loop=False, speed=8.0))
    notify = NotifyListener(tmp_path / "n.sock")
    # what systemd does: the socket becomes fd 3 and LISTEN_PID names the exec'd process
    shim = ("import os, sys; fd = int(sys.argv[1]); os.dup2(fd, 3); os.close(fd); "
            "os.environ['LISTEN_PID'] = str(os.getpid()); "
            "os.execv(sys.executable, [sys.executable] + sys.argv[2:])")
    decoder = subprocess.Popen(
        [sys.executable, "-c", shim, str(sock.fileno()), "-m", "gateway", "decode", "--config",
         str(tmp_path / "decoder.toml")],
        env=daemon_env(notify, LISTEN_FDS="1"), pass_fds=(sock.fileno(),), cwd=ROOT,
        stdout=open(tmp_path / "decoder.log", "wb"), stderr=subprocess.STDOUT)
    sock.close()
    try:
        notify.wait("READY=1")
        assert any(f"127.0.0.1:{port}" in s for s in notify.lines("STATUS="))
        gateway = start(["run", "--config", str(tmp_path / "gateway.toml")],
                        daemon_env(None), tmp_path / "gateway.log")
        assert gateway.wait(timeout=20 * TIME_SCALE) == 0
        wait_for(lambda: decoded_files(out), 10, "the decoded BVH")
        stop(decoder)  # exits 0; the 2-s shutdown bound is checked by the SIGTERM test
    finally:
        if decoder.poll() is None:
            decoder.kill()
        notify.close()
    assert "socket-activated" in (tmp_path / "decoder.log").read_text()
    (path,) = decoded_files(out)
    assert_decoded_losslessly(read_bvh(path).channels, read_bvh(CLIP).channels)
    summary = json.loads(path.with_suffix(".json").read_text())
    assert summary["first_frame"] == 0 and summary["frames"] == 240
    assert summary["closed"] == "end of stream" and summary["counters"]["malformed"] == 0


@pytest.mark.parametrize("problem, expected", [
    ("[stream]\ninterleave = 30\n", "unknown key 'interleave'"),
    ("[stream]\ninterleave_window = \"30\"\n", "expected an integer"),
    (None, "cannot read config"),
])
def test_config_errors_exit_2_with_one_line(tmp_path, problem, expected):
    config = tmp_path / "gateway.toml"
    if problem is not None:
        config.write_text(problem)
    result = subprocess.run([sys.executable, "-m", "gateway", "run", "--config", str(config)],
                            capture_output=True, text=True, cwd=ROOT, timeout=30 * TIME_SCALE)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert str(config) in lines[0] and expected in lines[0]


def test_lossy_relay_gives_the_rmse_simulate_predicts(tmp_path):
    """Through a relay applying simulate's own loss trace to DATA datagrams, the services'
    decoded BVH has the RMSE the simulator computes for that trace and seed."""
    loss, burst = 0.3, 12.0
    # the thesis model's bursts are heavy-tailed: over a 4-s clip (~330 DATA datagrams) many
    # seeds lose far less or far more than asked; take the first whose trace is near 30%
    seed = next(s for s in range(100) if 0.25 < loss_trace("thesis", 330, loss, burst, s).mean()
                < 0.35)
    decoder_port, relay_port = free_udp_port(), free_udp_port()
    out = tmp_path / "decoded"
    (tmp_path / "decoder.toml").write_text(decoder_toml(decoder_port, out, idle=3.0))
    (tmp_path / "gateway.toml").write_text(gateway_toml(
        relay_port, source=replay_source(4.0, loop=False, fps=30.0), stream=f"seed = {seed}"))
    relay = LossyRelay(f"127.0.0.1:{relay_port}", f"127.0.0.1:{decoder_port}",
                       TraceLoss("thesis", loss, burst, seed), spare_control=True)
    worker = threading.Thread(target=relay.run, daemon=True)
    worker.start()
    notify = NotifyListener(tmp_path / "n.sock")
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")], daemon_env(notify),
                    tmp_path / "decoder.log")
    try:
        notify.wait("READY=1")
        gateway = start(["run", "--config", str(tmp_path / "gateway.toml")], daemon_env(None),
                        tmp_path / "gateway.log")
        assert gateway.wait(timeout=30 * TIME_SCALE) == 0
        wait_for(lambda: list(out.glob("stream-*.json")), 10, "the decoded session")
        stop(decoder)  # exits 0; the 2-s shutdown bound is checked by the SIGTERM test
    finally:
        if decoder.poll() is None:
            decoder.kill()
        relay.stop()
        worker.join()
        relay.close()
        notify.close()
    (path,) = decoded_files(out)
    sent = resample(read_bvh(CLIP), 30.0)
    decoded = read_bvh(path)
    assert decoded.frames == sent.frames
    unit_cm = guess_unit_cm(sent.skeleton)[0]
    measured = rmse(sent, decoded, unit_cm=unit_cm)
    # the gateway's own parameters: the default method, a header every 0.5 s (gateway_toml),
    # whose share of the automatic budget shapes the packet plan the trace falls on
    params = StreamParams(header_interval_s=0.5)
    predicted = simulate(sent, params, loss=loss, burst=burst, loss_model="thesis", seed=seed)
    summary = relay.loss.summary()
    assert summary["loss_rate"] == pytest.approx(predicted.stats["loss_rate"], abs=0.02)
    assert summary["loss_rate"] > 0.2
    # the loss did bite: above what the wire format gives with nothing lost (v3 0.037 cm on
    # this clip at 30 fps), and an absolute bound, twice the 0.051 cm measured through this
    # trace (a decoder 8× worse, in the service and the simulator alike, fails it)
    assert predicted.stats["rmse_cm"] > 1.2 * lossless_rmse_cm(sent, params)
    assert predicted.stats["rmse_cm"] < 0.1
    assert measured == pytest.approx(predicted.stats["rmse_cm"], rel=0.05)
