"""The daemon's clip store: segments the live skeleton stream into clips, compresses them in the
background, writes them crash-safely under a disk quota, and keeps an index.

The live loop only calls :meth:`ClipStore.push` (append one frame; O(1), never waits) and, for
the board's button, :meth:`start_clip` / :meth:`stop_clip`.  A finished segment goes into a
bounded queue; when the queue is full the segment is dropped and counted, so compression can
fall behind without ever delaying streaming.  One worker thread compresses (in a child process
when ``worker="process"``, so the pure-Python coder never competes for the GIL), writes each
clip atomically (temporary file, fsync, rename, fsync directory), records it in ``index.json``
(also atomic), and deletes the oldest clips while the store is over its quota (a
``gateway.diskquota.DirectoryQuota`` over its clips, or a decoder's session quota).  A failed write
(ENOSPC, EIO...) drops that clip, logs and counts it; the store carries on.

Every clip carries a :class:`~gateway.compress.clipfile.ClipMeta`: the segments of one
recording (the periodic segments between a start and a stop, or one button clip) share a
random 64-bit session id and number themselves 0, 1, 2..., each naming the session frame it
starts at, so ``gateway.compress.catalog`` can join them again and tell a dropped segment.
"""

from __future__ import annotations

import concurrent.futures
import errno
import json
import logging
import math
import multiprocessing
import os
import queue
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from gateway.compress.clipfile import ClipMeta, decode_clip, with_metadata
from gateway.compress.codec import METHODS, compress
from gateway.compress.methods import DEFAULT_MAX_ERROR_CM, DEFAULT_METHOD, quality_target
from gateway.compress.pca import finger_groups
from gateway.diskquota import DirectoryQuota
from gateway.errors import FormatError, GatewayError
from gateway.fileio import write_atomic
from gateway.skeleton.model import Motion, Skeleton

log = logging.getLogger(__name__)

INDEX_NAME = "index.json"
CLIP_SUFFIX = ".mgc"
_TARGETS = ("ratio", "max_error_cm", "tolerance_cm")


class ClipStoreError(GatewayError):
    """A clip store setting that cannot work (bad directory, quota, segment length...)."""


@dataclass
class ClipStoreSettings:
    """The ``[clips]`` config section.  Exactly one of ``tolerance_cm`` (one pass, no search;
    its error depends on the clip), ``max_error_cm`` (mean joint error bound, searched: the
    default) and ``ratio``."""

    directory: str
    quota_bytes: int
    segment_frames: int | None = None  # None: clips are started/stopped by the button
    method: str = DEFAULT_METHOD
    ratio: float | None = None
    max_error_cm: float | None = DEFAULT_MAX_ERROR_CM
    tolerance_cm: float | None = None
    queue_clips: int = 4
    worker: str = "thread"  # or "process"
    pca_fingers: bool = False  # hand skeletons: code finger channels as principal components
    min_frames: int = 2

    @classmethod
    def from_mapping(cls, section: dict) -> ClipStoreSettings:
        """Build from a parsed config section; unknown keys and bad values are errors."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(section) - known)
        if unknown:
            raise ClipStoreError(f"[clips]: unknown option(s) {', '.join(unknown)}; "
                                 f"known: {', '.join(sorted(known))}")
        values = dict(section)
        if set(_TARGETS) & set(values):
            for name in _TARGETS:  # the default target gives way to the one given
                values.setdefault(name, None)
        settings = cls(**values)
        settings.validate()
        return settings

    def validate(self) -> None:
        def bad(name: str, why: str) -> ClipStoreError:
            return ClipStoreError(f"[clips] {name} = {getattr(self, name)!r}: {why}")

        if not isinstance(self.quota_bytes, int) or self.quota_bytes <= 0:
            raise bad("quota_bytes", "must be a positive integer")
        if self.segment_frames is not None and (
                not isinstance(self.segment_frames, int) or self.segment_frames < 2):
            raise bad("segment_frames", "must be an integer ≥ 2 (or absent for button clips)")
        if self.method not in METHODS:
            raise bad("method", f"must be one of {', '.join(METHODS)}")
        try:
            quality_target(self.tolerance_cm, self.max_error_cm, self.ratio)
        except ValueError as exc:
            raise ClipStoreError(f"[clips] {exc}") from None
        if self.max_error_cm is not None and not self.max_error_cm > 0:
            raise bad("max_error_cm", "must be positive")
        if self.tolerance_cm is not None and not self.tolerance_cm > 0:
            raise bad("tolerance_cm", "must be positive")
        if not isinstance(self.queue_clips, int) or self.queue_clips < 1:
            raise bad("queue_clips", "must be an integer ≥ 1")
        if self.worker not in ("thread", "process"):
            raise bad("worker", "must be 'thread' or 'process'")
        if not isinstance(self.pca_fingers, bool):
            raise bad("pca_fingers", "must be true or false")
        if self.pca_fingers and self.method == "predictive":
            # the PCA's 95 %-variance floor is 0.5–2 mm on the Leap recordings, above any
            # bound predictive is for; predictive codes each finger channel on its own
            raise bad("pca_fingers", "the predictive method codes finger channels one by one; "
                      "set pca_fingers = false (or a spline method)")
        if not isinstance(self.min_frames, int) or self.min_frames < 1:
            raise bad("min_frames", "must be an integer ≥ 1")


@dataclass
class ClipInfo:
    """One index entry."""

    name: str
    sequence: int
    started: float  # source timestamp of the first frame (or wall clock when none was given)
    frames: int
    fps: float
    bytes: int
    ratio: float
    rmse_cm: float
    session: str = ""  # the recording's id (16 hex digits); "" for clips from before sessions
    segment: int = 0  # its place in the session, from 0
    first_frame: int = 0  # session frame index of the clip's first frame


COUNTERS = (
    "frames_pushed", "frames_ignored", "frames_rejected", "clips_queued", "clips_written",
    "clips_dropped_queue_full", "clips_dropped_no_space", "clips_dropped_too_short",
    "clips_dropped_oversize", "clips_failed", "clips_deleted_quota", "clips_dropped_stopped",
)


#: Joints whose displacement weighs the channels: end sites too, so that a rotation that only
#: moves a fingertip or a toe (a finger's DIP flexion) is kept as well as the joints' bound
#: asks; with "real" the Leap fingertips decoded 0.2–1.0 cm off at a 0.05 cm bound, with
#: "all" 0.11 cm, for 5–12 % more bytes (the eight decoded Leap recordings; the AMASS
#: minutes 0.6–0.9 % more, their RMSE_End 10 % lower).
STORE_LEVERAGE = "all"


def _compress_job(motion: Motion, settings: ClipStoreSettings) -> tuple[bytes, float, float]:
    result = compress(motion, ratio=settings.ratio, max_error_cm=settings.max_error_cm,
                      tolerance_cm=settings.tolerance_cm, method=settings.method,
                      groups=finger_groups(motion.skeleton) if settings.pca_fingers else None,
                      leverage=STORE_LEVERAGE)
    return result.data, result.ratio, result.rmse_cm


def target_of(settings: ClipStoreSettings) -> tuple[str, float]:
    """The quality target the settings give: ``(name, value)``."""
    for name in _TARGETS:
        value = getattr(settings, name)
        if value is not None:
            return name, float(value)
    return "", 0.0


def new_session_id() -> int:
    """A random, non-zero 64-bit recording id."""
    return secrets.randbits(64) or 1


@dataclass
class _Segment:
    """A finished segment on its way to the worker."""

    channels: np.ndarray  # (frames, channels)
    started: float
    session: int
    sequence: int
    first_frame: int
    final: bool


class ClipStore:
    """See the module docstring.  ``clock`` stamps clips pushed without timestamps.
    ``prefix`` names the files (``PREFIX-NNNNNN-STAMP.mgc``); ``index_name`` None keeps no
    index file (a decoder session's store: the listing reads the clips themselves).
    ``stream_id`` goes into each clip's metadata.

    The quota: ``space``, bytes shared with other writers of the directory (a
    ``gateway.diskquota.DirectoryQuota``, for a decoder session: ``reserve(owner, nbytes)``
    True when they fit, ``release(owner)``), or else one of the store's own over its clips
    (``settings.quota_bytes``; the oldest clip pruned first).  A store with a shared space
    is one recording: a clip that space refuses, or a failed write, stops it (``stopped``
    says why: ``"quota"``, ``"ENOSPC"``...), and later segments are dropped and counted
    rather than leaving a hole inside the session; the owner logs the stop."""

    def __init__(self, settings: ClipStoreSettings, skeleton: Skeleton, frame_time: float,
                 unit_cm: float | None = None, clock=time.time,
                 on_event: Callable[[dict], object] | None = None, *, prefix: str = "clip",
                 index_name: str | None = INDEX_NAME, stream_id: int = 0,
                 space=None) -> None:
        """``on_event``: called (from the worker thread, or the live loop for a drop) with each
        ``clip_stored`` / ``clip_evicted`` / ``clip_dropped`` event, a JSON-able dict."""
        settings.validate()
        self.on_event = on_event
        self.settings = settings
        self.directory = Path(settings.directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ClipStoreError(f"[clips] directory {self.directory}: cannot create: "
                                 f"{exc.strerror or exc}") from None
        if not os.access(self.directory, os.W_OK):
            raise ClipStoreError(f"[clips] directory {self.directory} is not writable")
        self.skeleton = skeleton
        self.frame_time = frame_time
        self.unit_cm = unit_cm
        self.clock = clock
        self.prefix = prefix
        self.index_name = index_name
        self.stream_id = stream_id
        self.shared_space = space is not None
        self.space = space
        self.stopped: str | None = None  # with a shared space: why recording stopped
        self.counters = dict.fromkeys(COUNTERS, 0)
        self._lock = threading.Lock()  # guards counters, index and the segment buffer
        self._buffer: list[np.ndarray] = []
        self._started: float | None = None
        self._recording = settings.segment_frames is not None
        # the recording in progress: its id, its next segment's number and first frame
        self._session = new_session_id()
        self._sequence = 0
        self._session_frames = 0
        self._queue: queue.Queue = queue.Queue(maxsize=settings.queue_clips)
        self._index: list[ClipInfo] = []
        self._executor = None
        if settings.worker == "process":
            self._executor = concurrent.futures.ProcessPoolExecutor(
                max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        self._recover()
        if self.space is None:
            self.space = DirectoryQuota(settings.quota_bytes, self._evict)
            self.space.set_finished((c.sequence, c.name, c.bytes) for c in self._index)
        self._worker = threading.Thread(target=self._run, name="clip-store", daemon=True)
        self._worker.start()

    # -- live loop side (cheap, never blocks) ----------------------------------------------------
    def push(self, frame_channels: np.ndarray, timestamp: float | None = None) -> None:
        """Append one frame ``(channels,)`` to the current clip (when recording)."""
        frame = np.asarray(frame_channels, dtype=np.float64)
        with self._lock:
            if frame.shape != (self.skeleton.num_channels,) or not np.all(np.isfinite(frame)):
                self.counters["frames_rejected"] += 1
                if self.counters["frames_rejected"] in (1, 10, 100) or \
                        self.counters["frames_rejected"] % 1000 == 0:
                    log.warning("clip store: rejected frame of shape %s (%d so far)",
                                frame.shape, self.counters["frames_rejected"])
                return
            if not self._recording:
                self.counters["frames_ignored"] += 1
                return
            # a full segment is queued when the next frame comes, so that a recording that
            # stops right at a segment's end still marks that segment its last
            dropped = 0
            if (self.settings.segment_frames is not None
                    and len(self._buffer) >= self.settings.segment_frames):
                dropped = self._finish_locked(final=False)
            self.counters["frames_pushed"] += 1
            self._session_frames += 1
            if not self._buffer:
                self._started = self.clock() if timestamp is None else float(timestamp)
            self._buffer.append(frame)
        if dropped:
            self._event({"event": "clip_dropped", "reason": "compressor busy",
                         "frames": dropped})

    def start_clip(self) -> None:
        """Button pressed: start a clip, a new session (ends the one in progress, if any)."""
        self._finish_segment(final=True)
        with self._lock:
            self._recording = True

    def stop_clip(self) -> None:
        """Button pressed again: close the clip in progress and queue it for compression
        (with periodic segments, recording goes on as a new session)."""
        self._finish_segment(final=True)
        with self._lock:
            self._recording = self.settings.segment_frames is not None

    def cut(self) -> None:
        """Queue the clip in progress and record on into the next segment of the same
        recording (a button clip at its buffer bound)."""
        self._finish_segment(final=False)

    @property
    def recording(self) -> bool:
        return self._recording

    def _finish_segment(self, final: bool = False) -> None:
        with self._lock:
            dropped = self._finish_locked(final)
        if dropped:
            self._event({"event": "clip_dropped", "reason": "compressor busy",
                         "frames": dropped})

    def _finish_locked(self, final: bool) -> int:
        """Queue the segment in progress (the lock held); the frames dropped, if the queue was
        full (the caller reports them once the lock is released)."""
        frames, started = self._buffer, self._started
        self._buffer, self._started = [], None
        session, sequence = self._session, self._sequence
        first = self._session_frames - len(frames)
        if final:  # what follows is another recording
            self._session, self._sequence, self._session_frames = new_session_id(), 0, 0
        elif frames:
            self._sequence += 1
        if not frames:
            return 0
        # a recording's last frames after a full segment are kept however few (the session
        # would end in a hole); a clip that short on its own is a stray press
        if len(frames) < self.settings.min_frames and not (final and sequence > 0):
            self.counters["clips_dropped_too_short"] += 1
            return 0
        segment = _Segment(np.stack(frames), started, session, sequence, first, final)
        try:
            self._queue.put_nowait(segment)
            self.counters["clips_queued"] += 1
        except queue.Full:
            self.counters["clips_dropped_queue_full"] += 1
            log.warning("clip store: compressor busy, dropped a %d-frame clip", len(frames))
            return len(frames)
        return 0

    # -- status --------------------------------------------------------------------------------
    def stats(self) -> dict:
        """Counters plus what is stored now."""
        with self._lock:
            out = dict(self.counters)
            out["clips_stored"] = len(self._index)
            out["bytes_stored"] = sum(c.bytes for c in self._index)
            out["queue_depth"] = self._queue.qsize()
            out["quota_bytes"] = self.settings.quota_bytes
        return out

    def status(self) -> str:
        """One short phrase for systemd's ``STATUS=``."""
        s = self.stats()
        dropped = (s["clips_dropped_queue_full"] + s["clips_dropped_no_space"]
                   + s["clips_failed"] + s["clips_dropped_oversize"])
        # a full disk is the drop an operator must act on: named apart from the others
        return (f"clips {s['clips_stored']} ({s['bytes_stored'] // 1024} KiB of "
                f"{s['quota_bytes'] // 1024} KiB), queued {s['queue_depth']}, dropped {dropped}"
                f" ({s['clips_dropped_no_space']} no space)")

    def clips(self) -> list[ClipInfo]:
        """The index, oldest first."""
        with self._lock:
            return list(self._index)

    def path_of(self, info: ClipInfo) -> Path:
        return self.directory / info.name

    # -- shutdown ------------------------------------------------------------------------------
    def close(self, timeout: float | None = 30.0, flush: bool = True) -> None:
        """Queue the clip in progress (when ``flush``), let the worker finish, and stop it."""
        if flush:
            self._finish_segment(final=True)
        self._queue.put(None)  # blocking is fine here: we are shutting down, not streaming
        self._worker.join(timeout)
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)

    def wait_idle(self, timeout: float = 30.0) -> bool:
        """Block until every queued clip has been handled (for tests and shutdown)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._queue.unfinished_tasks == 0:
                return True
            time.sleep(0.01)
        return False

    # -- worker side ---------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            job = self._queue.get()
            try:
                if job is None:
                    return
                self._store(job)
            except Exception:  # the worker must survive anything one clip does
                with self._lock:
                    self.counters["clips_failed"] += 1
                log.exception("clip store: clip failed")
            finally:
                self._queue.task_done()

    def _store(self, segment: _Segment) -> None:
        channels, started = segment.channels, segment.started
        if self.stopped is not None:
            with self._lock:
                self.counters["clips_dropped_stopped"] += 1
            return
        motion = Motion(self.skeleton, channels, self.frame_time, self.unit_cm, "live")
        s = self.settings
        if self._executor is not None:
            data, ratio, rmse_cm = self._executor.submit(_compress_job, motion, s).result()
        else:
            data, ratio, rmse_cm = _compress_job(motion, s)
        target, value = target_of(s)
        data = with_metadata(data, ClipMeta(
            segment.session, segment.sequence, segment.first_frame, float(started), s.method,
            target, value, rmse_cm, segment.final, self.stream_id))
        ratio = channels.size * 4 / len(data)
        if len(data) > s.quota_bytes:
            with self._lock:
                self.counters["clips_dropped_oversize"] += 1
            log.warning("clip store: a %d-byte clip is larger than the quota", len(data))
            self._event({"event": "clip_dropped", "reason": "larger than the quota",
                         "frames": len(channels)})
            return
        with self._lock:
            sequence = 1 + max((c.sequence for c in self._index), default=0)
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(started))
        name = f"{self.prefix}-{sequence:06d}-{stamp}{CLIP_SUFFIX}"
        # room first (the oldest clips or sessions go), so that a disk full of old ones is
        # not a reason to drop this one
        if not self.space.reserve(self, len(data)):
            with self._lock:
                self.counters["clips_dropped_no_space"] += 1
            if self.shared_space:
                self.stopped = "quota"
            self._event({"event": "clip_dropped", "reason": "quota", "frames": len(channels)})
            return
        try:
            write_atomic(self.directory / name, data)
        except OSError as exc:
            key = "clips_dropped_no_space" if exc.errno in (errno.ENOSPC, errno.EDQUOT) \
                else "clips_failed"
            with self._lock:
                self.counters[key] += 1
            if self.shared_space:
                self.stopped = errno.errorcode.get(exc.errno or 0, "") or "error"
            else:
                self.space.release(self)
                log.error("clip store: could not write %s (%s); clip dropped", name,
                          exc.strerror or exc)
            self._event({"event": "clip_dropped", "reason": key.removeprefix("clips_"),
                         "frames": len(channels)})
            return
        info = ClipInfo(name, sequence, float(started), channels.shape[0],
                        1.0 / self.frame_time, len(data), ratio, rmse_cm,
                        f"{segment.session:016x}", segment.sequence, segment.first_frame)
        with self._lock:
            self._index.append(info)
            self.counters["clips_written"] += 1
        if not self.shared_space:  # (a session's segments stay reserved until it finishes)
            self.space.release(self)
            self.space.finish_unit(name, len(data), sequence)
        self._save_index()
        self._event({"event": "clip_stored", "clip": name, "frames": int(channels.shape[0]),
                     "bytes": len(data), "ratio": round(float(ratio), 3)})

    def _evict(self, name: str) -> None:
        """The own quota's deletion of the oldest clip: out of the index, then off the disk."""
        with self._lock:
            gone = [c for c in self._index if c.name == name]
            self._index = [c for c in self._index if c.name != name]
            self.counters["clips_deleted_quota"] += 1
        self._event({"event": "clip_evicted", "clip": name,
                     "bytes": gone[0].bytes if gone else 0})
        try:
            (self.directory / name).unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            log.error("clip store: cannot delete %s: %s", name, exc.strerror or exc)
        self._save_index()

    def _event(self, record: dict) -> None:
        if self.on_event is not None:
            try:
                self.on_event(record)
            except Exception:  # a failing listener must not lose the clip store
                log.exception("clip store: event listener failed")

    def _save_index(self) -> None:
        if self.index_name is None:
            return
        with self._lock:
            entries = [asdict(c) for c in self._index]
        data = json.dumps({"version": 1, "clips": entries}, indent=1).encode()
        try:
            write_atomic(self.directory / self.index_name, data)
        except OSError as exc:
            # the clips themselves are safe; the index is rebuilt from them on the next start
            log.error("clip store: cannot write the index: %s", exc.strerror or exc)

    # -- start-up ------------------------------------------------------------------------------
    def _recover(self) -> None:
        """Load the index and make it agree with the directory: remove temporary files a crash
        left behind, drop entries whose file is gone, and add complete clips the index missed
        (a crash between a clip's rename and the index update)."""
        stale = list(self.directory.glob(f".{self.prefix}-*.tmp"))
        if self.index_name is not None:
            stale += self.directory.glob(f".{self.index_name}.*.tmp")
        for path in stale:  # only this store's: a decoder's sessions share a directory
            try:
                path.unlink()
            except OSError:
                pass
        if self.index_name is None:
            return
        entries: dict[str, ClipInfo] = {}
        try:
            raw = json.loads((self.directory / self.index_name).read_text())
            for item in raw.get("clips", []):
                info = ClipInfo(**item)
                entries[info.name] = info
        except FileNotFoundError:
            pass
        except (ValueError, TypeError, KeyError, AttributeError) as exc:
            log.warning("clip store: index unreadable (%s); rebuilding it from the clips", exc)
        present = {p.name for p in self.directory.glob(f"{self.prefix}-*{CLIP_SUFFIX}")}
        index = [c for n, c in entries.items() if n in present]
        for name in sorted(present - set(entries)):
            path = self.directory / name
            try:
                data = path.read_bytes()
                clip = decode_clip(data, path, curves=False)
                sequence = int(name[len(self.prefix) + 1:].split("-")[0])
            except (OSError, FormatError, ValueError, IndexError) as exc:
                log.warning("clip store: ignoring %s: %s", name, exc)
                continue
            raw_bytes = clip.frames * clip.skeleton.num_channels * 4
            meta = clip.meta
            started = meta.started if meta is not None and math.isfinite(meta.started) \
                else path.stat().st_mtime
            index.append(ClipInfo(name, sequence, started, clip.frames,
                                  1.0 / clip.frame_time, len(data), raw_bytes / len(data),
                                  meta.error_cm if meta is not None else float("nan"),
                                  f"{meta.session:016x}" if meta is not None else "",
                                  meta.sequence if meta is not None else 0,
                                  meta.first_frame if meta is not None else 0))
        index.sort(key=lambda c: c.sequence)
        self._index = index
        self._save_index()
