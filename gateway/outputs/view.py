"""The live view: a web page served by the decoder showing every live stream as a 3D skeleton,
its loss figures and events, and the finished sessions for playback (README "Live view").

The decoder's loop only leaves its newest frames in a short per-stream ring (bounded, never
waits); the server runs in its own thread with its own asyncio loop (``websockets``: the
WebSocket and, through ``process_request``, the page's static files from memory).  Each browser
gets at most ``max_fps`` poses a second per stream, played out in order from that ring and
never more than ``PLAYOUT_LAG`` frames behind, several frames a message (one message every
``MESSAGE_INTERVAL_S``: a wakeup costs more than the poses it sends; the page plays them out on
its own clock at the frames' times), so a slow browser skips frames instead of
queueing them.  Every message is written to the browser's socket at once (no task, no wakeup
of its own); one whose socket stops draining for ``SEND_TIMEOUT_S`` (its buffer held at
``WRITE_LIMIT_BYTES``) or whose unsent messages would pass ``CLIENT_BUFFER_BYTES`` is
dropped.  Everything a
browser sends is bounded (``MAX_MESSAGE_BYTES``, ``MAX_QUEUE``, a token bucket) and a bad
message is refused and counted.  A page names its browser tab (``?tab=``, kept in the tab's
``sessionStorage``): its new connection replaces the tab's older one, which a browser may keep
open for many seconds after a reload, so reloads never count against ``max_clients``.

Binary messages (little-endian), see the README for the JSON ones::

    poses: records of u8 kind=1, u8 version=2, u16 joints J, u32 stream, u32 frame,
          f32 delay_s (capture to this send), u16 channels C, u16 0, f32[C] decoded channels
          (the skeleton message's channel order, the file's units), u8[J] marks (0 received,
          1 repaired, 2 interpolated), zeros to a multiple of 4 bytes; up to
          ``frames_per_message`` records per stream, in frame order
    clip: u8 kind=2, u8 version=2, u16 joints J, u32 request, u32 frames F, f32 fps,
          f32[F][J][3] positions (cm)
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import json
import logging
import math
import re
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from itertools import repeat
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed, InvalidState
from websockets.http11 import Request, Response
from websockets.protocol import State

from gateway.config import ViewSettings, parse_address
from gateway.errors import GatewayError
from gateway.formats.events import MAX_EVENT_BYTES, parse_event
from gateway.outputs import Output
from gateway.outputs.viewstats import LossMeter, shown_counters
from gateway.skeleton.kinematics import forward_kinematics
from gateway.skeleton.model import Skeleton, guess_unit_cm
from gateway.stream.packet import peek_send_position

log = logging.getLogger("gateway.view")

PROTOCOL = 2
POSE, CLIP = 1, 2
_POSE_TAIL = struct.Struct("<IfHH")  # after u8 kind, u8 version, u16 J, u32 stream
_CLIP_HEAD = struct.Struct("<BBHIIf")
#: The largest message a browser may send, and how many may wait unread.
MAX_MESSAGE_BYTES = 4096
MAX_QUEUE = 4
#: A browser's unsent bytes above which it gets no poses (it skips them), and websockets' own
#: high-water mark (its pings and closes wait above it).
WRITE_LIMIT_BYTES = 1 << 20
#: A browser whose unsent bytes stay above ``WRITE_LIMIT_BYTES`` this long is dropped
#: (checked every ``STATS_INTERVAL_S``).
SEND_TIMEOUT_S = 3.0
#: A message (skeleton, event, stats, clip) that would leave more than this unsent to one
#: browser drops it.  With a clip being loaded for it, a browser holds at most this +
#: ``CLIP_MAX_BYTES`` (4.5 MB) of the decoder's memory.
CLIENT_BUFFER_BYTES = 7 << 19
#: Recent events a browser gets when it joins.
JOIN_EVENTS = 32
#: Messages a browser may send: a bucket of this many, refilled at ``MESSAGE_RATE`` a second.
MESSAGE_BURST = 20
MESSAGE_RATE = 10.0
#: Malformed messages after which a browser is closed (each one is refused and counted first).
MAX_MALFORMED = 16
#: A recorded session sent for playback is at most this big (longer ones are decimated in
#: time) and its BVH file at most ``MAX_BVH_BYTES``.
CLIP_MAX_BYTES = 1 << 20
MAX_BVH_BYTES = 64 << 20
#: Finished sessions listed (newest first) and the largest summary read.
MAX_SESSIONS = 100
MAX_SUMMARY_BYTES = 64 << 10
#: Decoded frames kept per stream for the browsers to play out (the decoder delivers them in
#: batches), and how far behind the newest a browser may fall before it skips ahead.
PLAYOUT_FRAMES = 32
PLAYOUT_LAG = 6
#: Pose messages go out this often (or at ``max_fps`` when that is slower), each carrying
#: ``max_fps`` × this many frames per stream at most.
MESSAGE_INTERVAL_S = 0.2
#: What a page names its browser tab with (``/ws?tab=``): 16 lowercase hex digits.
TAB_ID = re.compile(r"[0-9a-f]{16}")
#: The close code a connection replaced by a newer one of the same tab gets.
CLOSE_REPLACED = 4001
#: Stats messages a second, and events kept for a browser that joins later.
STATS_INTERVAL_S = 0.5
RECENT_EVENTS = 50
SESSION_NAME = re.compile(r"stream-[0-9a-f]{8}-\d{8}T\d{6}\.bvh")
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8", ".png": "image/png",
                "": "text/plain; charset=utf-8"}
REFUSALS = ("token", "clients", "malformed", "rate", "slow", "not_found", "play", "events",
            "tab")


def skeleton_unit_cm(skeleton: Skeleton) -> float:
    """Centimetres per unit of a stream's skeleton: the two-hand skeleton is Leap's mm, a body
    is guessed from its size (BVH does not state its unit)."""
    if skeleton.root.name == "Hands":
        return 0.1
    return guess_unit_cm(skeleton)[0]


def joint_marks(skeleton: Skeleton) -> Callable[[np.ndarray], np.ndarray]:
    """``(C,)`` channel marks → ``(J,)`` joint marks: the worst of the joint's channels; an end
    site or a joint without channels takes its parent's."""
    counts = np.array([len(j.channels) for j in skeleton.joints])
    owners = np.flatnonzero(counts)  # joints with channels; theirs are contiguous, in order
    starts = (np.cumsum(counts) - counts)[owners]
    total = int(counts.sum())
    # each joint's mark is that of the joint whose channels it takes (itself, or the nearest
    # ancestor with channels): an index into the per-owner maxima, -1: none (received)
    owner_slot = np.full(len(skeleton), -1, dtype=np.intp)
    owner_slot[owners] = np.arange(len(owners))
    for j, p in enumerate(skeleton.parents):  # parents come before their children
        if p >= 0 and not skeleton.joints[j].channels:
            owner_slot[j] = owner_slot[p]
    pick = np.maximum(owner_slot, 0)
    unowned = owner_slot < 0
    received = np.zeros(len(skeleton), dtype=np.uint8)

    def marks(channel_marks: np.ndarray) -> np.ndarray:
        channel_marks = np.asarray(channel_marks, dtype=np.uint8)
        if len(channel_marks) != total or not len(owners) or not channel_marks.any():
            return received  # every channel received (read only)
        out = np.maximum.reduceat(channel_marks, starts)[pick]
        out[unowned] = 0
        return out

    return marks


def skeleton_message(stream_id: int | None, skeleton: Skeleton, **extra: Any) -> dict:
    """What a browser needs to draw a stream's poses: the tree, and for its own forward
    kinematics each joint's offset (file units) and channels (``Zrotation Xrotation Yrotation``
    is R = Rz·Rx·Ry on column vectors; a position channel replaces that offset component)."""
    return {"type": "skeleton", "stream": stream_id, "name": skeleton.name,
            "joints": skeleton.names, "parents": [int(p) for p in skeleton.parents],
            "offsets": np.round(skeleton.offsets, 6).tolist(),
            "channels": [list(j.channels) for j in skeleton.joints],
            "unit_cm": skeleton_unit_cm(skeleton), "hands": skeleton.root.name == "Hands",
            **extra}


@dataclass
class StreamState:
    """What the view knows of one stream; written by the decoder's thread, read by the view's
    (single attribute stores and reads, atomic under the GIL)."""

    stream_id: int
    skeleton: Skeleton
    fps: float
    method: str
    unit_cm: float
    marks_of: Callable[[np.ndarray], np.ndarray]
    source: str = ""
    meter: LossMeter = field(default_factory=LossMeter)
    #: the newest decoded frames, ((frame index, channels (C,)), marks (C,) or None): the
    #: decoder hands them over in batches, the playout sends them on in order, a few per
    #: message
    recent: deque = field(default_factory=lambda: deque(maxlen=PLAYOUT_FRAMES))
    delay: float | None = None  # capture → decode of the newest frame
    origin: float | None = None  # the decoder's send clock: frame 0's capture, monotonic s
    #: the decoder's own counters while the stream lives (copied when figures are made), a
    #: copy once it closed
    counters: dict = field(default_factory=dict)
    closed: bool = False
    played: int | None = None  # the frame of the last pose sent (view thread)

    def __post_init__(self) -> None:
        joints = len(self.skeleton)
        self._head = struct.pack("<BBHI", POSE, PROTOCOL, joints, self.stream_id)
        self._pad = bytes(-joints % 4)  # the next record's floats stay 4-byte aligned
        self._received = bytes(joints) + self._pad
        self._unmarked = bytes(self.skeleton.num_channels)

    def next_poses(self, limit: int, now: float) -> list[bytes | memoryview]:
        """The next poses to play out, at most ``limit``, as the pieces of their records: the
        frames after the last one sent, in order, skipping ahead so that no more than
        ``PLAYOUT_LAG`` newer ones are left behind (a new browser starts that far behind the
        newest); []: nothing new.  Four pieces a pose."""
        recent = self.recent
        if not recent or (self.played is not None and recent[-1][0][0] <= self.played):
            return []
        after = self.played
        newer = [entry for entry in list(recent)  # one C call: a consistent copy under the GIL
                 if after is None or entry[0][0] > after]
        start = max(0, len(newer) - limit - PLAYOUT_LAG) if after is not None else \
            max(0, len(newer) - 1 - PLAYOUT_LAG)
        chosen = newer[start:start + limit]
        self.played = chosen[-1][0][0]
        # The decoded channels as they are (the browser does the kinematics: the decoder's
        # thread must not pay ~1 ms of numpy per frame and stream for it), converted at once
        channels = memoryview(np.array([frame[1] for frame, _ in chosen], "<f4")).cast("B")
        size = len(channels) // len(chosen)
        origin, fps = self.origin, self.fps
        pieces: list[bytes | memoryview] = []
        for k, ((index, _), marks) in enumerate(chosen):
            # the delay is the frame's age now: its wait in the ring and the batching included
            pieces += (self._head, _POSE_TAIL.pack(
                index & 0xFFFFFFFF, math.nan if origin is None else now - (origin + index / fps),
                size // 4, 0), channels[k * size:(k + 1) * size], self._joint_marks(marks))

        return pieces

    def _joint_marks(self, marks: np.ndarray | None) -> bytes:
        """The record's ``u8[J]`` marks and padding (the common case, every channel received,
        is told by a bytes compare: numpy's ``any()`` costs 10×)."""
        if marks is None or (isinstance(marks, np.ndarray) and marks.dtype == np.uint8
                             and marks.tobytes() == self._unmarked):
            return self._received
        return self.marks_of(marks).tobytes() + self._pad

    def stats(self) -> dict:
        meter, delay = self.meter, self.delay
        return {"stream": self.stream_id, "source": self.source, "method": self.method,
                "fps": self.fps, "joints": len(self.skeleton), "closed": self.closed,
                "counters": shown_counters(dict(self.counters)),
                "loss_rate": meter.loss_rate, "mean_burst": meter.mean_burst,
                "datagrams_judged": meter.received + meter.lost,
                "delay_s": None if delay is None else round(delay, 4),
                "loss_history": meter.sparkline()}


class Client:
    """One browser: its connection, what it may still send, and since when it is backed up."""

    def __init__(self, ws: ServerConnection, tab: str = "") -> None:
        self.ws = ws
        self.tab = tab  # the page's browser tab ("": not named)
        self.peer = _peer_host(ws)
        self.tokens = float(MESSAGE_BURST)
        self.refilled = time.monotonic()
        self.malformed = 0
        self.playing = False
        self.dropped = False
        self.backed_up_since: float | None = None  # unsent bytes above WRITE_LIMIT_BYTES

    def unsent(self) -> int:
        return self.ws.transport.get_write_buffer_size()

    def allow_message(self) -> bool:
        now = time.monotonic()
        self.tokens = min(MESSAGE_BURST, self.tokens + (now - self.refilled) * MESSAGE_RATE)
        self.refilled = now
        if self.tokens < 1:
            return False
        self.tokens -= 1
        return True


class LiveView(Output):
    """The ``[view]`` output: serves the page and streams poses, figures and events."""

    name = "view"

    def __init__(self, settings: ViewSettings, output_dir: Path, event_key: Any = None) -> None:
        """``event_key``: the ``[auth]`` key; events must then arrive sealed (purpose
        ``events``), clear ones are refused."""
        self.settings = settings
        self.event_opener = None
        self.events_address: tuple[str, int] | None = None
        if event_key is not None:
            from gateway.auth import Opener

            self.event_opener = Opener(event_key, require_encryption=None, purpose="events")
        self.output_dir = Path(output_dir)
        self.host, self.port = parse_address(settings.listen)
        self.streams: dict[int, StreamState] = {}
        self.clients: set[Client] = set()
        self._closing: set[asyncio.Future] = set()
        self.refused: dict[str, int] = dict.fromkeys(REFUSALS, 0)
        self.served = {"pages": 0, "clients": 0, "poses": 0, "events": 0, "clips": 0,
                       "replaced": 0}
        self.recent_events: deque[dict] = deque(maxlen=RECENT_EVENTS)
        self.sessions: list[dict] = []
        self.static = _load_static()
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise GatewayError(f"[view] listen = {settings.listen}: cannot serve the live view: "
                               f"{self._error}") from None
        log.info("live view on http://%s:%d/%s", self.host or "0.0.0.0", self.address[1],
                 "?token=…" if settings.token else "")

    # ------------------------------------------------------------ the decoder's thread

    def datagram(self, stream_id: int, datagram: bytes, peer: Any, now: float) -> None:
        state = self.streams.get(stream_id)
        if state is None:
            return  # not joined yet: nothing to show
        if not state.source and peer:
            state.source = f"{peer[0]}:{peer[1]}"
        position = peek_send_position(datagram)
        if position is not None:
            state.meter.seen(position[0], position[1])

    def frames(self, stream_id: int, decoder: Any, frames: list, marks: list,
               now: float) -> None:
        state = self.streams.get(stream_id)
        if state is None:
            skeleton = decoder.skeleton
            params = getattr(decoder, "params", None)
            state = StreamState(stream_id, skeleton, float(decoder.fps or 30.0),
                                getattr(params, "method", "?"), skeleton_unit_cm(skeleton),
                                joint_marks(skeleton))
            self.streams[stream_id] = state
            self._call(self._announce, skeleton_message(stream_id, skeleton, fps=state.fps,
                                                        method=state.method))
        state.counters = decoder.counters
        if not frames:
            return
        origin = state.origin = decoder.send_origin
        newest = frames[-PLAYOUT_FRAMES:]  # (index, channels); one C call per batch below
        state.recent.extend(zip(newest, marks[-len(newest):] if len(marks) == len(frames)
                                else repeat(None), strict=False))
        if origin is not None and not decoder.ended:  # the last frames wait for the end
            state.delay = now - (origin + frames[-1][0] / state.fps)

    def stream_closed(self, stream_id: int, decoder: Any, bvh: Path | None, now: float) -> None:
        state = self.streams.get(stream_id)
        if state is None:
            return
        state.counters = dict(decoder.counters)
        state.meter.flush()
        state.closed = True
        self._call(self._closed, stream_id)

    def event(self, record: dict) -> None:
        self._call(self._publish_event, dict(record))

    def close(self) -> None:
        if self._stop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(5)

    def _call(self, fn: Callable, *args: Any) -> None:
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:
            pass  # the view has stopped

    # ------------------------------------------------------------ figures (any thread)

    @property
    def address(self) -> tuple[str, int]:
        return self._address

    def counters(self) -> dict:
        return {"clients": len(self.clients), **{f"refused_{k}": v for k, v in
                                                  self.refused.items()},
                **{f"served_{k}": v for k, v in self.served.items()}}

    # ------------------------------------------------------------ the view's thread

    def _run(self) -> None:
        try:  # the kernel's thread name too: per-thread CPU (/proc, top -H, py-spy) names it
            Path(f"/proc/self/task/{threading.get_native_id()}/comm").write_text("live-view")
        except OSError:
            pass
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as exc:  # noqa: BLE001 - reported to the constructor
            self._error = exc
            self._ready.set()
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        self._period = max(MESSAGE_INTERVAL_S, 1.0 / self.settings.max_fps)
        self._per_message = max(1, round(self.settings.max_fps * self._period))
        self._due = self._next_second = self._next_stats = time.monotonic()
        self._watched = False  # ticking every message interval (else once a second)
        self._last_poses: bytes | None = None
        self._ticker: asyncio.TimerHandle | None = None
        server = await serve(self._client, self.host or None, self.port,
                             process_request=self._http, max_size=MAX_MESSAGE_BYTES,
                             max_queue=MAX_QUEUE, write_limit=WRITE_LIMIT_BYTES,
                             ping_interval=5, ping_timeout=10, close_timeout=1,
                             compression=None, server_header=None)
        self._address = server.sockets[0].getsockname()[:2]
        transport = None
        if self.settings.events_listen:
            host, port = parse_address(self.settings.events_listen)
            transport, _ = await self._loop.create_datagram_endpoint(
                lambda: _EventProtocol(self), local_addr=(host, port), family=socket.AF_INET
                if ":" not in host else socket.AF_INET6)
            self.events_address = transport.get_extra_info("sockname")[:2]
        self.sessions = await self._loop.run_in_executor(None, self._scan_sessions)
        self._ready.set()
        self._ticker = self._loop.call_at(self._due + 1.0, self._tick)
        try:
            await self._stop.wait()
        finally:
            self._ticker.cancel()
            if transport is not None:
                transport.close()
            server.close()
            await server.wait_closed()

    def _watch(self) -> None:
        """A browser joined: tick every message interval from now on."""
        if not self._watched:
            self._watched = True
            self._ticker.cancel()
            self._due = time.monotonic()
            self._ticker = self._loop.call_at(self._due + self._period, self._tick)

    def _tick(self) -> None:
        """The view's one timer (the loop's clock is ``time.monotonic``): every message
        interval while a browser is connected, once a second otherwise.  Each stream's next
        poses (at most ``max_fps`` × the interval), all in one message, encoded once; every
        ``STATS_INTERVAL_S`` the figures too, the two written to a browser at once (a socket
        write and a wakeup cost more than their bytes: one of each a tick).  A browser whose
        unsent bytes are above ``WRITE_LIMIT_BYTES`` skips the poses."""
        now = time.monotonic()
        self._watched = bool(self.clients)
        self._due = max(self._due + (self._period if self._watched else 1.0), now)
        self._ticker = self._loop.call_at(self._due, self._tick)
        if now >= self._next_second:
            self._next_second = max(self._next_second + 1.0, now - 1.0)
            for state in list(self.streams.values()):
                state.meter.tick()
        if not self._watched:
            return  # a browser that joins gets figures made for it
        stats = None
        if now >= self._next_stats:
            self._next_stats = max(self._next_stats + STATS_INTERVAL_S, now)
            self._drop_stuck(now)
            stats = self._stats_text()
        pieces = [piece for state in list(self.streams.values())
                  for piece in state.next_poses(self._per_message, now)]
        message = b"".join(pieces) if pieces else None
        if message is not None:
            self._last_poses = message  # a browser that joins starts with these
        for client in list(self.clients):
            self._write(client, stats, message if client.unsent() < WRITE_LIMIT_BYTES else None)
        self.served["poses"] += len(pieces) // 4

    def _stats_text(self) -> str:
        return json.dumps({"type": "stats", "streams": [s.stats() for s in
                                                        list(self.streams.values())],
                           "view": self.counters()}, separators=(",", ":"))

    def _write(self, client: Client, *messages: str | bytes | None) -> None:
        """The messages (None: none) framed and handed to the browser's socket now, in one
        write; what the socket does not take at once waits in its transport's buffer, bounded
        by dropping the browser."""
        ws = client.ws
        messages = [m for m in messages if m is not None]
        if not messages or client.dropped or ws.protocol.state is not State.OPEN:
            return  # closing: its reader finds out and ends
        if client.unsent() + sum(len(m) for m in messages) > CLIENT_BUFFER_BYTES:
            self._drop(client)
            return
        try:
            for message in messages:
                if isinstance(message, str):
                    ws.protocol.send_text(message.encode())
                else:
                    ws.protocol.send_binary(message)
            data = ws.protocol.data_to_send()
            if all(data):  # b"": the end of the stream (only after a close: never here)
                ws.transport.write(b"".join(data))
            else:
                for chunk in data:
                    if chunk:
                        ws.transport.write(chunk)
                    else:
                        ws.transport.close()
        except (InvalidState, OSError):
            pass  # closing, as above

    def _drop(self, client: Client) -> None:
        if not client.dropped:
            client.dropped = True
            self.refused["slow"] += 1
            client.ws.transport.abort()

    def _broadcast(self, message: dict) -> None:
        text = json.dumps(message, separators=(",", ":"))
        for client in list(self.clients):
            self._write(client, text)

    def _announce(self, message: dict) -> None:
        self._broadcast(message)

    def _closed(self, stream_id: int) -> None:
        state = self.streams.get(stream_id)
        if state is not None:
            self._broadcast({"type": "closed", "stream": stream_id, **state.stats()})
        # Finished streams stay listed until enough newer ones replace them.
        finished = [s for s in self.streams.values() if s.closed]
        for old in finished[:-16]:
            del self.streams[old.stream_id]
        asyncio.ensure_future(self._refresh_sessions())

    async def _refresh_sessions(self) -> None:
        self.sessions = await self._loop.run_in_executor(None, self._scan_sessions)
        self._broadcast({"type": "sessions", "files": self.sessions})

    def _publish_event(self, record: dict) -> None:
        message = {"type": "event", "received_utc": time.strftime("%H:%M:%S", time.gmtime()),
                   **record}
        self.recent_events.append(message)
        self.served["events"] += 1
        self._broadcast(message)

    def _scan_sessions(self) -> list[dict]:
        """The decoder's finished sessions: each BVH with its JSON summary, newest first."""
        if not self.output_dir.is_dir():
            return []
        found = []
        for bvh in sorted(self.output_dir.glob("stream-*.bvh"), key=lambda p: p.name,
                          reverse=True):
            if not SESSION_NAME.fullmatch(bvh.name):
                continue
            summary = {}
            path = bvh.with_suffix(".json")
            try:
                if path.stat().st_size <= MAX_SUMMARY_BYTES:
                    summary = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                summary = {}
            if not isinstance(summary, dict):
                summary = {}
            found.append({"bvh": bvh.name, "summary": summary})
            if len(found) >= MAX_SESSIONS:
                break
        return found

    # ------------------------------------------------------------ HTTP and the handshake

    def _http(self, connection: ServerConnection, request: Request) -> Response | None:
        url = urlsplit(request.path)
        if url.path == "/ws":
            query = parse_qs(url.query)
            token = query.get("token", [""])[0]
            if self.settings.token and not hmac.compare_digest(
                    token.encode(), self.settings.token.encode()):
                self.refused["token"] += 1
                return connection.respond(403, "wrong or missing token\n")
            tab = _tab_of(query)
            if tab is None:
                self.refused["tab"] += 1
                return connection.respond(400, "tab: 16 lowercase hex digits, once\n")
            if len(self._others(tab, _peer_host(connection))) >= self.settings.max_clients:
                self.refused["clients"] += 1
                return connection.respond(503, "too many viewers\n")
            return None
        name = "index.html" if url.path in ("/", "/index.html") else url.path.lstrip("/")
        entry = self.static.get(name)
        if entry is None:
            self.refused["not_found"] += 1
            return connection.respond(404, "not found\n")
        body, kind, etag = entry
        self.served["pages"] += name == "index.html"
        if etag in request.headers.get("If-None-Match", ""):
            # unchanged (the files are read once): the browser keeps its copy and the script
            # engine its compiled code, so a reload does not parse three.js again
            return Response(304, "Not Modified", Headers([("ETag", etag),
                                                          ("Cache-Control", "no-cache")]), b"")
        headers = Headers([("Content-Type", kind), ("Content-Length", str(len(body))),
                           ("ETag", etag),
                           ("Cache-Control", "no-cache"), ("X-Content-Type-Options", "nosniff"),
                           ("Content-Security-Policy",
                            "default-src 'self'; style-src 'self' 'unsafe-inline'; "
                            "script-src 'self' 'unsafe-inline'; connect-src 'self'")])
        return Response(200, "OK", headers, body)

    # ------------------------------------------------------------ one browser

    def _others(self, tab: str, peer: str) -> list[Client]:
        """The browsers a new connection of ``tab`` from ``peer`` counts against: all but that
        tab's own (an unnamed tab has none)."""
        return [c for c in self.clients if not (tab and c.tab == tab and c.peer == peer)]

    async def _client(self, ws: ServerConnection) -> None:
        tab = _tab_of(parse_qs(urlsplit(ws.request.path).query)) or ""  # checked in _http
        client = Client(ws, tab)
        others = self._others(tab, client.peer)
        if len(others) >= self.settings.max_clients:  # two handshakes at once
            self.refused["clients"] += 1
            await ws.close(1013, "too many viewers")
            return
        for old in self.clients.difference(others):  # the tab's page before a reload
            self.clients.discard(old)
            self.served["replaced"] += 1
            closing = asyncio.ensure_future(old.ws.close(CLOSE_REPLACED,
                                                         "replaced by the tab's newer page"))
            self._closing.add(closing)  # held until done (the loop keeps only weak ones)
            closing.add_done_callback(self._closing.discard)
        self.clients.add(client)
        self._watch()
        self.served["clients"] += 1
        self._write(client, json.dumps({"type": "hello", "protocol": PROTOCOL,
                                        "max_fps": self.settings.max_fps, "units": "cm",
                                        "message_interval_s": self._period,
                                        "frames_per_message": self._per_message,
                                        "limits": {"message_bytes": MAX_MESSAGE_BYTES,
                                                   "messages_per_s": MESSAGE_RATE,
                                                   "burst": MESSAGE_BURST}}))
        for state in list(self.streams.values()):
            self._write(client, json.dumps(skeleton_message(
                state.stream_id, state.skeleton, fps=state.fps, method=state.method,
                closed=state.closed)))
        self._write(client, json.dumps({"type": "sessions", "files": self.sessions}))
        for event in list(self.recent_events)[-JOIN_EVENTS:]:
            self._write(client, json.dumps(event))
        self._write(client, self._stats_text(), self._last_poses)
        try:
            async for message in ws:
                await self._message(client, message)
        except ConnectionClosed:
            pass
        finally:
            self.clients.discard(client)

    def _drop_stuck(self, now: float) -> None:
        for client in list(self.clients):
            if client.unsent() < WRITE_LIMIT_BYTES:
                client.backed_up_since = None
            elif client.backed_up_since is None:
                client.backed_up_since = now
            elif now - client.backed_up_since > SEND_TIMEOUT_S:
                self._drop(client)

    async def _message(self, client: Client, message: str | bytes) -> None:
        if not client.allow_message():
            self.refused["rate"] += 1
            self._write(client, json.dumps({"type": "error", "reason": "rate",
                                            "detail": f"at most {MESSAGE_RATE:g} messages/s"}))
            return
        try:
            if not isinstance(message, str):
                raise ValueError("binary messages are not accepted")
            request = json.loads(message)
            if not isinstance(request, dict) or request.get("type") not in ("play", "ping"):
                raise ValueError("expected {\"type\": \"play\" | \"ping\", ...}")
            if request["type"] == "ping":
                self._write(client, json.dumps({"type": "pong", "t": time.time()}))
                return
            name = request.get("file")
            request_id = request.get("id", 0)
            if not isinstance(name, str) or not isinstance(request_id, int) \
                    or not 0 <= request_id < 1 << 32:
                raise ValueError("play needs \"file\": a session name and an integer \"id\"")
        except ValueError as exc:  # JSONDecodeError is one
            self.refused["malformed"] += 1
            client.malformed += 1
            self._write(client, json.dumps({"type": "error", "reason": "malformed",
                                            "detail": str(exc)[:200]}))
            if client.malformed >= MAX_MALFORMED:
                await client.ws.close(1008, "too many malformed messages")
            return
        if name not in {s["bvh"] for s in self.sessions} or client.playing:
            self.refused["play"] += 1
            self._write(client, json.dumps({"type": "error", "reason": "play",
                                            "detail": "no such session, or one is loading"}))
            return
        client.playing = True
        try:
            header, body = await self._loop.run_in_executor(None, _load_clip,
                                                            self.output_dir / name, request_id)
        except Exception as exc:  # noqa: BLE001 - a damaged file is refused, never fatal
            self.refused["play"] += 1
            self._write(client, json.dumps({"type": "error", "reason": "play",
                                            "detail": f"{name}: {exc}"[:200]}))
            return
        finally:
            client.playing = False
        self.served["clips"] += 1
        self._write(client, json.dumps(header))
        self._write(client, body)


def _tab_of(query: dict[str, list[str]]) -> str | None:
    """The page's tab id from the WebSocket request's query ("": none given; None: refused)."""
    tabs = query.get("tab", [])
    if not tabs:
        return ""
    if len(tabs) == 1 and TAB_ID.fullmatch(tabs[0]):
        return tabs[0]
    return None


def _peer_host(connection: ServerConnection) -> str:
    address = connection.remote_address
    return str(address[0]) if address else ""


class _EventProtocol(asyncio.DatagramProtocol):
    """``[view] events_listen``: the gateway's JSON event datagrams; anything else is counted."""

    def __init__(self, view: LiveView) -> None:
        self.view = view

    def datagram_received(self, data: bytes, addr: Any) -> None:
        opener = self.view.event_opener
        if opener is not None and len(data) <= MAX_EVENT_BYTES + 64:
            data, _reason = opener.open(data)  # forged, replayed, clear: None
        record = parse_event(data) if data is not None else None
        if record is None:
            self.view.refused["events"] += 1
            return
        self.view._publish_event(record)




def _load_clip(path: Path, request_id: int) -> tuple[dict, bytes]:
    """A finished session's joint positions for playback: the JSON header and the binary."""
    from gateway.formats import read_bvh

    if path.stat().st_size > MAX_BVH_BYTES:
        raise ValueError(f"larger than {MAX_BVH_BYTES >> 20} MB")
    motion = read_bvh(path)
    skeleton = motion.skeleton
    per_frame = len(skeleton) * 12
    step = max(1, math.ceil(motion.frames * per_frame / CLIP_MAX_BYTES))
    channels = motion.channels[::step]
    positions = forward_kinematics(skeleton, channels, fast=True) * skeleton_unit_cm(skeleton)
    fps = motion.fps / step
    header = {**skeleton_message(None, skeleton), "type": "clip", "file": path.name,
              "id": request_id, "frames": len(channels), "fps": fps, "decimated": step}
    head = _CLIP_HEAD.pack(CLIP, PROTOCOL, len(skeleton), request_id, len(channels), fps)
    return header, head + positions.astype("<f4").tobytes()


def _load_static() -> dict[str, tuple[bytes, str, str]]:
    """The page's files, read once (package data ``gateway/outputs/static``): body, type and
    entity tag (a digest of the body)."""
    root = resources.files("gateway.outputs") / "static"
    files: dict[str, tuple[bytes, str, str]] = {}

    def walk(node, prefix: str) -> None:
        for child in node.iterdir():
            name = f"{prefix}{child.name}"
            if child.is_dir():
                walk(child, f"{name}/")
            else:
                body = child.read_bytes()
                files[name] = (body, STATIC_TYPES.get(Path(name).suffix, STATIC_TYPES[""]),
                               f'"{hashlib.blake2b(body, digest_size=12).hexdigest()}"')

    walk(root, "")
    return files
