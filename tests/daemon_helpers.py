"""Helpers for the daemon tests: a service-manager notify socket and daemon subprocesses."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from gateway.daemon.notify_listener import NotifyListener as _SharedListener

ROOT = Path(__file__).resolve().parents[1]


class NotifyListener(_SharedListener):
    """The package's notify listener plus a wait that fails the test on timeout."""

    def wait(self, line: str, timeout: float = 10.0) -> None:
        wait_for(lambda: line in self.lines(), timeout, f"{line!r} from {self.address}")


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
