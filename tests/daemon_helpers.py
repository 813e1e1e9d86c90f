"""Helpers for the daemon tests: a service-manager notify socket and daemon subprocesses."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


class NotifyListener:
    """Plays systemd's side of sd_notify: a datagram socket collecting ``KEY=value`` lines."""

    def __init__(self, path: Path | None = None, abstract: str | None = None) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if abstract is not None:
            self.sock.bind(b"\0" + abstract.encode())
            self.address = "@" + abstract
        else:
            self.sock.bind(str(path))
            self.address = str(path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, OSError):
                continue
            for line in data.decode().split("\n"):
                self.messages.append((time.monotonic(), line))

    def lines(self, prefix: str = "") -> list[str]:
        return [m for _, m in list(self.messages) if m.startswith(prefix)]

    def times(self, line: str) -> list[float]:
        return [t for t, m in list(self.messages) if m == line]

    def wait(self, line: str, timeout: float = 10.0) -> None:
        wait_for(lambda: line in self.lines(), timeout, f"{line!r} from {self.address}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


def wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def daemon_env(notify: NotifyListener | None, watchdog_usec: int | None = 200_000,
               **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "LISTEN_FDS",
                        "LISTEN_PID", "JOURNAL_STREAM")}
    if notify is not None:
        env["NOTIFY_SOCKET"] = notify.address
    if watchdog_usec:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def start(args: list[str], env: dict, log: Path, **kwargs) -> subprocess.Popen:
    """``mocap-gateway ARGS`` as a process with stdout and stderr to ``log``."""
    handle = open(log, "wb")
    return subprocess.Popen([sys.executable, "-m", "gateway", *args], env=env, cwd=ROOT,
                            stdout=handle, stderr=subprocess.STDOUT, **kwargs)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
