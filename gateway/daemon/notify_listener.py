"""The service manager's side of sd_notify, for tests and tools that run the daemons."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path


class NotifyListener:
    """Plays systemd's side of sd_notify: a datagram socket collecting ``KEY=value`` lines
    with their arrival times.  ``abstract`` binds an abstract-namespace name instead of a
    path (``NOTIFY_SOCKET=@name``)."""

    def __init__(self, path: Path | str | None = None, abstract: str | None = None) -> None:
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
            now = time.monotonic()
            self.messages.extend((now, line) for line in data.decode().split("\n"))

    def lines(self, prefix: str = "") -> list[str]:
        return [m for _, m in list(self.messages) if m.startswith(prefix)]

    def times(self, line: str) -> list[float]:
        return [t for t, m in list(self.messages) if m == line]

    def last_status(self) -> str:
        status = self.lines("STATUS=")
        return status[-1] if status else ""

    def close(self) -> None:
        """Stop listening; safe to call twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join()
        self.sock.close()
