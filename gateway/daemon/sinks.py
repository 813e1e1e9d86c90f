"""Where decoded frames go: a BVH file per stream session (under a disk quota shared with the
mgc sessions), and JSON datagrams for viewers."""

from __future__ import annotations

import errno
import fcntl
import glob
import json
import os
import re
import socket
from pathlib import Path

import numpy as np

from gateway.config import parse_address
from gateway.diskquota import DirectoryQuota
from gateway.fileio import fsync_dir, write_atomic
from gateway.formats.bvh import format_bvh, format_bvh_frames
from gateway.skeleton.model import Motion, Skeleton


def _bvh_header(skeleton: Skeleton, fps: float, frames: int) -> str:
    """HIERARCHY and the MOTION header of a BVH file of ``frames`` frames."""
    text = format_bvh(Motion(skeleton, np.zeros((0, skeleton.num_channels)), 1.0 / fps))
    return text.replace("\nFrames: 0\n", f"\nFrames: {frames}\n", 1)


class BvhSink:
    """A BVH file written progressively and completed atomically.

    Frames are appended to a hidden ``.NAME.frames.part`` file as they are decoded (so memory
    stays flat however long the session); :meth:`close` writes the header with the final frame
    count followed by the frames into ``.NAME.tmp``, fsyncs and renames it to ``NAME``.  A
    crash leaves only hidden partial files, never a BVH whose header disagrees with its body.
    """

    def __init__(self, path: str | os.PathLike, skeleton: Skeleton, fps: float,
                 meta: dict | None = None, quota: SessionQuota | None = None) -> None:
        """``meta`` (JSON-able) is kept beside the part, for :func:`recover_partial`.  With a
        ``quota`` every byte is reserved before it is written; a refused reservation stops the
        recording (``stopped == "quota"``), as does a failed write (``stopped`` names the
        error), keeping the frames written so far."""
        self.path = Path(path)
        self.skeleton = skeleton
        self.fps = fps
        self.frames = 0
        self.stopped: str | None = None
        self.quota = quota
        self._closed = False
        self._part_bytes = 0  # bytes of complete frame lines in the part
        self._part_path = self.path.with_name(f".{self.path.name}.frames.part")
        self._header_path = self.path.with_name(f".{self.path.name}.header")
        header = _bvh_header(skeleton, fps, 0)
        doc = json.dumps({"header": header, "meta": meta or {}}).encode()
        # the header file now, the header again in the finished file
        if quota is not None and not quota.reserve(self, len(doc) + len(header) + 16):
            raise QuotaExceeded(f"{self.path.name}: no room under the session quota "
                                f"({quota.quota_bytes} bytes)")
        try:
            # What finishing the file after a crash needs: the hierarchy and whose frames these are.
            write_atomic(self._header_path, doc)
            self._part = open(self._part_path, "w", encoding="utf-8")
        except OSError:
            self._header_path.unlink(missing_ok=True)
            if quota is not None:
                quota.release(self)
            raise
        # Held while we write; the kernel drops it when we die, telling recovery the part is free.
        fcntl.flock(self._part.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)

    def write(self, channels: np.ndarray) -> bool:
        """Append ``(frames, channels)`` decoded values; False once recording has stopped
        (the quota, or a full or failing disk: see ``stopped``).  Never raises OSError."""
        channels = np.asarray(channels, dtype=np.float64).reshape(-1, self.skeleton.num_channels)
        if self.stopped is not None:
            return False
        if not len(channels):
            return True
        text = format_bvh_frames(channels)
        rows = len(channels)
        over = False
        if self.quota is not None:
            room = self.quota.room(self, len(text))
            if room < len(text):  # keep the whole frame lines that fit, then stop
                over = True
                lines = text.splitlines(keepends=True)
                text, rows = "", 0
                for line in lines:
                    if len(text) + len(line) > room:
                        break
                    text += line
                    rows += 1
            self.quota.reserve(self, len(text))
        try:
            if text:
                self._part.write(text)
                self._part.flush()
        except OSError as exc:
            self._stop(errno.errorcode.get(exc.errno, "") or str(exc))
            return False
        self._part_bytes += len(text)
        self.frames += rows
        if over:
            self._stop("quota")
            return False
        return True

    def _stop(self, reason: str) -> None:
        """Stop recording; the part keeps exactly the complete frame lines written so far."""
        self.stopped = reason
        try:
            self._part.close()  # a buffer that cannot be flushed is dropped with it
        except OSError:
            pass
        try:
            os.truncate(self._part_path, self._part_bytes)
        except OSError:
            pass  # close() and recovery keep only complete lines anyway

    def close(self) -> Path | None:
        """Finish the file; returns its path, or None when no frame was decoded.

        A failure (ENOSPC, EIO) raises OSError after removing the ``.tmp`` copy and leaves
        the part and header for :func:`recover_partial` at the next start: nothing written is
        lost."""
        if self._closed:
            return self.path if self.path.exists() else None
        self._closed = True
        try:
            if not self._part.closed:
                self._part.close()
        except OSError as exc:
            self._stop(errno.errorcode.get(exc.errno, "") or str(exc))
        try:
            if self.frames == 0:
                self._part_path.unlink(missing_ok=True)
                self._header_path.unlink(missing_ok=True)
                return None
            header = _bvh_header(self.skeleton, self.fps, self.frames)
            _assemble(self.path, header, self._part_path, self._part_bytes)
            self._part_path.unlink(missing_ok=True)
            self._header_path.unlink(missing_ok=True)
            return self.path
        finally:
            if self.quota is not None:
                self.quota.release(self)


class QuotaExceeded(OSError):
    """No room under the session quota for a new session file."""

    def __init__(self, message: str) -> None:
        super().__init__(errno.EDQUOT, message)


#: Bytes copied at a time when a BVH is assembled from its part (recovery never reads more).
COPY_CHUNK = 1 << 16
#: A ``.NAME.header`` larger than this is not ours (a hierarchy of 4096 joints is ~400 kB).
MAX_HEADER_FILE_BYTES = 4 << 20


def _complete_lines(part: Path) -> tuple[int, int]:
    """``(lines, bytes)`` of the complete lines at the start of ``part``, read in chunks."""
    lines = size = copied = 0
    with open(part, "rb") as source:
        while chunk := source.read(COPY_CHUNK):
            at = chunk.rfind(b"\n")
            if at >= 0:
                lines += chunk.count(b"\n")
                size = copied + at + 1
            copied += len(chunk)
    return lines, size


def _assemble(target: Path, header: str, part: Path, nbytes: int) -> None:
    """Write ``header`` then the first ``nbytes`` of ``part`` to ``.NAME.tmp``, fsync and
    rename it to ``target``, copying :data:`COPY_CHUNK` bytes at a time (memory stays flat
    however long the part).  The ``.tmp`` is removed on any failure."""
    tmp = target.with_name(f".{target.name}.tmp")
    try:
        with open(tmp, "wb") as out, open(part, "rb") as source:
            out.write(header.encode("utf-8"))
            left = nbytes
            while left > 0 and (chunk := source.read(min(COPY_CHUNK, left))):
                out.write(chunk)
                left -= len(chunk)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(target.parent)


def recover_partial(directory: str | os.PathLike) -> list[tuple[Path, dict, int]]:
    """Finish the BVH files a killed writer left as hidden parts: ``(path, meta, frames)``.

    Only complete frame lines are kept (a kill mid-line loses that line).  The part is read
    in chunks, never whole.  A part another process still holds (its lock) is left alone,
    and so is one without a readable header file.
    """
    recovered = []
    for part in sorted(Path(directory).glob(".*.frames.part")):
        name = part.name[1:-len(".frames.part")]
        header_path = part.with_name(f".{name}.header")
        target = part.with_name(name)
        frames = 0
        try:
            with open(part, "rb") as handle:
                try:
                    fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    continue  # a live writer
                if header_path.stat().st_size > MAX_HEADER_FILE_BYTES:
                    continue
                doc = json.loads(header_path.read_text(encoding="utf-8"))
                header = doc["header"]
                if not isinstance(header, str) or not isinstance(doc.get("meta", {}), dict):
                    continue
                frames, nbytes = _complete_lines(part)
                if frames and not target.exists():
                    header = header.replace("\nFrames: 0\n", f"\nFrames: {frames}\n", 1)
                    _assemble(target, header, part, nbytes)
                else:
                    frames = 0
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if frames:
            recovered.append((target, doc.get("meta", {}), frames))
        part.unlink(missing_ok=True)
        header_path.unlink(missing_ok=True)
    return recovered


def clean_temporaries(directory: str | os.PathLike) -> list[Path]:
    """Remove the ``.NAME.tmp`` (and ``write_atomic``'s ``.NAME.XXXX.tmp``) files a failed
    close or a crash left in a session directory; a live writer's (its part locked) stays."""
    removed = []
    for tmp in sorted(Path(directory).glob(".*.tmp")):
        part = tmp.with_name(tmp.name[:-len(".tmp")] + ".frames.part")
        if part.exists():
            try:
                with open(part, "rb") as handle:
                    fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                continue  # its writer is finishing it now
            except OSError:
                pass
        try:
            tmp.unlink()
            removed.append(tmp)
        except FileNotFoundError:
            pass
    return removed


#: A decoder mgc session's segment: ``STEM-NNNNNN-STAMP.mgc`` (see gateway.outputs.mgc_session).
_MGC_SEGMENT = re.compile(r"^(stream-.+)-\d{6}-\d{8}T\d{6}\.mgc$")


def _session_key(name: str) -> str | None:
    """The name a finished session is known by: its BVH, or its mgc segments' common stem."""
    if name.startswith("stream-") and name.endswith(".bvh"):
        return name
    match = _MGC_SEGMENT.match(name)
    return match.group(1) if match else None


class SessionQuota(DirectoryQuota):
    """The bytes of one directory's session files under ``quota_bytes``, whatever the format
    (a :class:`~gateway.diskquota.DirectoryQuota` whose units are sessions).

    Finished sessions (``stream-*.bvh`` with its ``.json`` summary, or the ``.mgc`` segments
    of one session with theirs) are scanned once at start and then tracked; live sessions
    reserve every byte before writing it.  A reservation that would pass the quota first
    deletes the oldest finished sessions; if live sessions alone still pass it, the
    reservation is refused and that session stops recording.  (Assembling a finished BVH
    briefly needs its size again, for the ``.tmp`` copy; that transient is not counted.)
    Thread-safe: an mgc session's segments are written from its clip store's worker.
    """

    def __init__(self, directory: str | os.PathLike, quota_bytes: int) -> None:
        super().__init__(quota_bytes, self._delete_session)
        self.directory = Path(directory)
        self.scan()

    def _files_of(self, key: str) -> list[Path]:
        """A finished session's files: the BVH and its summary, or every segment and summary."""
        if key.endswith(".bvh"):
            bvh = self.directory / key
            return [bvh, bvh.with_suffix(".json")]
        return sorted(p for p in self.directory.glob(f"{glob.escape(key)}-*")
                      if p.suffix in (".mgc", ".json"))

    def _entry(self, key: str) -> tuple[float, str, int] | None:
        mtime, size, found = 0.0, 0, False
        for path in self._files_of(key):
            try:
                stat = path.stat()
            except OSError:
                continue
            found = found or path.suffix != ".json"
            mtime, size = max(mtime, stat.st_mtime), size + stat.st_size
        return (mtime, key, size) if found else None

    def scan(self) -> None:
        """Learn the finished sessions already in the directory (oldest first)."""
        keys = {key for path in self.directory.glob("stream-*")
                if (key := _session_key(path.name)) is not None}
        self.set_finished(entry for key in keys if (entry := self._entry(key)) is not None)

    def add_finished(self, path: Path) -> None:
        """A session now complete in the directory: its BVH, or one of its mgc segments."""
        key = _session_key(path.name)
        entry = self._entry(key) if key is not None else None
        if entry is not None:
            mtime, key, size = entry
            self.finish_unit(key, size, mtime)

    def _delete_session(self, key: str) -> None:
        for path in self._files_of(key):
            try:
                path.unlink()
            except OSError:
                continue  # gone already, or not ours to delete: the bytes are no longer counted


class JsonForwarder:
    """Decoded frames as one JSON datagram each, for a local viewer::

        {"type": "skeleton", "stream": "12345678", "fps": 30.0, "labels": ["Hips_Xposition", ...]}
        {"type": "frame", "stream": "12345678", "frame": 12, "t": 0.4, "channels": [...]}

    The skeleton message is sent when a stream starts and every ``skeleton_every`` frames, so a
    viewer started later learns the channel layout.
    """

    def __init__(self, destination: str, skeleton_every: int = 60) -> None:
        host, port = parse_address(destination)
        info = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
        self.address = info[4]
        self.sock = socket.socket(info[0], socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.skeleton_every = skeleton_every
        self.sent = 0
        self.errors = 0

    def _send(self, message: dict) -> None:
        try:
            self.sock.sendto(json.dumps(message, separators=(",", ":")).encode(), self.address)
            self.sent += 1
        except OSError:
            self.errors += 1  # nobody listening, or the buffer is full: a viewer is optional

    def frames(self, stream_id: int, skeleton: Skeleton, fps: float, start: int,
               channels: np.ndarray) -> None:
        for k, row in enumerate(np.asarray(channels, dtype=np.float64)):
            index = start + k
            if index % self.skeleton_every == 0 or start + k == 0:
                self._send({"type": "skeleton", "stream": f"{stream_id:08x}", "fps": fps,
                            "labels": skeleton.channel_labels})
            self._send({"type": "frame", "stream": f"{stream_id:08x}", "frame": index,
                        "t": round(index / fps, 6),
                        "channels": [round(float(v), 5) for v in row]})

    def close(self) -> None:
        self.sock.close()
