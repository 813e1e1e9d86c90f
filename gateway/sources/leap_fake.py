"""Fakes of the Leap-style hand source's two links, fed from recordings: a WebSocket server on
loopback that speaks protocol v6 like the Leap service, and a pty pair that writes JSON lines
like a USB serial device.  Both pace messages by the recording's timestamps, so the real
:class:`~gateway.sources.leap.LeapSource` code path runs against them unchanged."""

from __future__ import annotations

import json
import os
import select
import socket
import threading
import time
import tty
from pathlib import Path

from gateway.formats.leap import is_frame_message, load_json, recording_messages

#: what the service puts in its version header
FAKE_SERVICE_VERSION = "2.3.1+fake"


def recording_lines(path: str | os.PathLike) -> list[tuple[int | None, str]]:
    """``(timestamp µs or None, JSON text)`` of every message of a recording, in order, as the
    service would send them (packed frames unpacked)."""
    _, _, messages = recording_messages(load_json(path), path)
    out = []
    for _, message in messages:
        stamp = message.get("timestamp") if is_frame_message(message) else None
        out.append((stamp if isinstance(stamp, int) else None, json.dumps(message)))
    return out


class _Pacer:
    """Replays ``(timestamp, text)`` lines at their timestamps (× 1/speed), optionally looped."""

    def __init__(self, lines: list[tuple[int | None, str]], speed: float, loop: bool) -> None:
        if not lines:
            raise ValueError("nothing to replay")
        self.lines = lines
        self.speed = speed
        self.loop = loop

    def run(self, send, stop: threading.Event) -> None:
        while not stop.is_set():
            start, first = time.monotonic(), None
            for stamp, text in self.lines:
                if stamp is not None:
                    first = stamp if first is None else first
                    due = start + (stamp - first) / 1e6 / self.speed
                    if stop.wait(max(0.0, due - time.monotonic())):
                        return
                if not send(text):
                    return
            if not self.loop:
                return


class FakeLeapService:
    """A loopback WebSocket server that greets with the protocol-v6 version header and then
    replays a recording; it records what clients send (``received``).  ``stop()`` and
    ``start()`` again on the same port stand for the service restarting."""

    def __init__(self, lines: list[tuple[int | None, str]], host: str = "127.0.0.1",
                 port: int = 0, speed: float = 1.0, loop: bool = False) -> None:
        self.pacer = _Pacer(lines, speed, loop)
        self.host = host
        self.port = port or _free_port(host)
        self.received: list[dict] = []
        self.connections = 0
        self._server = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}/v6.json"

    def start(self) -> FakeLeapService:
        from websockets.sync.server import serve

        self._stop.clear()
        self._server = serve(self._handle, self.host, self.port, compression=None,
                             max_size=2**22)
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True,
                                        name="fake-leap-service")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._server is not None:
            self._server.shutdown()
            self._thread.join(timeout=5)
            self._server = None

    def _handle(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        self.connections += 1
        listener = threading.Thread(target=self._listen, args=(ws,), daemon=True)
        listener.start()

        def send(text: str) -> bool:
            try:
                ws.send(text)
            except ConnectionClosed:
                return False
            return True

        if send(json.dumps({"serviceVersion": FAKE_SERVICE_VERSION, "version": 6})):
            self.pacer.run(send, self._stop)
        # the recording is over but the service stays up: idle until the client or we leave
        while listener.is_alive() and not self._stop.wait(0.02):
            pass

    def _listen(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            for message in ws:
                self.received.append(json.loads(message))
        except (ConnectionClosed, ValueError):
            return

    def __enter__(self) -> FakeLeapService:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class FakeSerialDevice:
    """A pty pair standing for a USB serial device: the source opens ``path`` (a symlink to
    the pty's device, as udev's ``/dev/serial/by-id`` links are) and reads JSON lines.
    ``unplug()`` closes the pty (reads fail as on a pulled cable); ``plug()`` makes a new pty
    behind the same path."""

    def __init__(self, lines: list[tuple[int | None, str]], path: str | os.PathLike,
                 speed: float = 1.0, loop: bool = False) -> None:
        self.pacer = _Pacer(lines, speed, loop)
        self.path = Path(path)
        self._master: int | None = None
        self._slave: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def plug(self) -> FakeSerialDevice:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: bytes pass as a USB CDC device sends them
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        tmp = self.path.with_name(self.path.name + ".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(slave))
        tmp.replace(self.path)
        self._stop.clear()
        self._thread = threading.Thread(target=self.pacer.run, args=(self._write, self._stop),
                                        daemon=True, name="fake-leap-serial")
        self._thread.start()
        return self

    def unplug(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self.path.unlink(missing_ok=True)
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None

    def _write(self, text: str) -> bool:
        data = (text + "\n").encode()
        while data:
            if self._stop.is_set():
                return False
            try:
                written = os.write(self._master, data)
            except BlockingIOError:
                # nobody reads yet: wait for room rather than block the unplug
                select.select([], [self._master], [], 0.05)
                continue
            data = data[written:]
        return True

    def __enter__(self) -> FakeSerialDevice:
        return self.plug()

    def __exit__(self, *exc) -> None:
        self.unplug()


def _free_port(host: str) -> int:
    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]
