"""The decoder on every core: one dispatcher, N worker processes, each its own session table.

The service's process keeps the listening socket (bound, or passed by socket activation), the
output directory's crash recovery, ``STATUS=``, the watchdog and the MQTT connection.  It reads
datagrams and hands them, each with its sender's address, to a worker chosen by that address (a
gateway sends from one socket, so all of a stream's datagrams reach the same worker, as the
kernel's ``SO_REUSEPORT`` hash would keep them, but balanced: a new sender goes to the worker
serving the fewest; with ``[auth]`` the worker opens the envelope, whose replay window is per
sender too).  Workers are forked ``DecoderService``\\ s reading from a
Unix datagram socket, which carries each read's datagrams for that worker batched into one
message (length-prefixed records, at most ``BATCH_BYTES``: one system call on each side for
many datagrams).  They write their BVH files into the shared output directory (names carry
the stream id) and report their status line, counters and session events back on a second
socket, on which the dispatcher sends them a reload (SIGHUP: the dispatcher checks the new
configuration, the workers apply it as a single process would; the worker count and the
listening address stay until a restart).
A worker that dies or falls silent stops the watchdog pings, so systemd restarts the service.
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

from gateway.config import DecoderConfig
from gateway.daemon.decoder import DecoderService
from gateway.daemon.systemd import Notifier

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
    """A forked worker: datagrams framed with their sender from the dispatcher."""

    screens_datagrams = False  # its socket carries framed datagrams (sender first)

    name = "decoder.worker"

    def __init__(self, config: DecoderConfig, index: int, workers: int,
                 datagrams: socket.socket, reports: socket.socket) -> None:
        self.workers = workers
        super().__init__(self._own(config), Notifier(""), sock=datagrams)
        self.index = index
        self.reports = _Events(reports)
        self._publishing(config)
        self.malformed_frames = 0
        self._next_report = 0.0
        self._batch = bytearray(BATCH_BYTES + 1)  # one more: a longer message shows
        self._batch_view = memoryview(self._batch)
        self._peers: dict[bytes, tuple] = {}
        self._reloaded = config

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
        """The datagrams the dispatcher sent, about ``limit`` (whole messages) at most."""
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
            self._next_report = 0.0
            self.tick(now)
        return 0


class Worker:
    """The dispatcher's handle on one worker process."""

    def __init__(self, index: int, workers: int, config: DecoderConfig,
                 inherited: list[int]) -> None:
        self.index = index
        self.datagrams, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.reports, their_reports = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        for sock in (self.datagrams, theirs, self.reports, their_reports):
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PIPE_BUFFER_BYTES)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, PIPE_BUFFER_BYTES)
            except OSError:
                pass
        self.datagrams.setblocking(False)
        self.reports.setblocking(False)
        self.pid = os.fork()
        if self.pid == 0:  # the worker
            code = 1
            try:
                for fd in inherited:
                    os.close(fd)
                self.datagrams.close()
                self.reports.close()
                their_reports.setblocking(False)
                code = WorkerDecoder(config, index, workers, theirs, their_reports).serve()
            finally:
                os._exit(code)
        theirs.close()
        their_reports.close()
        self.status = f"worker {index} starting"
        self.fields: dict = {}
        self.heard = time.monotonic()
        self.busy = 0  # datagrams dropped: this worker's buffer was full
        self.exit_status: int | None = None
        self.pending = bytearray()  # records not yet sent (at most BATCH_BYTES)
        self.pending_count = 0

    def flush(self) -> None:
        """Send the pending records as one message."""
        if not self.pending:
            return
        try:
            self.datagrams.send(self.pending)
        except OSError:  # its buffer is full: that worker is behind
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

    def stop(self, timeout_s: float = 10.0) -> None:
        if not self.alive():
            return
        os.kill(self.pid, signal.SIGTERM)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and self.alive():
            time.sleep(0.01)
        if self.alive():
            os.kill(self.pid, signal.SIGKILL)
            os.waitpid(self.pid, 0)
            self.exit_status = -signal.SIGKILL


class DispatchingDecoder(DecoderService):
    """``[network] workers`` > 1: the service's process as dispatcher (see the module)."""

    screens_datagrams = False  # its workers count every datagram; it only routes them

    def __init__(self, config: DecoderConfig, workers: int, **kwargs) -> None:
        super().__init__(config, **kwargs)
        self.worker_total = workers
        self.workers: list[Worker] = []
        # a route outlives its sender's session (idle_timeout_s), so stragglers follow it
        self.routes = Routes(workers, config.sessions.idle_timeout_s + 2.0,
                             limit=4 * config.sessions.max_streams * workers)

    def _start_workers(self) -> None:
        inherited = [self.receiver.sock.fileno()]
        self.workers = [Worker(k, self.worker_total, self.config, inherited)
                        for k in range(self.worker_total)]
        self.log.info("%d decoder workers: %s", len(self.workers),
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
        ready, _, _ = select.select([w.reports for w in self.workers], [], [], 0)
        for sock in ready:
            worker = next(w for w in self.workers if w.reports is sock)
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

    def healthy(self, now: float) -> bool:
        return all(w.alive() and now - w.heard < WORKER_SILENT_S for w in self.workers)

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self.healthy(now):
            super().tick(now)
        elif not self.stop_requested:
            dead = [w for w in self.workers if not w.alive()]
            self.log.error("decoder worker %s: %s; stopping (systemd restarts the service)",
                           ",".join(str(w.index) for w in dead) or "silent",
                           "exited" if dead else f"silent for {WORKER_SILENT_S:g} s")
            self.stop_requested = True

    def status_fields(self, now: float) -> dict:
        fields = [w.fields for w in self.workers]
        total = {"workers": len(self.workers),
                 "streams": sum(f.get("streams", 0) for f in fields),
                 "frames_per_s": round(sum(f.get("frames_per_s", 0.0) for f in fields), 2),
                 "frames": sum(f.get("frames", 0) for f in fields),
                 "sessions_completed": sum(f.get("sessions_completed", 0) for f in fields),
                 "senders": len(self.routes.table),
                 "dropped": {"worker_busy": sum(w.busy for w in self.workers),
                             "routed_by_hash": self.routes.hashed}}
        for f in fields:
            for key, value in (f.get("dropped") or {}).items():
                total["dropped"][key] = total["dropped"].get(key, 0) + value
        return total

    def status_line(self, now: float) -> str:
        busy = sum(w.busy for w in self.workers)
        return (f"{len(self.workers)} workers; "
                + "; ".join(w.status for w in self.workers)
                + (f"; dropped {busy} (workers busy)" if busy else ""))

    def report(self, now: float) -> None:
        self.log.info("%s", self.status_line(now))

    def run(self, handle_signals: bool = True) -> int:
        if handle_signals:
            self.install_signals()
        self.completed.extend(self.recover())
        self._start_workers()
        address = self.receiver.address
        self.log.info("listening on %s (%s), %d workers", address,
                      "socket-activated fd" if self.activated else self.config.network.listen,
                      len(self.workers))
        self.notifier.ready(f"listening on {address[0]}:{address[1]}, "
                            f"{len(self.workers)} workers")
        if self.mqtt is not None:
            self.mqtt.start()
        failed = False
        try:
            while not self.stop_requested:
                self.step()
            failed = not self.healthy(time.monotonic())
        finally:
            self.notifier.stopping()
            for worker in self.workers:
                worker.stop()
            self._collect(time.monotonic())
            self.receiver.close()
            if self.mqtt is not None:
                self.mqtt.status(self.status_fields(time.monotonic()))
                self.mqtt.stop()
        return 1 if failed else 0
