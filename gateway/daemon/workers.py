"""The decoder on every core: N worker processes, each its own session table, under one
service process.

The service's process (the supervisor) holds the listening sockets, the output directory's
crash recovery, ``STATUS=``, the watchdog and the MQTT connection, and forks the workers
(``DecoderService``\\ s).  A stream's datagrams always reach the same worker, one of two ways:

- **Steered** (the default): one UDP socket per worker, all bound to the listen address in one
  ``SO_REUSEPORT`` group by the supervisor before it forks (or passed by socket activation, one
  ``ListenDatagram=`` per worker), with a classic BPF program on the group that sends each
  datagram to socket ``id % N``: the stream id of the clear header (wire v1, v2 and v3 alike),
  or under ``[auth]`` the envelope's salt (random per sender start; the payload may be
  encrypted), so one replay window stays in one worker too.  Anything else goes by the kernel's
  4-tuple hash.  No process copies datagrams: each worker reads its own socket.
- **Dispatched** (socket activation with one socket, or a kernel refusing the steering): the
  supervisor reads the one socket and hands each datagram with its sender's address to the
  worker chosen by that address (a new sender goes to the worker serving the fewest), batched
  per worker into one Unix datagram message of length-prefixed records (``BATCH_BYTES``).

Workers write their BVH files into the shared output directory (names carry the stream id)
and report their status line, counters and session events back on a Unix socket, on which the
supervisor sends them a reload (SIGHUP: the supervisor checks the new configuration, the
workers apply it as a single process would; the worker count and the listening address stay
until a restart).  A worker that dies is forked again on the same socket (steered: the same
slot of the group, so its streams come back to it; their datagrams queue meanwhile); one that
falls silent is killed and forked again; past ``RESTART_LIMIT`` deaths in ``RESTART_WINDOW_S``
the service stops and systemd restarts it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import select
import signal
import socket
import struct
import time
import zlib
from pathlib import Path

from gateway.config import DecoderConfig
from gateway.daemon.decoder import DecoderService
from gateway.daemon.systemd import Notifier
from gateway.errors import GatewayError
from gateway.stream import transport

#: a worker reports this often; silent for WORKER_SILENT_S, it is taken as hung
REPORT_INTERVAL_S = 0.25
WORKER_SILENT_S = 5.0
#: bytes of socket buffer between the dispatcher and each worker (a burst a busy worker absorbs)
PIPE_BUFFER_BYTES = 4 << 20
#: the largest report or event message a worker sends
MAX_REPORT = 1 << 16
#: the largest message of datagrams the dispatcher sends a worker (a read's datagrams for
#: that worker, each as a record: 2 bytes of length, the sender, the datagram)
BATCH_BYTES = 1 << 15
#: the largest control message (a reload's configuration) the dispatcher sends a worker
MAX_CONTROL = 1 << 20
#: senders a worker remembers the decoded address of (past it the memo starts afresh)
PEER_MEMO = 4096
#: a worker dying this often within the window stops the service (systemd restarts it)
RESTART_LIMIT = 3
RESTART_WINDOW_S = 30.0
#: Where each wire format's steering word sits (``packet``: magic "MG", the stream id at 4 in
#: v1, v2 and v3; ``gateway.auth``: magic "MA", the 16-byte salt at 6, clear even when the
#: payload is encrypted); tests check them against real datagrams.
STEERING_RULES = [(0x4D47, 4), (0x4D41, 6)]


def worker_count(configured: int) -> int:
    """``[network] workers``: 0 is one per core this process may run on."""
    if configured:
        return configured
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def sender(peer: tuple) -> bytes:
    """A sender's address as a record carries it: 1 byte of length, ``host``, 2 of port."""
    host = str(peer[0]).encode()[:255]
    return bytes([len(host)]) + host + struct.pack("!H", peer[1] & 0xFFFF)


def frame(datagram: bytes, peer: tuple) -> bytes:
    """One record: 2 bytes of length, then the sender (:func:`sender`), then ``datagram``."""
    body = sender(peer) + datagram
    return struct.pack("!H", len(body)) + body


def unframe(message, size: int, out: list, memo: dict | None = None) -> int:
    """Append the ``(datagram, peer)`` of each record in ``message[:size]`` to ``out``;
    returns how many malformed records it held (a bad length ends the message).  ``memo``
    keeps the decoded address of each sender seen (bounded by the caller)."""
    memo = {} if memo is None else memo
    pos = 0
    while pos < size:
        if pos + 2 > size:
            return 1
        n = (message[pos] << 8) | message[pos + 1]
        pos += 2
        end = pos + n
        if n < 3 or end > size or 3 + message[pos] > n:
            return 1
        data = pos + 3 + message[pos]
        key = bytes(message[pos:data])
        peer = memo.get(key)
        if peer is None:
            host = key[1:-2].decode(errors="replace")
            peer = memo[key] = (host, (key[-2] << 8) | key[-1])
        out.append((bytes(message[data:end]), peer))
        pos = end
    return 0


def pick(peer: tuple, workers: int) -> int:
    """The worker of a sender by its address alone (when the route table is full)."""
    return zlib.crc32(f"{peer[0]}|{peer[1]}".encode()) % workers


class Routes:
    """Which worker serves each sender: a new sender goes to the worker with the fewest, and
    stays there while it sends (so its streams stay whole in one session table).  A sender
    silent for ``idle_s`` gives its route up.  At most ``limit`` routes; past that (a flood of
    forged source addresses) new senders are placed by :func:`pick`, still always the same
    worker for the same address."""

    def __init__(self, workers: int, idle_s: float, limit: int) -> None:
        self.workers = workers
        self.idle_s = idle_s
        self.limit = limit
        self.table: dict[tuple, list] = {}  # peer -> [worker, last heard, sender(peer)]
        self.load = [0] * workers
        self.hashed = 0  # datagrams placed by address hash: the table was full
        self._next_sweep = 0.0

    def worker(self, peer: tuple, now: float) -> int:
        return self.route(peer, now)[0]

    def route(self, peer: tuple, now: float) -> list:
        """``[worker, last heard, sender(peer)]`` of a sender (stored unless the table is
        full); the dispatcher looks known senders up in ``table`` itself."""
        route = self.table.get(peer)
        if route is not None:
            route[1] = now
            return route
        if len(self.table) >= self.limit:
            self.hashed += 1
            return [pick(peer, self.workers), now, sender(peer)]
        chosen = min(range(self.workers), key=self.load.__getitem__)
        route = self.table[peer] = [chosen, now, sender(peer)]
        self.load[chosen] += 1
        return route

    def sweep(self, now: float) -> None:
        if now < self._next_sweep:
            return
        self._next_sweep = now + 1.0
        for peer, (worker, heard, _) in list(self.table.items()):
            if now - heard > self.idle_s:
                del self.table[peer]
                self.load[worker] -= 1


class _Events:
    """A worker's ``events``: session and pose messages sent to the dispatcher."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.lost = 0

    def send(self, message: dict) -> None:
        data = json.dumps(message, separators=(",", ":")).encode()
        if len(data) > MAX_REPORT:
            self.lost += 1
            return
        try:
            self.sock.send(data)
        except OSError:
            self.lost += 1  # the dispatcher is behind or gone: events are not worth a stream

    def session(self, event: dict) -> None:
        self.send({"session": event})

    def pose(self, stream_id: int, message: dict) -> None:
        self.send({"pose": [stream_id, message]})


class WorkerDecoder(DecoderService):
    """A forked worker: datagrams from its own socket of the group (steered), or framed with
    their sender from the supervisor (dispatched)."""

    checks_reloads = False  # the supervisor checked the configuration it sends

    def __init__(self, config: DecoderConfig, index: int, workers: int,
                 datagrams: socket.socket, reports: socket.socket, framed: bool = True) -> None:
        self.workers = workers
        self.framed = framed
        self.screens_datagrams = not framed  # framed datagrams carry their sender first
        self.name = f"decoder.worker{index}"
        self.index = index
        super().__init__(self._own(config), Notifier(""), sock=datagrams)
        self.reports = _Events(reports)
        self._publishing(config)
        self.malformed_frames = 0
        self._next_report = 0.0
        self._batch = bytearray(BATCH_BYTES + 1)  # one more: a longer message shows
        self._batch_view = memoryview(self._batch)
        self._peers: dict[bytes, tuple] = {}
        self._reloaded = config

    def replay_state(self, config: DecoderConfig) -> Path:
        """Its own replay windows: those of the senders whose datagrams it opens (steered, a
        salt's windows are always the same worker's; a restarted worker finds its own)."""
        path = super().replay_state(config)
        return path.with_name(f"{path.stem}-worker{self.index}{path.suffix}")

    def _own(self, config: DecoderConfig) -> DecoderConfig:
        """The service's configuration as this worker runs it: one [sessions] quota_mb for the
        service (each worker keeps its own sessions, and the finished ones it found at start,
        under its share, so together they stay under it); no MQTT client of its own."""
        sessions = dataclasses.replace(config.sessions,
                                       quota_mb=config.sessions.quota_mb / self.workers)
        return dataclasses.replace(config, sessions=sessions,
                                   mqtt=dataclasses.replace(config.mqtt, enabled=False))

    def _publishing(self, config: DecoderConfig) -> None:
        """Session and pose events go to the dispatcher, which publishes them."""
        publishing = config.mqtt.enabled
        self.events = _Events(self.reports.sock) if publishing else None
        self.pose_interval_s = (1.0 / config.mqtt.pose_rate_hz
                                if publishing and config.mqtt.pose_rate_hz else 0.0)

    def receive(self, timeout: float, limit: int = 1024) -> list[tuple[bytes, tuple]]:
        """The datagrams of its socket, or those the supervisor sent (about ``limit``, whole
        messages, at most)."""
        if not self.framed:
            return self.receiver.receive(timeout, limit)
        sock = self.receiver.sock
        out: list[tuple[bytes, tuple]] = []
        ready, _, _ = select.select([sock], [], [], max(0.0, timeout))
        if not ready:
            return out
        batch, view, peers = self._batch, self._batch_view, self._peers
        while len(out) < limit:
            try:
                size = sock.recv_into(batch)
            except (BlockingIOError, InterruptedError):
                break
            if size > BATCH_BYTES:
                self.malformed_frames += 1
                continue
            if len(peers) > PEER_MEMO:
                peers.clear()
            self.malformed_frames += unframe(view, size, out, peers)
        return out

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if now >= self._next_report:
            self._next_report = now + REPORT_INTERVAL_S
            self._control()
            self.reports.send({"worker": self.index, "status": self.status_line(now),
                              "fields": self.status_fields(now)})

    def status_line(self, now: float) -> str:
        return f"worker {self.index}: {super().status_line(now)}"

    def status_fields(self, now: float) -> dict:
        fields = super().status_fields(now)
        if not self.framed:  # its own socket: what it screened out counts here
            fields["dropped"]["oversized"] = self.receiver.oversized
        return fields

    def _control(self) -> None:
        """A reload from the dispatcher: the configuration it checked, applied at this step's
        end as :meth:`DecoderService._apply_reload` applies a single process's."""
        while True:
            try:
                data = self.reports.sock.recv(MAX_CONTROL)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            try:  # our dispatcher's own pickle, over a socketpair only the two of us hold
                message = pickle.loads(data)
                config = message["reload"]
            except Exception:  # noqa: BLE001 - a damaged message is refused, not raised
                self.log.error("worker %d: unreadable control message refused", self.index)
                continue
            if isinstance(config, DecoderConfig):
                self._reloaded = config
                self.reload_requested = True

    def _apply_reload(self) -> None:
        config, old = self._reloaded, self.config
        self._reload = lambda: self._own(config)
        super()._apply_reload()
        if self.config is not old:  # applied (a failed check keeps the running one)
            self._publishing(config)

    def serve(self) -> int:
        signal.signal(signal.SIGTERM, self._on_stop)
        signal.signal(signal.SIGINT, self._on_stop)
        signal.signal(signal.SIGHUP, signal.SIG_IGN)  # the dispatcher sends us its reload
        try:
            while not self.stop_requested:
                self.step()
        finally:
            now = time.monotonic()
            for session in list(self.sessions.values()):
                self.close_session(session, "shutdown", now)
            if self.opener is not None:
                self.opener.close(now)  # a clean stop: the saved windows are exact
            self._next_report = 0.0
            self.tick(now)
        return 0


#: ``<linux/prctl.h>``
PR_SET_PDEATHSIG = 1


def _stop_with(supervisor: int) -> None:
    """Have the kernel send this worker SIGTERM when its supervisor dies (SIGKILLed outside
    systemd, which would otherwise leave workers holding the sockets and sessions)."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != supervisor:  # it died before the call took effect
        os.kill(os.getpid(), signal.SIGTERM)


class Worker:
    """The supervisor's handle on one worker process (forked again on the same socket if it
    dies: :meth:`spawn`)."""

    def __init__(self, index: int, workers: int, udp: socket.socket | None = None) -> None:
        self.index = index
        self.workers = workers
        self.udp = udp  # its socket of the group (steered), or None (dispatched)
        self.datagrams: socket.socket | None = None
        self.reports: socket.socket | None = None
        self.pid = 0
        self.status = f"worker {index} starting"
        self.fields: dict = {}
        self.heard = time.monotonic()
        self.busy = 0  # datagrams dropped: this worker's buffer was full (dispatched)
        self.exit_status: int | None = None
        self.pending = bytearray()  # records not yet sent (at most BATCH_BYTES)
        self.pending_count = 0
        self.deaths: list[float] = []  # when it died, within RESTART_WINDOW_S
        self.restarts = 0
        #: counts of its earlier processes (a restart's counters begin at zero)
        self.carried = {"frames": 0, "sessions_completed": 0}

    def fds(self) -> list[int]:
        """The descriptors the supervisor holds for it (a forked sibling closes them)."""
        held = [s.fileno() for s in (self.datagrams, self.reports, self.udp) if s is not None]
        return [fd for fd in held if fd >= 0]

    def spawn(self, config: DecoderConfig, foreign: list[int]) -> None:
        """Fork the worker; in the child, close ``foreign`` (what the supervisor holds for
        the others and itself) and serve until told to stop."""
        for sock in (self.datagrams, self.reports):
            if sock is not None:
                sock.close()
        theirs = None
        if self.udp is None:
            self.datagrams, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.reports, their_reports = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        for sock in (self.datagrams, theirs, self.reports, their_reports):
            if sock is None:
                continue
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PIPE_BUFFER_BYTES)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, PIPE_BUFFER_BYTES)
            except OSError:
                pass
            sock.setblocking(False)
        supervisor = os.getpid()
        self.pid = os.fork()
        if self.pid == 0:  # the worker
            code = 1
            try:
                _stop_with(supervisor)
                for fd in foreign:
                    os.close(fd)
                if self.datagrams is not None:
                    self.datagrams.close()
                self.reports.close()
                source = theirs if theirs is not None else self.udp
                code = WorkerDecoder(config, self.index, self.workers, source, their_reports,
                                     framed=theirs is not None).serve()
            finally:
                os._exit(code)
        if theirs is not None:
            theirs.close()
        their_reports.close()
        self.heard = time.monotonic()
        self.exit_status = None
        self.pending.clear()
        self.pending_count = 0

    def died(self, now: float) -> None:
        """Its process is gone: keep what it counted, note when."""
        for key in self.carried:
            self.carried[key] += int(self.fields.get(key, 0) or 0)
        self.fields = {}
        self.deaths = [t for t in self.deaths if now - t < RESTART_WINDOW_S] + [now]

    def flush(self) -> None:
        """Send the pending records as one message."""
        if not self.pending:
            return
        try:
            self.datagrams.send(self.pending)
        except OSError:  # its buffer is full (or it is being forked again): it is behind
            self.busy += self.pending_count
        self.pending.clear()
        self.pending_count = 0

    def reload(self, config: DecoderConfig) -> bool:
        """Hand the worker a reload's checked configuration; False if it could not be sent."""
        try:
            self.reports.send(pickle.dumps({"reload": config}))
        except OSError:
            return False
        return True

    def alive(self) -> bool:
        if self.exit_status is not None:
            return False
        pid, status = os.waitpid(self.pid, os.WNOHANG)
        if pid == 0:
            return True
        self.exit_status = os.waitstatus_to_exitcode(status)
        return False

    def kill(self) -> None:
        """A hung worker: SIGKILL, reaped at once."""
        if self.alive():
            os.kill(self.pid, signal.SIGKILL)
            os.waitpid(self.pid, 0)
            self.exit_status = -signal.SIGKILL

    def stop(self, timeout_s: float = 10.0) -> None:
        if not self.alive():
            return
        os.kill(self.pid, signal.SIGTERM)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and self.alive():
            time.sleep(0.01)
        self.kill()

    def close(self) -> None:
        for sock in (self.datagrams, self.reports, self.udp):
            if sock is not None:
                sock.close()


class DispatchingDecoder(DecoderService):
    """``[network] workers`` > 1 on one socket: the service's process as dispatcher and
    supervisor (see the module)."""

    screens_datagrams = False  # its workers count every datagram; it only routes them
    steering = "dispatched"

    def __init__(self, config: DecoderConfig, workers: int, **kwargs) -> None:
        super().__init__(config, **kwargs)
        self.worker_total = workers
        self.workers: list[Worker] = []
        self.failed = False  # a worker died too often: exit 1 for systemd to restart us
        # a route outlives its sender's session (idle_timeout_s), so stragglers follow it
        self.routes = Routes(workers, config.sessions.idle_timeout_s + 2.0,
                             limit=4 * config.sessions.max_streams * workers)

    def _new_workers(self) -> list[Worker]:
        return [Worker(k, self.worker_total) for k in range(self.worker_total)]

    def _own_fds(self) -> list[int]:
        """What this process holds besides its workers' descriptors (a worker closes it)."""
        return [self.receiver.sock.fileno()]

    def _spawn(self, worker: Worker) -> None:
        others = [fd for w in self.workers if w is not worker for fd in w.fds()]
        worker.spawn(self.config, [*self._own_fds(), *others])

    def _start_workers(self) -> None:
        self.workers = self._new_workers()
        for worker in self.workers:
            self._spawn(worker)
        self.log.info("%d decoder workers (%s): %s", len(self.workers), self.steering,
                      ", ".join(str(w.pid) for w in self.workers))

    def step(self, timeout: float = 0.1) -> None:
        now = time.monotonic()
        routes, workers = self.routes, self.workers
        table, route_of = routes.table, routes.route

        def dispatch(view: memoryview, size: int, peer: tuple) -> bool:
            route = table.get(peer)
            if route is None:
                route = route_of(peer, now)
            else:
                route[1] = now
            worker = workers[route[0]]
            header = route[2]
            length = len(header) + size
            pending = worker.pending
            if len(pending) + 2 + length > BATCH_BYTES:
                worker.flush()
            pending += length.to_bytes(2, "big")
            pending += header
            pending += view[:size]
            worker.pending_count += 1
            return True

        self.receiver.drain(timeout, dispatch)
        for worker in workers:
            worker.flush()
        now = time.monotonic()
        routes.sweep(now)
        self._serve_workers(now)

    def _serve_workers(self, now: float) -> None:
        """What a step does besides the datagrams: reports, restarts, status, reload."""
        self._collect(now)
        self.tick(now)
        if self.mqtt is not None and self.mqtt.status_due.due(now):
            self.mqtt.status(self.status_fields(now))
        if self.reload_requested:
            self._apply_reload()

    def _apply_reload(self) -> None:
        """Check the new configuration here (a bad one is refused in one line and the service
        runs on), apply [mqtt] and [log] here, and send the rest to every worker, which
        applies it as a single process does.  The worker count and the listening address
        stay as they are until a restart."""
        old = self.config
        super()._apply_reload()
        new = self.config
        if new is old:
            return
        kept = {}
        if worker_count(new.network.workers) != self.worker_total:
            self.log.warning("[network] workers changed to %d: refused, %d workers run on "
                             "(restart the service to change it)", new.network.workers,
                             self.worker_total)
            kept["workers"] = old.network.workers
        if new.network.listen != old.network.listen:
            kept["listen"] = old.network.listen  # logged by the single-process reload
        if kept:
            new = self.config = dataclasses.replace(
                new, network=dataclasses.replace(new.network, **kept))
        self.routes.idle_s = new.sessions.idle_timeout_s + 2.0
        sent = sum(w.reload(new) for w in self.workers)
        if sent < len(self.workers):
            self.log.error("reload reached %d of %d workers", sent, len(self.workers))
        else:
            self.log.info("reload sent to %d workers", sent)

    def _collect(self, now: float) -> None:
        by_socket = {w.reports: w for w in self.workers if w.reports is not None}
        ready, _, _ = select.select(list(by_socket), [], [], 0)
        for sock in ready:
            worker = by_socket[sock]
            while True:
                try:
                    data = sock.recv(MAX_REPORT)
                except (BlockingIOError, OSError):
                    break
                try:
                    message = json.loads(data)
                except ValueError:
                    continue
                worker.heard = now
                if "status" in message:
                    worker.status = str(message["status"])
                    worker.fields = message.get("fields") or {}
                elif "session" in message and self.mqtt is not None:
                    self.mqtt.session(message["session"])
                elif "pose" in message and self.mqtt is not None:
                    stream_id, pose = message["pose"]
                    self.mqtt.pose(int(stream_id), pose)

    def _revive(self, now: float) -> bool:
        """Fork again each worker that died, and kill and fork again each that fell silent;
        False once one has died ``RESTART_LIMIT`` times within ``RESTART_WINDOW_S``."""
        for worker in self.workers:
            silent = now - worker.heard >= WORKER_SILENT_S
            if worker.alive():
                if not silent:
                    continue
                self.log.error("decoder worker %d: silent for %g s; killed", worker.index,
                               WORKER_SILENT_S)
                worker.kill()
            status = worker.exit_status
            self._collect(now)  # what it said last
            worker.died(now)
            if len(worker.deaths) >= RESTART_LIMIT:
                self.log.error("decoder worker %d: exited (status %s), %d times in %g s; "
                               "stopping (systemd restarts the service)", worker.index,
                               status, len(worker.deaths), RESTART_WINDOW_S)
                return False
            self._spawn(worker)
            worker.restarts += 1
            self.log.warning("decoder worker %d: exited (status %s); forked again as %d %s",
                             worker.index, status, worker.pid,
                             "on its socket" if worker.udp is not None else "(its routes kept)")
        return True

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self.stop_requested:
            super().tick(now)
        elif self._revive(now):
            super().tick(now)
        else:
            self.stop_requested = True
            self.failed = True

    def status_fields(self, now: float) -> dict:
        fields = [w.fields for w in self.workers]
        carried = {key: sum(w.carried[key] for w in self.workers)
                   for key in ("frames", "sessions_completed")}
        total = {"workers": len(self.workers), "steering": self.steering,
                 "streams": sum(f.get("streams", 0) for f in fields),
                 "frames_per_s": round(sum(f.get("frames_per_s", 0.0) for f in fields), 2),
                 "frames": carried["frames"] + sum(f.get("frames", 0) for f in fields),
                 "sessions_completed": carried["sessions_completed"]
                 + sum(f.get("sessions_completed", 0) for f in fields),
                 "worker_restarts": sum(w.restarts for w in self.workers),
                 "dropped": self._dropped()}
        for f in fields:
            for key, value in (f.get("dropped") or {}).items():
                total["dropped"][key] = total["dropped"].get(key, 0) + value
        return total

    def _dropped(self) -> dict:
        return {"worker_busy": sum(w.busy for w in self.workers),
                "routed_by_hash": self.routes.hashed, "socket_full": self._socket_full()}

    def _listening(self) -> list[socket.socket]:
        return [self.receiver.sock]

    def _socket_full(self) -> int:
        """Datagrams the kernel dropped on the listening sockets (their reader was behind,
        or a worker restarting)."""
        return sum(d for d in transport.socket_drops(self._listening()) if d is not None)

    def status_line(self, now: float) -> str:
        busy = sum(w.busy for w in self.workers)
        full = self._socket_full()
        restarts = sum(w.restarts for w in self.workers)
        return (f"{len(self.workers)} workers ({self.steering}); "
                + "; ".join(w.status for w in self.workers)
                + (f"; dropped {busy} (workers busy)" if busy else "")
                + (f"; dropped {full} (sockets full)" if full else "")
                + (f"; {restarts} worker restarts" if restarts else ""))

    def report(self, now: float) -> None:
        self.log.info("%s", self.status_line(now))

    def _close_sockets(self) -> None:
        self.receiver.close()

    def run(self, handle_signals: bool = True) -> int:
        if handle_signals:
            self.install_signals()
        self.completed.extend(self.recover())
        self._start_workers()
        address = self.receiver.address
        self.log.info("listening on %s (%s), %d workers, %s", address,
                      "socket-activated fd" if self.activated else self.config.network.listen,
                      len(self.workers), self.steering)
        self.notifier.ready(f"listening on {address[0]}:{address[1]}, "
                            f"{len(self.workers)} workers")
        if self.mqtt is not None:
            self.mqtt.start()
        try:
            while not self.stop_requested:
                self.step()
        finally:
            self.notifier.stopping()
            for worker in self.workers:
                worker.stop()
            self._collect(time.monotonic())
            for worker in self.workers:
                worker.close()
            self._close_sockets()
            if self.mqtt is not None:
                self.mqtt.status(self.status_fields(time.monotonic()))
                self.mqtt.stop()
        return 1 if self.failed else 0


class SteeredDecoder(DispatchingDecoder):
    """``[network] workers`` > 1 on a ``SO_REUSEPORT`` group, one socket per worker, steered
    by stream id (see the module): the service's process only supervises."""

    steering = "steered"

    def __init__(self, config: DecoderConfig, group: list[socket.socket],
                 activated: bool = False, **kwargs) -> None:
        self.group = group
        super().__init__(config, len(group), sock=group[0], **kwargs)
        self.activated = activated

    def _new_workers(self) -> list[Worker]:
        return [Worker(k, self.worker_total, udp) for k, udp in enumerate(self.group)]

    def _own_fds(self) -> list[int]:
        return []  # its sockets are its workers' (the first is the receiver it never reads)

    def step(self, timeout: float = 0.1) -> None:
        reports = [w.reports for w in self.workers if w.reports is not None]
        select.select(reports, [], [], max(0.0, timeout))
        self._serve_workers(time.monotonic())

    def _dropped(self) -> dict:
        return {"socket_full": self._socket_full()}

    def _listening(self) -> list[socket.socket]:
        return self.group

    def _close_sockets(self) -> None:
        for sock in self.group:
            sock.close()


def steer(group: list[socket.socket]) -> None:
    """Attach the stream-id steering program to a ``SO_REUSEPORT`` group; raises
    ``OSError`` where the kernel refuses it."""
    transport.attach_steering(group[0], transport.steering_program(len(group), STEERING_RULES))


def decoder_for(config: DecoderConfig, passed: list[socket.socket], reload, log):
    """The service for ``[network] workers`` and what socket activation passed: one process;
    several steered on a ``SO_REUSEPORT`` group (bound here, or one socket per
    ``ListenDatagram=``); or, on one passed socket or where the kernel refuses the steering
    program, dispatched."""
    if len(passed) > 1:  # the socket unit's ReusePort=yes group: its size is the worker count
        if config.view.enabled:
            raise GatewayError(f"{config.path}: [view] enabled = true needs one decoding "
                               f"process, but systemd passed {len(passed)} sockets (one per "
                               "worker): give mocap-decoder.socket one ListenDatagram=")
        if config.network.workers not in (0, len(passed)):
            log.warning("[network] workers = %d: systemd passed %d sockets (one "
                        "ListenDatagram= per worker), so %d workers run", config.network.workers,
                        len(passed), len(passed))
        try:
            steer(passed)
            return SteeredDecoder(config, passed, activated=True, reload=reload)
        except OSError as exc:
            log.warning("cannot steer the %d passed sockets (%s): dispatching from the first",
                        len(passed), exc)
            for sock in passed[1:]:
                sock.close()
            passed = passed[:1]
    workers = worker_count(config.network.workers)
    sock = passed[0] if passed else None
    if workers <= 1:
        return DecoderService(config, sock=sock, reload=reload)
    if sock is None:
        group = transport.reuseport_group(config.network.listen, workers,
                                          config.network.receive_buffer_bytes)  # or OSError
        try:
            steer(group)
            return SteeredDecoder(config, group, reload=reload)
        except OSError as exc:
            for member in group:
                member.close()
            log.warning("cannot steer datagrams over a SO_REUSEPORT group (%s): one socket, "
                        "dispatched", exc)
    return DispatchingDecoder(config, workers, sock=sock, reload=reload)
