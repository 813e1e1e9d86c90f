"""Both services with ``[auth]``: a key file others can read stops them; a sealed stream decodes
exactly while replays, forgeries and a sender with the wrong key are refused, counted and
logged once per source address."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from wire_helpers import assert_lossless

from gateway import auth
from gateway.formats import read_bvh
from gateway.stream.transport import UdpReceiver
from gateway.testing.harness import (
    ROOT,
    NotifyListener,
    daemon_env,
    free_udp_port,
    start,
    udp_receive_errors,
    wait_for,
)

CLIP = ROOT / "tests" / "fixtures" / "cmu_60_01_short.bvh"


def _configs(tmp_path, key_file, decoder_port: int, gateway_port: int, encrypt: bool = True):
    auth_section = f'[auth]\nkey_file = "{key_file}"\nencrypt = {str(encrypt).lower()}\n'
    (tmp_path / "decoder.toml").write_text(f"""
[network]
listen = "127.0.0.1:{decoder_port}"
[sessions]
output_dir = "{tmp_path / 'decoded'}"
idle_timeout_s = 2.0
[log]
status_interval_s = 0.1
report_interval_s = 60.0
{auth_section}""")
    (tmp_path / "gateway.toml").write_text(f"""
[source]
kind = "replay"
speed = 1.0
[source.replay]
path = "{CLIP}"
[network]
destination = "127.0.0.1:{gateway_port}"
{auth_section}""")


@pytest.mark.parametrize("command, check", [("run", False), ("decode", False), ("decode", True)])
def test_a_key_file_others_can_read_stops_the_service_saying_why(tmp_path, command, check):
    key_file = tmp_path / "gateway.key"
    auth.write_key_file(key_file, auth.generate_key())
    key_file.chmod(0o640)
    _configs(tmp_path, key_file, free_udp_port(), free_udp_port())
    result = subprocess.run([sys.executable, "-m", "gateway", command, "--config",
                             str(tmp_path / ("gateway.toml" if command == "run" else
                                             "decoder.toml")), *(["--check"] if check else [])],
                            capture_output=True, text=True, cwd=ROOT, timeout=30)
    assert result.returncode == 2
    (line,) = result.stderr.strip().splitlines()
    assert "[auth] key_file" in line and "mode 0640" in line and f"chmod 600 {key_file}" in line


class ReplayingRelay:
    """Forwards every sealed datagram, then sends it again (a replay) and a forged copy."""

    def __init__(self, listen_port: int, decoder_port: int) -> None:
        self.receiver = UdpReceiver(f"127.0.0.1:{listen_port}")
        self.out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.target = ("127.0.0.1", decoder_port)
        self.stopped = threading.Event()
        self.forwarded = self.replayed = self.forged = 0
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        while not self.stopped.is_set():
            for datagram, _ in self.receiver.receive(0.05):
                self.out.sendto(datagram, self.target)
                self.forwarded += 1
                self.out.sendto(datagram, self.target)
                self.replayed += 1
                if self.forwarded % 4 == 0:
                    forged = bytearray(datagram)
                    forged[-1] ^= 1
                    self.out.sendto(bytes(forged), self.target)
                    self.forged += 1

    def close(self) -> None:
        self.stopped.set()
        self.thread.join()
        self.receiver.close()
        self.out.close()


def test_sealed_stream_decodes_exactly_and_attacks_are_refused_once_logged(tmp_path):
    key_file = tmp_path / "link.key"
    key = auth.generate_key()
    auth.write_key_file(key_file, key)
    decoder_port, relay_port = free_udp_port(), free_udp_port()
    _configs(tmp_path, key_file, decoder_port, relay_port)
    relay = ReplayingRelay(relay_port, decoder_port)
    notify = NotifyListener(tmp_path / "n.sock")
    decoder = start(["decode", "--config", str(tmp_path / "decoder.toml")], daemon_env(notify),
                    tmp_path / "decoder.log")
    errors_before = udp_receive_errors()
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind(("127.0.0.1", 0))
    rogue_address = f"127.0.0.1:{rogue.getsockname()[1]}"
    try:
        notify.wait("READY=1")
        gateway = start(["run", "--config", str(tmp_path / "gateway.toml")], daemon_env(None),
                        tmp_path / "gateway.log")
        # a sender with our key id but another secret (a wrong key file), 300 datagrams
        stranger = auth.Sealer(auth.Key(key.key_id, os.urandom(32)))
        for i in range(300):  # paced: a burst would overflow the socket buffer on a busy box
            rogue.sendto(stranger.seal(os.urandom(200)), ("127.0.0.1", decoder_port))
            if i % 25 == 24:
                time.sleep(0.01)
        assert gateway.wait(timeout=30) == 0
        wait_for(lambda: list((tmp_path / "decoded").glob("stream-*.json")), 10,
                 "the decoded session")
        decoder.send_signal(signal.SIGTERM)
        assert decoder.wait(timeout=5) == 0
    finally:
        if decoder.poll() is None:
            decoder.kill()
        relay.close()
        rogue.close()
        notify.close()
    (path,) = sorted((tmp_path / "decoded").glob("stream-*.bvh"))
    clip = read_bvh(CLIP)
    assert_lossless(read_bvh(path).channels, clip.channels, clip.skeleton)
    log = (tmp_path / "decoder.log").read_text()
    refused = [line for line in log.splitlines() if "refused (" in line]
    assert len(refused) == 2, log  # the relay's address and the rogue's, once each
    (from_rogue,) = [line for line in refused if rogue_address in line]
    assert "forged" in from_rogue and "wrong key" in from_rogue
    assert any("replayed" in line for line in refused if line != from_rogue)
    # the final counts are logged at exit: every forged and replayed datagram was refused,
    # less what the kernel itself dropped from a full socket buffer on a loaded machine
    (at_exit,) = re.findall(r"authentication at exit: (.*)", log)
    refused_total = sum(int(v) for k, v in re.findall(r"auth_(\w+)=(\d+)", at_exit)
                        if k != "accepted")
    kernel_dropped = udp_receive_errors() - errors_before
    assert refused_total >= 300 + relay.replayed + relay.forged - kernel_dropped, at_exit
    gateway_log = (tmp_path / "gateway.log").read_text()
    assert "encrypted, session" in gateway_log
