"""The decoder service: UDP → per-stream decoders → BVH files and a live JSON feed."""

from __future__ import annotations

import errno
import json
import math
import os
import socket
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from gateway.config import DecoderConfig, check_listen_policy, load_decoder_config
from gateway.daemon import codec
from gateway.daemon.preflight import check_decoder
from gateway.daemon.service import Rate, Service
from gateway.daemon.sinks import (
    BvhSink,
    JsonForwarder,
    QuotaExceeded,
    SessionQuota,
    clean_temporaries,
    recover_partial,
)
from gateway.daemon.systemd import Notifier, datagram_socket_from_fd, listen_fds
from gateway.errors import GatewayError
from gateway.fileio import write_atomic
from gateway.gait.trust import GuessedRuns, guessed_frames
from gateway.outputs import open_outputs
from gateway.outputs.fleet import DecoderTopics
from gateway.outputs.mgc_session import MgcSessionSink
from gateway.outputs.mqtt import check_settings as check_mqtt
from gateway.stream.authlink import LinkOpener, load_key
from gateway.stream.compact import MARK_INTERPOLATED
from gateway.stream.transport import UdpReceiver

#: Counters shown in STATUS= per stream (the decoder may count more; the log shows them all).
STATUS_COUNTERS = ("received", "lost", "repaired", "interpolated", "late", "malformed")
#: A session without a stream header that has been silent this long may give its place up.
UNJOINED_GRACE_S = 0.25
#: How long an ended stream's id is remembered, so its stragglers do not open a new session.
ENDED_MEMORY_S = 2.0
#: A gap in the decoded frame indices is bridged by holding the last pose for at most this
#: long (at the stream's rate, capped); a longer one (an outage, a restarted grid, a forged
#: index) is counted, not written, so one datagram cannot make the service write minutes.
MAX_HOLD_S = 10.0
#: Decode work each stream gets per service step, in cells (frames × channels): ~85 frames
#: of a 96-channel skeleton, 14 times what a 60-fps stream needs in a 0.1-s step; what is due beyond
#: it waits for the next step.
STEP_CELLS = 8192
#: A step stops handing out decode work after this long (the remaining streams go first at
#: the next step), so no number of streams makes a step take a second.
STEP_DECODE_S = 0.15
#: A step stops taking datagrams after this long; the rest of what it read (at most one
#: receive batch) waits for the next step.
STEP_FEED_S = 0.15


def output_directory(config: DecoderConfig) -> Path:
    if config.sessions.output_dir:
        return Path(config.sessions.output_dir)
    state = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(state) if state else Path("decoded")


def replay_state_path(config: DecoderConfig) -> Path:
    """The authenticated link's replay windows live beside the sessions (under systemd in
    ``$STATE_DIRECTORY``), so a restart refuses what was already accepted."""
    directory = output_directory(config)
    directory.mkdir(parents=True, exist_ok=True)
    return directory / ".auth-replay.json"


class Session:
    """One stream: its decoder, its sinks and when it was last heard from."""

    def __init__(self, stream_id: int, now: float, batch_frames: int = 4,
                 budgets: tuple | None = None) -> None:
        self.stream_id = stream_id
        buffers, grids = budgets or (None, None)
        self.decoder = codec.new_decoder(batch_frames, buffers, grids, STEP_CELLS)
        self.closing: str | None = None  # why, once closing: waits for its last frames
        self.started = now
        self.last_seen = now
        self.bvh: BvhSink | None = None
        self.next_index: int | None = None
        self.first_index: int | None = None
        self.opened_utc = datetime.now(UTC)
        self.last_row: np.ndarray | None = None
        self.frames = 0
        self.gaps = 0
        self.unheld = 0
        self.not_recorded: str | None = None  # why its BVH stopped (quota, ENOSPC, EIO...)
        #: runs of the file's frames that are the decoder's guess (held or interpolated)
        self.guessed = GuessedRuns()
        self.next_pose = 0.0  # monotonic time of the next [mqtt] pose message

    def counters(self) -> dict:
        counters = codec.public_counters(self.decoder.counters)
        counters["frames"] = self.frames
        if self.not_recorded:
            counters["recording_stopped"] = self.not_recorded
        if self.gaps:
            counters["gap_frames"] = self.gaps
        if self.unheld:
            counters["gap_frames_not_held"] = self.unheld
        return counters


class DecoderService(Service):
    """Serves many concurrent streams from one datagram socket."""

    name = "decoder"
    #: Whether the socket's datagrams are screened as they are read (see :meth:`_screen`);
    #: off where the socket carries the dispatcher's framed datagrams.
    screens_datagrams = True
    #: Whether a reload's configuration is checked here (key file, addresses, [mqtt] files);
    #: off in a worker, whose service process checked it before handing it on.
    checks_reloads = True

    def __init__(self, config: DecoderConfig, notifier: Notifier | None = None,
                 sock: socket.socket | None = None,
                 reload: Callable[[], DecoderConfig] | None = None) -> None:
        super().__init__(notifier, config.log.status_interval_s, config.log.report_interval_s)
        self.config = config
        self._reload = reload
        self.opener = self._opener(config)  # before the socket: a bad key file stops us first
        try:
            self.receiver = UdpReceiver(config.network.listen, sock=sock,
                                        receive_buffer_bytes=config.network.receive_buffer_bytes,
                                        max_datagram=codec.max_datagram_bytes())
        except OSError as exc:
            raise GatewayError(f"cannot listen on {config.network.listen}: {exc}") from None
        self.activated = sock is not None
        if self.screens_datagrams:
            self.receiver.screen = self._screen()
        self.sessions: dict[int, Session] = {}
        self.ended: dict[int, float] = {}
        self.forwarder = self._forwarder(config)
        self.outputs = open_outputs(config, output_directory(config))  # [view]
        self.unknown = 0     # datagrams that carry no stream id of ours
        self.rejected = 0    # datagrams of new streams while the table was full
        self.evicted = 0     # sessions without a stream header dropped to make room
        self.stragglers = 0  # datagrams of a stream that already ended
        self.internal = 0    # datagrams whose handling raised (a bug, never the network's due)
        self.budgets = codec.new_budgets()  # bytes all streams' decoders share
        self.slowest_step_s = 0.0
        self._backlog: list[tuple[bytes, tuple]] = []  # read, not yet handled (bounded: a batch)
        self._turn = 0       # which session gets decode work first at the next step
        self.frames = Rate()
        self.completed: list[Path] = []
        # disk: [sessions] quota_mb over the session directory; sessions stopped by it or by
        # a failing disk (ENOSPC, EIO) are counted, each logged once
        self.quota: SessionQuota | None = None
        self.quota_stopped = 0
        self.disk_errors = 0
        # -- [mqtt]: status, sessions and poses out (a worker hands its events to the service)
        self.mqtt = DecoderTopics(config.mqtt) if config.mqtt.enabled else None
        self.events = self.mqtt  # .session(event), .pose(stream_id, message) or None
        self.pose_interval_s = (1.0 / config.mqtt.pose_rate_hz
                                if config.mqtt.enabled and config.mqtt.pose_rate_hz else 0.0)

    def _screen(self):
        """The receiver's early drop, before any datagram is allocated or parsed: with
        ``[auth]`` whatever is not our envelope under our key id (counted as the opener's
        refusals), without it whatever has no stream prefix (counted ``unknown``)."""
        if self.opener is not None:
            return self.opener.screen
        looks_like_stream = codec.stream_prefix_check()

        def screen(view, size: int, peer) -> bool:
            if looks_like_stream(view, size):
                return True
            self.unknown += 1
            return False

        return screen

    def _opener(self, config: DecoderConfig) -> LinkOpener | None:
        key = load_key(config.auth.key_file)
        if key is None:
            return None
        return LinkOpener(key, config.auth.encrypt, logger=self.log,
                          log_interval_s=config.log.report_interval_s,
                          state_path=self.replay_state(config),
                          max_skew_s=config.auth.max_skew_s)

    def replay_state(self, config: DecoderConfig) -> Path:
        """Where this process keeps its replay windows (:func:`replay_state_path`)."""
        return replay_state_path(config)

    def _forwarder(self, config: DecoderConfig) -> JsonForwarder | None:
        if not config.forward.enabled:
            return None
        try:
            return JsonForwarder(config.forward.destination)
        except OSError as exc:
            raise GatewayError(f"{config.path}: [forward] destination = "
                               f"{config.forward.destination!r}: {exc}") from None

    # ------------------------------------------------------------ sessions

    def _session(self, stream_id: int, now: float) -> Session | None:
        session = self.sessions.get(stream_id)
        if session is not None:
            return session
        if stream_id in self.ended:
            self.stragglers += 1
            return None
        if (len(self.sessions) >= self.config.sessions.max_streams
                and not self._evict_unjoined(now)):
            if self.rejected == 0:
                self.log.warning("stream table full (%d streams): datagrams of new streams "
                                 "are dropped", len(self.sessions))
            self.rejected += 1
            return None
        session = self.sessions[stream_id] = Session(stream_id, now,
                                                      self.config.sessions.decode_batch_frames,
                                                      self.budgets)
        # announced once its stream header arrives (see feed): a flood of random stream ids
        # would otherwise be a flood of log lines
        self.log.debug("stream %08x: datagrams of an unknown stream", stream_id)
        return session

    def _evict_unjoined(self, now: float) -> bool:
        """Make room by dropping the longest-silent session still without a stream header and
        silent for ``UNJOINED_GRACE_S``, so datagrams under random stream ids cannot hold the
        table against a real stream (which sends on, and joins at its next header), while
        real streams that start together are still served first come, first served."""
        unjoined = [s for s in self.sessions.values()
                    if s.decoder.skeleton is None and now - s.last_seen > UNJOINED_GRACE_S]
        if not unjoined:
            return False
        victim = min(unjoined, key=lambda s: s.last_seen)
        del self.sessions[victim.stream_id]
        victim.decoder.release()
        self.evicted += 1
        return True

    def feed(self, datagram: bytes, now: float, peer=None) -> None:
        """Route one datagram to its stream; anything malformed is counted, never raised."""
        try:
            stream_id = codec.stream_id_of(datagram)
        except Exception:  # noqa: BLE001 - a hostile datagram must not stop the service
            stream_id = None
        if stream_id is None:
            self.unknown += 1
            return
        session = self._session(stream_id, now)
        if session is None:
            return
        if session.closing is not None:
            self.stragglers += 1  # its last frames are being decoded; nothing more joins it
            return
        session.last_seen = now
        self.outputs.datagram(stream_id, datagram, peer, now)
        joined = session.decoder.skeleton is not None
        try:
            session.decoder.feed(datagram, now=now)
        except Exception as exc:  # noqa: BLE001 - the decoder promises not to raise; be sure
            self.log.error("stream %08x: decoder raised on a datagram (%s); dropped",
                           stream_id, exc)
        if not joined and session.decoder.skeleton is not None:
            self.log.info("stream %08x: new session", stream_id)
            if self.events is not None:
                self.events.session({
                    "event": "opened", "stream": f"{stream_id:08x}", "fps": session.decoder.fps,
                    "labels": session.decoder.skeleton.channel_labels,
                    "opened_utc": session.opened_utc.strftime("%Y-%m-%dT%H:%M:%SZ")})

    def _deliver(self, session: Session, frames: list[tuple[int, np.ndarray]]) -> None:
        decoder = session.decoder
        if not frames or decoder.skeleton is None:
            return
        self.outputs.frames(session.stream_id, decoder, frames, decoder.ready_marks,
                            time.monotonic())
        rows = []
        marks = decoder.ready_marks
        guessed = (guessed_frames(np.stack(marks) == MARK_INTERPOLATED)
                   if len(marks) == len(frames) else None)
        for k, (index, channels) in enumerate(frames):
            if session.next_index is not None and index < session.next_index:
                continue  # already delivered
            if session.next_index is not None and index > session.next_index:
                # hold the last pose over frames the decoder never produced
                gap = index - session.next_index
                held = min(gap, codec.held_frames(MAX_HOLD_S, decoder.fps))
                if held < gap:
                    self.log.warning("stream %08x: %d frames missing after frame %d; the file "
                                     "holds the last pose for %d and continues", session.stream_id,
                                     gap, session.next_index - 1, held)
                    session.unheld += gap - held
                session.guessed.add(session.frames + len(rows), held)
                rows.extend([session.last_row] * held)
                session.gaps += held
            if session.first_index is None:
                session.first_index = index
            session.last_row = np.asarray(channels, dtype=np.float64)
            if guessed is not None and guessed[k]:
                session.guessed.add(session.frames + len(rows), 1)
            rows.append(session.last_row)
            session.next_index = index + 1
        if not rows:
            return
        block = np.stack(rows)
        if session.bvh is None and self.config.sessions.bvh:
            session.bvh = self._open_bvh(session)
        if session.bvh is not None and not session.bvh.write(block):
            self._recording_stopped(session, session.bvh.stopped or "stopped")
        if self.forwarder is not None:
            start = session.next_index - len(block)
            self.forwarder.frames(session.stream_id, decoder.skeleton, decoder.fps, start, block)
        session.frames += len(block)
        self.frames.add(len(block))
        if self.pose_interval_s and self.events is not None:
            now = time.monotonic()
            if now >= session.next_pose:
                session.next_pose = now + self.pose_interval_s
                index = session.next_index - 1
                self.events.pose(session.stream_id, {
                    "stream": f"{session.stream_id:08x}", "frame": index,
                    "t": round(index / (decoder.fps or 30.0), 6),
                    "channels": [round(float(v), 4) for v in block[-1]]})

    def _open_bvh(self, session: Session) -> BvhSink | None:
        if session.not_recorded:
            return None  # stopped once: not reopened
        directory = output_directory(self.config)
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S")
        path = _unused(directory, f"stream-{session.stream_id:08x}-{stamp}", ".bvh")
        try:
            meta = {"stream_id": codec.stream_id_text(session.stream_id),
                    "first_frame": session.first_index,
                    "fps": session.decoder.fps,
                    "opened_utc": session.opened_utc.strftime("%Y-%m-%dT%H:%M:%SZ")}
            if self.config.sessions.format == "mgc":
                return MgcSessionSink(path.with_suffix(".mgc"), session.decoder.skeleton,
                                      session.decoder.fps, meta,
                                      quota=self._session_quota(directory))
            return BvhSink(path, session.decoder.skeleton, session.decoder.fps, meta,
                           quota=self._session_quota(directory))
        except QuotaExceeded:
            self._recording_stopped(session, "quota")
        except (OSError, GatewayError) as exc:
            self.log.error("stream %08x: cannot write %s (%s); not recording it",
                           session.stream_id, path, exc)
            code = getattr(exc, "errno", None) or 0  # a clip store's error has none
            self._recording_stopped(session, errno.errorcode.get(code, "") or "error",
                                    logged=True)
        return None

    def _session_quota(self, directory: Path) -> SessionQuota:
        quota_bytes = int(self.config.sessions.quota_mb * 1e6)
        if self.quota is None or self.quota.directory != directory:
            directory.mkdir(parents=True, exist_ok=True)
            self.quota = SessionQuota(directory, quota_bytes)
        self.quota.quota_bytes = quota_bytes  # a reload may change it
        return self.quota

    def _recording_stopped(self, session: Session, reason: str, logged: bool = False) -> None:
        """A session's BVH stopped (the quota, a full or failing disk): counted, logged once;
        the stream is still decoded, forwarded and summarised."""
        if session.not_recorded:
            return
        session.not_recorded = reason
        if reason == "quota":
            self.quota_stopped += 1
            if not logged:
                self.log.error("stream %08x: stopped recording at %d frames: the session files "
                               "would pass [sessions] quota_mb = %g", session.stream_id,
                               session.bvh.frames if session.bvh else 0,
                               self.config.sessions.quota_mb)
        else:
            self.disk_errors += 1
            if not logged:
                self.log.error("stream %08x: stopped recording at %d frames: writing %s failed "
                               "(%s); decoding goes on, the frames so far are kept",
                               session.stream_id, session.bvh.frames if session.bvh else 0,
                               session.bvh.path if session.bvh else "its file", reason)

    def recover(self) -> list[Path]:
        """Finish the files of sessions a killed decoder left half-written (hidden parts)."""
        directory = output_directory(self.config)
        if not directory.is_dir():
            return []
        try:
            for tmp in clean_temporaries(directory):
                self.log.info("removed %s, left by an interrupted write", tmp)
            recovered = recover_partial(directory)
        except OSError as exc:
            self.log.error("cannot recover partial files in %s: %s", directory, exc)
            return []
        for path, meta, frames in recovered:
            summary = {**meta, "bvh": path.name, "frames": frames,
                       "closed": "recovered after a crash", "counters": {}}
            try:
                write_atomic(path.with_suffix(".json"),
                             (json.dumps(summary, indent=1) + "\n").encode())
            except OSError as exc:
                self.log.error("%s: cannot write its summary: %s", path, exc)
            self.log.warning("recovered %d frames of a session a crash interrupted: %s",
                             frames, path)
        return [path for path, _, _ in recovered]

    def close_session(self, session: Session, reason: str, now: float,
                      wait: bool = False) -> Path | None:
        """Finish a session's file.  With ``wait`` a session whose last frames still need
        decode work is only marked closing; a later step closes it once they are out."""
        try:
            self._deliver(session, session.decoder.finish())
        except Exception:  # noqa: BLE001 - a session's end must not stop the service
            self.log.exception("stream %08x: error delivering its last frames",
                               session.stream_id)
        if wait and not session.decoder.caught_up:
            session.closing = reason
            return None
        return self._closed(session, reason, now)

    def _closed(self, session: Session, reason: str, now: float) -> Path | None:
        path = None
        if session.bvh is not None:
            try:
                path = session.bvh.close()
                if session.bvh.stopped:  # an mgc session's last segment, refused at its close
                    self._recording_stopped(session, session.bvh.stopped)
            except OSError as exc:
                self.log.error("stream %08x: cannot finish %s: %s; its frames stay in hidden "
                               "parts, finished at the next start", session.stream_id,
                               session.bvh.path, exc)
                self._recording_stopped(session, errno.errorcode.get(exc.errno or 0, "")
                                        or "error", logged=True)
            except Exception:  # noqa: BLE001 - e.g. a sink in a state it cannot close from
                self.log.exception("stream %08x: cannot finish %s", session.stream_id,
                                   session.bvh.path)
        self.sessions.pop(session.stream_id, None)
        session.decoder.release()
        self.ended[session.stream_id] = now
        if path is not None:
            self.completed.append(path)
            self._write_summary(session, path, reason)
            if self.quota is not None:
                self.quota.add_finished(path)
        if self.events is not None and session.decoder.skeleton is not None:
            self.events.session({"event": "closed", **self._summary(session, path, reason)})
        self.outputs.stream_closed(session.stream_id, session.decoder, path, now)
        self.log.info("stream %08x closed (%s) after %.1f s: %s%s", session.stream_id, reason,
                      now - session.started, _counters_text(session.counters()),
                      f"; wrote {path}" if path else "")
        return path

    def _write_summary(self, session: Session, bvh: Path, reason: str) -> None:
        """``NAME.json`` beside the BVH: which stream frames it holds and how they fared."""
        # the file also lists what gait matching must not cut cycles across
        # (gateway.gait.trust); the closed event stays small without it
        summary = {**self._summary(session, bvh, reason), "guessed_frames": session.guessed.runs}
        try:
            write_atomic(bvh.with_suffix(".json"), (json.dumps(summary, indent=1) + "\n").encode())
        except OSError as exc:
            self.log.error("stream %08x: cannot write its summary: %s", session.stream_id, exc)

    @staticmethod
    def _summary(session: Session, bvh: Path | None, reason: str) -> dict:
        return {"stream_id": codec.stream_id_text(session.stream_id),
                "bvh": bvh.name if bvh else None,
                "first_frame": session.first_index, "frames": session.frames,
                "fps": session.decoder.fps, "closed": reason,
                "opened_utc": session.opened_utc.strftime("%Y-%m-%dT%H:%M:%SZ"),
                "closed_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
                "counters": session.counters()}

    def service_sessions(self, now: float) -> None:
        """Give each session its share of decode work (round robin, until ``STEP_DECODE_S``
        is spent), deliver its frames and close the ended and the idle ones."""
        idle = self.config.sessions.idle_timeout_s
        sessions = list(self.sessions.values())
        if sessions:
            first = self._turn % len(sessions)
            sessions = sessions[first:] + sessions[:first]
        began = time.monotonic()
        for served, session in enumerate(sessions):
            if time.monotonic() - began > STEP_DECODE_S:
                self._turn += served  # the rest go first next step
                break
            try:
                self._service(session, now, idle)
            except Exception:  # noqa: BLE001 - one session's failure must not stop the rest
                self.internal += 1
                self.log.exception("stream %08x: error serving the session; closed",
                                   session.stream_id)
                self.sessions.pop(session.stream_id, None)
                session.decoder.release()
        else:
            self._turn += 1
        memory = min(ENDED_MEMORY_S, idle)
        for stream_id, when in list(self.ended.items()):
            if now - when > memory:
                del self.ended[stream_id]

    def _service(self, session: Session, now: float, idle: float) -> None:
        decoder = session.decoder
        decoder.grant()
        self._deliver(session, decoder.pop_ready())
        if session.closing is not None:
            if decoder.caught_up:
                self._closed(session, session.closing, now)
        elif decoder.done:
            self._closed(session, "end of stream", now)
        elif now - session.last_seen > idle:
            self.close_session(session, f"idle {idle:g} s", now, wait=True)

    # ------------------------------------------------------------ reload and status

    def _apply_reload(self) -> None:
        load, old = self._reload, self.config

        def prepare() -> tuple[DecoderConfig, JsonForwarder | None]:
            new = load()
            if self.checks_reloads:
                new = check_decoder(new, activated=self.activated)
                check_mqtt(new.mqtt, new.path)
            changed = new.forward != old.forward
            return new, (self._forwarder(new) if changed else self.forwarder)

        prepared = self.load_reloaded(None if load is None else prepare)
        if prepared is None:
            return
        new, forwarder = prepared
        if new.network.listen != old.network.listen and not self.activated:
            self.log.warning("[network] listen changed to %s: takes effect on restart",
                             new.network.listen)
        if forwarder is not self.forwarder:
            if self.forwarder is not None:
                self.forwarder.close()
            self.forwarder = forwarder
        if new.mqtt != old.mqtt:
            if self.mqtt is not None:
                self.mqtt.stop()
            self.mqtt = self.events = DecoderTopics(new.mqtt) if new.mqtt.enabled else None
            self.pose_interval_s = (1.0 / new.mqtt.pose_rate_hz
                                    if new.mqtt.enabled and new.mqtt.pose_rate_hz else 0.0)
            if self.mqtt is not None:
                self.mqtt.start()
        self.config = new
        self.apply_log_settings(new.log)
        self.log.info("reloaded %s", new.path)
        self.notifier.ready(self.status_line(time.monotonic()))

    def status_line(self, now: float) -> str:
        parts = [f"{len(self.sessions)} streams, {self.frames.per_second(now):.1f} frames/s"]
        # streams that joined first: under a flood the headerless ones are mostly garbage
        shown_sessions = sorted(self.sessions.values(), key=lambda s: s.decoder.skeleton is None)
        for session in shown_sessions[:4]:
            counters = session.counters()
            shown = " ".join(f"{k} {counters[k]}" for k in STATUS_COUNTERS if k in counters)
            parts.append(f"{session.stream_id:08x}: frames {session.frames} {shown}")
        if len(self.sessions) > 4:
            parts.append(f"+{len(self.sessions) - 4} more")
        dropped = self.unknown + self.rejected
        if dropped:
            parts.append(f"dropped {self.unknown} unknown, {self.rejected} over the limit")
        if self.evicted:
            parts.append(f"evicted {self.evicted} headerless")
        if self.quota_stopped or self.disk_errors:
            parts.append(f"not recorded: {self.quota_stopped} over the quota, "
                         f"{self.disk_errors} disk errors")
        if self.receiver.oversized:
            parts.append(f"oversized {self.receiver.oversized}")
        if self.internal:
            parts.append(f"internal errors {self.internal}")
        parts.append(f"slowest step {self.slowest_step_s:.3f} s")
        if self.opener is not None and self.opener.refused:
            refused = sum(self.opener.refused.values())
            parts.append(f"refused {refused} unauthenticated or forged")
        return "; ".join(parts)

    def status_fields(self, now: float) -> dict:
        """The retained ``.../status`` of ``[mqtt]``."""
        return {"streams": len(self.sessions),
                "frames_per_s": round(self.frames.per_second(now), 2),
                "frames": self.frames.count, "sessions_completed": len(self.completed),
                "dropped": {"unknown": self.unknown, "over_limit": self.rejected,
                            "after_end": self.stragglers}}

    def report(self, now: float) -> None:
        for session in self.sessions.values():
            self.log.info("stream %08x: %s", session.stream_id,
                          _counters_text(session.counters()))
        if self.unknown or self.rejected or self.stragglers:
            self.log.info("not ours: %d datagrams; over the stream limit: %d; after end: %d",
                          self.unknown, self.rejected, self.stragglers)
        if self.opener is not None and self.opener.refused:
            self.log.info("authentication: %s", _counters_text(self.opener.counters()))

    # ------------------------------------------------------------ the loop

    def receive(self, timeout: float) -> list[tuple[bytes, tuple]]:
        """The datagrams waiting, with their senders (a worker's come from its dispatcher)."""
        return self.receiver.receive(timeout)

    def step(self, timeout: float = 0.1) -> None:
        began = time.monotonic()
        batch = self._backlog or self.receive(timeout)
        self._backlog = []
        now = time.monotonic()
        opener = self.opener
        for i, (datagram, peer) in enumerate(batch):
            if time.monotonic() - now > STEP_FEED_S:
                self._backlog = batch[i:]  # the next step goes on from here
                break
            try:
                if opener is not None:
                    datagram = opener.open(datagram, peer, now)
                    if datagram is None:
                        continue  # counted and (once per address per interval) logged
                self.feed(datagram, now, peer)
            except Exception:  # noqa: BLE001 - nothing a network sends stops the service
                self.internal += 1
                if self.internal == 1:  # logged once; counted in STATUS= after that
                    self.log.exception("a datagram from %s raised; dropped", peer)
        self.service_sessions(now)
        if opener is not None:
            opener.maybe_save(now)
        self.slowest_step_s = max(self.slowest_step_s, time.monotonic() - began)
        self.tick(time.monotonic())
        if self.mqtt is not None and self.mqtt.status_due.due(now):
            self.mqtt.status(self.status_fields(now))
        if self.reload_requested:
            self._apply_reload()

    def run(self, handle_signals: bool = True) -> int:
        if handle_signals:
            self.install_signals()
        self.completed.extend(self.recover())
        where = "socket-activated fd" if self.activated else self.config.network.listen
        address = self.receiver.address
        self.log.info("listening on %s (%s), receive buffer %d bytes", address, where,
                      self.receiver.receive_buffer_bytes)
        self.notifier.ready(f"listening on {address[0]}:{address[1]}")
        if self.mqtt is not None:
            self.mqtt.start()
        try:
            while not self.stop_requested:
                self.step()
        finally:
            now = time.monotonic()
            self.notifier.stopping()
            for session in list(self.sessions.values()):
                session.decoder.grant(math.inf)  # every frame it holds, before the file closes
                self.close_session(session, "shutdown", now)
            if self.forwarder is not None:
                self.forwarder.close()
            if self.opener is not None:
                self.opener.close(now)
                # the final counts, which the last STATUS= may predate
                self.log.info("authentication at exit: %s", _counters_text(self.opener.counters()))
            self.outputs.close()
            self.receiver.close()
            if self.mqtt is not None:
                self.mqtt.status(self.status_fields(time.monotonic()))
                self.mqtt.stop()
        return 0


#: names tried for a session's file when its stream had another in the same second
MAX_NAME_TRIES = 100


def _unused(directory: Path, stem: str, suffix: str) -> Path:
    """``STEM.SUFFIX`` in ``directory``, or ``STEM-N.SUFFIX`` when a file of that name (or its
    hidden parts, ``.STEM.*``) is there: a stream whose worker was forked again opens its next
    session within the second its last, unfinished one began, whose parts the next start
    finishes."""
    for n in range(MAX_NAME_TRIES):
        name = stem if n == 0 else f"{stem}-{n}"
        if not any(directory.glob(f"{name}.*")) and not any(directory.glob(f".{name}.*")):
            return directory / f"{name}{suffix}"
    return directory / f"{stem}-{MAX_NAME_TRIES}{suffix}"


def _counters_text(counters: dict) -> str:
    return " ".join(f"{k}={v}" for k, v in counters.items())


def load_checked(path: str) -> DecoderConfig:
    """A decoder config and what a start (or ``decode --check``) must prove before it binds:
    the key file (if any) is private and well formed, the ``[mqtt]`` files are usable, the
    addresses resolve (``preflight.check_decoder``)."""
    config = check_decoder(load_decoder_config(path))  # the key file among its checks
    check_mqtt(config.mqtt, config.path)
    return config


def run_decoder(config_path: str) -> int:
    """``mocap-gateway decode``: socket-activated when systemd passes sockets (one, or one per
    worker in a ``ReusePort=yes`` unit), else bind."""
    import logging

    from gateway.daemon.workers import decoder_for

    config = load_checked(config_path)
    passed = []
    for fd in listen_fds():
        try:
            sock = datagram_socket_from_fd(fd)
        except OSError as exc:
            raise GatewayError(f"socket activation: {exc}") from None
        # systemd chose the address (mocap-decoder.socket): the same rule as for [network]
        host = sock.getsockname()[0]
        check_listen_policy(config.path, config.auth, host,
                            f"the socket systemd passed ({host or '*'}, mocap-decoder.socket)")
        passed.append(sock)
    try:
        service = decoder_for(config, passed, lambda: load_decoder_config(config_path),
                              logging.getLogger("gateway.decoder"))
    except OSError as exc:
        raise GatewayError(f"cannot listen on {config.network.listen}: {exc}") from None
    return service.run()
