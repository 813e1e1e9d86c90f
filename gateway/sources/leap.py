"""Leap-style hand source: protocol-v6 frames from the Leap service's WebSocket or as JSON lines
from a USB serial port, fitted to the two-hand skeleton.

One class, ``source = "leap"``, with ``transport = "websocket"`` (default; ``url``, the
service's ``ws://127.0.0.1:6437/v6.json``) or ``transport = "serial"`` (``port``, ``baud``).
Both transports hand the same messages to the same code path: the version header, device
events and tracking frames, one JSON object each.

``open()`` connects and then measures the person's hand (bone lengths, MCP offsets) over the
first ``calibration_frames`` frames with a hand in view; those frames are not lost, ``read()``
yields them first.  A link that drops (service restarted, cable pulled) is reopened inside
``read()`` with exponential backoff while ``state`` says ``reconnecting``; the skeleton stays
the one measured.  Malformed messages (bad JSON, missing fields, NaN, wrong types) are skipped,
counted in ``stats`` and logged.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from contextlib import ExitStack
from typing import Any

import numpy as np

from gateway.formats.leap import (
    HAND_SIDES,
    LeapFrame,
    LeapFrameError,
    frames_to_arrays,
    is_frame_message,
    parse_frame,
)
from gateway.skeleton.hand import (
    DEFAULT_CALIBRATION_FRAMES,
    HandFitter,
    HandModel,
    choose_orders,
    measure_dimensions,
)
from gateway.skeleton.model import Skeleton
from gateway.sources.base import SkeletonFrame, Source, SourceError, SourceUnavailable

log = logging.getLogger(__name__)

DEFAULT_URL = "ws://127.0.0.1:6437/v6.json"
PROTOCOL_VERSION = 6
TRANSPORTS = ("websocket", "serial")
_DEFAULT_FPS = 110.0  # the Leap service's usual rate, until calibration measured it
_SERIAL_POLL = 0.05  # s; the resolution of read(timeout) on a serial link
_ARRAY_KEYS = ("present", "palm_position", "palm_normal", "palm_direction", "joints")


class WebSocketLink:
    """The Leap service's WebSocket: the version handshake, then one JSON message per frame."""

    def __init__(self, url: str, background: bool, focused: bool, open_timeout: float) -> None:
        self.url = url
        self.background = background
        self.focused = focused
        self.open_timeout = open_timeout
        self.service_version: str | None = None
        self._ws = None
        self._context = ExitStack()

    def open(self) -> None:
        from websockets.exceptions import InvalidHandshake, InvalidURI, WebSocketException
        from websockets.sync.client import connect

        try:
            # the service is on loopback: never route through an HTTP proxy from the environment
            connection = connect(self.url, open_timeout=self.open_timeout, close_timeout=1.0,
                                 proxy=None, compression=None, max_size=2**22)
        except InvalidURI as exc:
            raise SourceError(f"leap: bad WebSocket url {self.url!r}: {exc}") from None
        except (OSError, TimeoutError, InvalidHandshake, WebSocketException) as exc:
            raise SourceUnavailable(f"leap: cannot connect to {self.url}: {exc}") from None
        # entered as a context (what websockets >= 17.1 asks for); close() leaves it
        self._ws = self._context.enter_context(connection)
        try:
            header = json.loads(self.recv(self.open_timeout))
        except (TimeoutError, ValueError) as exc:
            self.close()
            raise SourceUnavailable(f"leap: {self.url} sent no version header: {exc}") from None
        if not isinstance(header, dict) or "version" not in header:
            self.close()
            raise SourceUnavailable(f"leap: {self.url}: expected the version header first, got "
                                    f"{str(header)[:60]}")
        if header["version"] != PROTOCOL_VERSION:
            self.close()
            raise SourceError(f"leap: {self.url} speaks protocol version {header['version']}, "
                              f"this source reads {PROTOCOL_VERSION}")
        self.service_version = header.get("serviceVersion")
        # what leapjs sends once the protocol is chosen: no gestures, and whether we want
        # frames while another application has the focus
        self._send({"enableGestures": False})
        self._send({"background": self.background})
        self._send({"focused": self.focused})

    def _send(self, message: dict) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(json.dumps(message))
        except (ConnectionClosed, OSError) as exc:
            raise SourceUnavailable(f"leap: {self.url} closed: {exc}") from None

    def recv(self, timeout: float | None) -> str:
        from websockets.exceptions import ConnectionClosed

        try:
            data = self._ws.recv(timeout=timeout)
        except ConnectionClosed as exc:
            raise SourceUnavailable(f"leap: {self.url} closed: {exc}") from None
        return data if isinstance(data, str) else data.decode("utf-8", errors="replace")

    def close(self) -> None:
        if self._ws is not None:
            try:
                self._context.close()
            except Exception:  # closing a dead socket must never take the daemon down
                log.debug("leap: error closing %s", self.url, exc_info=True)
            self._ws = None


class SerialLink:
    """A USB serial device sending the same JSON messages, one per line."""

    def __init__(self, port: str, baud: int) -> None:
        self.port = port
        self.baud = baud
        self.service_version: str | None = None
        self._serial = None
        self._buffer = bytearray()

    def open(self) -> None:
        import serial

        try:
            # a fixed short timeout: changing it per read would reconfigure the tty every time
            self._serial = serial.serial_for_url(self.port, baudrate=self.baud,
                                                 timeout=_SERIAL_POLL)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SourceUnavailable(f"leap: cannot open serial port {self.port}: {exc}") from None
        self._buffer.clear()

    def recv(self, timeout: float | None) -> str:
        import serial

        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            end = self._buffer.find(b"\n")
            if end >= 0:
                line = bytes(self._buffer[:end])
                del self._buffer[:end + 1]
                text = line.decode("utf-8", errors="replace").strip()
                if text:
                    return text
                continue
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise TimeoutError(f"leap: no line from {self.port} in {timeout:.3g} s")
            try:
                chunk = self._serial.read(max(1, self._serial.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise SourceUnavailable(f"leap: serial port {self.port} went away: {exc}") from None
            self._buffer += chunk

    def close(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except Exception:  # an unplugged port may fail to close; it is gone either way
                log.debug("leap: error closing %s", self.port, exc_info=True)
            self._serial = None


class LeapSource(Source):
    """Two hands from a Leap-style device, as frames over the fitted hand skeleton.

    ``SkeletonFrame.valid`` is True when every hand measured at calibration is tracked in the
    frame; ``info["hands_valid"]`` says it per hand, ``info["hand_ids"]`` gives the service's
    ids.  A hand out of view holds its last pose (see :class:`HandFitter`).
    """

    kind = "leap"

    def __init__(self, transport: str = "websocket", url: str = DEFAULT_URL,
                 port: str | None = None, baud: int = 115200, background: bool = True,
                 focused: bool = True, calibration_frames: int = DEFAULT_CALIBRATION_FRAMES,
                 calibration_timeout: float = 10.0, open_timeout: float = 3.0,
                 backoff_initial: float = 0.25, backoff_max: float = 8.0,
                 nominal_fps: float | None = None, model: HandModel | None = None) -> None:
        if transport not in TRANSPORTS:
            raise SourceError(f"leap: transport must be one of {', '.join(TRANSPORTS)}, "
                              f"got {transport!r}")
        if transport == "serial" and not port:
            raise SourceError("leap: transport 'serial' needs a port (e.g. /dev/ttyACM0)")
        if calibration_frames < 1:
            raise SourceError(f"leap: calibration_frames must be >= 1, got {calibration_frames}")
        if not 0 < backoff_initial <= backoff_max:
            raise SourceError("leap: need 0 < backoff_initial <= backoff_max, got "
                              f"{backoff_initial} and {backoff_max}")
        self.transport = transport
        self.url = url
        self.port = port
        self.baud = int(baud)
        self.calibration_frames = int(calibration_frames)
        self.calibration_timeout = float(calibration_timeout)
        self.backoff_initial = float(backoff_initial)
        self.backoff_max = float(backoff_max)
        # measured over the calibration frames unless given; the services run at 30..115 fps
        self._nominal_fps = float(nominal_fps) if nominal_fps else None
        if transport == "websocket":
            self._link: WebSocketLink | SerialLink = WebSocketLink(url, background, focused,
                                                                   open_timeout)
        else:
            self._link = SerialLink(port, self.baud)
        self._model = model
        self._fitter = HandFitter(model) if model is not None else None
        self._connected = False
        self._state = "closed"
        self._pending: deque[LeapFrame] = deque()
        self._backoff = self.backoff_initial
        self._next_attempt = 0.0
        self.stats: dict[str, int] = {"frames": 0, "malformed": 0, "events": 0,
                                      "reconnects": 0, "link_losses": 0}
        self.last_error: str | None = None
        self.device_streaming: bool | None = None

    # -- Source interface ------------------------------------------------------------------
    @property
    def skeleton(self) -> Skeleton:
        if self._model is None:
            raise SourceError("leap: the hand skeleton is measured in open(); call it first")
        return self._model.skeleton

    @property
    def model(self) -> HandModel | None:
        return self._model

    @property
    def nominal_fps(self) -> float:
        return self._nominal_fps if self._nominal_fps else _DEFAULT_FPS

    @property
    def state(self) -> str:
        if self._state == "open" and self.device_streaming is False:
            return "no-device"  # the service is up but says its device is unplugged
        return self._state

    def open(self) -> None:
        self._state = "connecting"
        try:
            self._connect()
        except SourceUnavailable:
            self._state = "reconnecting" if self._model is not None else "closed"
            raise
        if self._model is None:
            self._state = "calibrating"
            self._calibrate()
        self._state = "open"

    def read(self, timeout: float | None = None) -> SkeletonFrame | None:
        if self._fitter is None:
            raise SourceError("leap: read() before open()")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._pending:
                return self._skeleton_frame(self._pending.popleft())
            frame = self._next_frame(deadline)
            if frame is not None:
                return self._skeleton_frame(frame)

    def close(self) -> None:
        self._link.close()
        self._connected = False
        self._state = "closed"

    # -- internals -------------------------------------------------------------------------
    def _connect(self) -> None:
        self._link.open()
        self._connected = True
        self._backoff = self.backoff_initial

    def _calibrate(self) -> None:
        deadline = time.monotonic() + self.calibration_timeout
        frames: list[LeapFrame] = []
        with_hand = 0
        while with_hand < self.calibration_frames:
            try:
                frame = self._next_frame(deadline)
            except (TimeoutError, SourceUnavailable) as exc:
                self.close()
                raise SourceUnavailable(
                    f"leap: measuring the hand needs {self.calibration_frames} frames with a hand "
                    f"in view; got {with_hand} before: {exc}") from None
            if frame is None:
                continue
            frames.append(frame)
            with_hand += bool(frame.hands)
        arrays = frames_to_arrays(frames)
        args = [arrays[k] for k in _ARRAY_KEYS]
        self._model = choose_orders(measure_dimensions(*args, frames=self.calibration_frames),
                                    *args)
        self._fitter = HandFitter(self._model)
        self._pending.extend(frames)
        span_us = frames[-1].timestamp_us - frames[0].timestamp_us
        if self._nominal_fps is None and len(frames) > 1 and span_us > 0:
            self._nominal_fps = (len(frames) - 1) / (span_us / 1e6)

    def _next_frame(self, deadline: float | None) -> LeapFrame | None:
        """The next tracking frame off the link, reconnecting as needed; ``None`` when the
        message was not a frame (or was malformed).  Raises TimeoutError or
        SourceUnavailable when ``deadline`` passes first."""
        if not self._connected:
            self._reconnect(deadline)
        remaining = None if deadline is None else max(0.0, deadline - time.monotonic())
        try:
            text = self._link.recv(remaining)
        except SourceUnavailable as exc:
            self._lost(str(exc))
            return None
        return self._handle(text)

    def _handle(self, text: str) -> LeapFrame | None:
        try:
            message = json.loads(text)
        except ValueError as exc:
            return self._malformed(f"not JSON ({exc})", text)
        if is_frame_message(message):
            try:
                frame = parse_frame(message)
            except LeapFrameError as exc:
                return self._malformed(str(exc), text)
            return frame
        if isinstance(message, dict) and "event" in message:
            self.stats["events"] += 1
            event = message["event"]
            state = event.get("state") if isinstance(event, dict) else None
            if isinstance(state, dict) and "streaming" in state:  # v6 "deviceEvent"
                self.device_streaming = bool(state["streaming"])
            elif isinstance(state, bool) and event.get("type") == "deviceConnect":  # v1..v5
                self.device_streaming = state
            else:
                return None
            log.info("leap: device %s", "streaming" if self.device_streaming else "stopped")
            return None
        if isinstance(message, dict) and "version" in message:
            return None  # a serial device may repeat the header after a reset
        return self._malformed("neither a frame, an event nor the version header", text)

    def _malformed(self, why: str, text: str) -> None:
        self.stats["malformed"] += 1
        self.last_error = why
        if self.stats["malformed"] <= 10 or self.stats["malformed"] % 1000 == 0:
            log.warning("leap: skipped malformed message #%d: %s: %.80s",
                        self.stats["malformed"], why, text)
        return None

    def _lost(self, why: str) -> None:
        log.warning("%s; reconnecting", why)
        self.stats["link_losses"] += 1
        self.last_error = why
        self._link.close()
        self._connected = False
        self._state = "reconnecting"
        self._next_attempt = time.monotonic() + self._backoff

    def _reconnect(self, deadline: float | None) -> None:
        while True:
            now = time.monotonic()
            if deadline is not None and now >= deadline:
                raise SourceUnavailable(f"leap: still reconnecting ({self.last_error})")
            wait = self._next_attempt - now
            if wait > 0:
                time.sleep(wait if deadline is None else min(wait, max(0.0, deadline - now)))
                continue
            try:
                self._connect()
            except SourceUnavailable as exc:
                self.last_error = str(exc)
                self._backoff = min(self._backoff * 2, self.backoff_max)
                self._next_attempt = time.monotonic() + self._backoff
                continue
            self.stats["reconnects"] += 1
            log.info("leap: reconnected to %s", self.url if self.transport == "websocket"
                     else self.port)
            if self._state == "reconnecting":
                self._state = "open"
            return

    def _skeleton_frame(self, frame: LeapFrame) -> SkeletonFrame:
        arrays = frames_to_arrays([frame])
        channels, valid = self._fitter.fit(*(arrays[k] for k in _ARRAY_KEYS))
        self.stats["frames"] += 1
        measured = np.array(self._model.measured_sides)
        info: dict[str, Any] = {
            "frame_id": frame.frame_id,
            "hands_valid": {side: bool(valid[0, s]) for s, side in enumerate(HAND_SIDES)},
            "hand_ids": {side: frame.hands[side].hand_id
                         for side in HAND_SIDES if side in frame.hands},
        }
        return SkeletonFrame(timestamp=frame.timestamp_us / 1e6, channels=channels[0],
                             valid=bool(valid[0][measured].all()), info=info)
