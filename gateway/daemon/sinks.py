"""Where decoded frames go: a BVH file per stream session, and JSON datagrams for viewers."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
from pathlib import Path

import numpy as np

from gateway.config import parse_address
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
                 meta: dict | None = None) -> None:
        """``meta`` (JSON-able) is kept beside the part, for :func:`recover_partial`."""
        self.path = Path(path)
        self.skeleton = skeleton
        self.fps = fps
        self.frames = 0
        self._part_path = self.path.with_name(f".{self.path.name}.frames.part")
        self._header_path = self.path.with_name(f".{self.path.name}.header")
        # What finishing the file after a crash needs: the hierarchy and whose frames these are.
        write_atomic(self._header_path, json.dumps(
            {"header": _bvh_header(skeleton, fps, 0), "meta": meta or {}}).encode())
        self._part = open(self._part_path, "w", encoding="utf-8")
        # Held while we write; the kernel drops it when we die, telling recovery the part is free.
        fcntl.flock(self._part.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)

    def write(self, channels: np.ndarray) -> None:
        """Append ``(frames, channels)`` decoded values."""
        channels = np.asarray(channels, dtype=np.float64).reshape(-1, self.skeleton.num_channels)
        if not len(channels):
            return
        self._part.write(format_bvh_frames(channels))
        self._part.flush()
        self.frames += len(channels)

    def close(self) -> Path | None:
        """Finish the file; returns its path, or None when no frame was decoded."""
        if self._part.closed:
            return self.path if self.path.exists() else None
        self._part.close()
        if self.frames == 0:
            self._part_path.unlink(missing_ok=True)
            self._header_path.unlink(missing_ok=True)
            return None
        header = _bvh_header(self.skeleton, self.fps, self.frames)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        with (open(tmp, "w", encoding="utf-8") as out,
              open(self._part_path, encoding="utf-8") as part):
            out.write(header)
            shutil.copyfileobj(part, out)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, self.path)
        fsync_dir(self.path.parent)
        self._part_path.unlink(missing_ok=True)
        self._header_path.unlink(missing_ok=True)
        return self.path


def recover_partial(directory: str | os.PathLike) -> list[tuple[Path, dict, int]]:
    """Finish the BVH files a killed writer left as hidden parts: ``(path, meta, frames)``.

    Only complete frame lines are kept (a kill mid-line loses that line).  A part another
    process still holds (its lock) is left alone, and so is one without its header file.
    """
    recovered = []
    for part in sorted(Path(directory).glob(".*.frames.part")):
        name = part.name[1:-len(".frames.part")]
        header_path = part.with_name(f".{name}.header")
        target = part.with_name(name)
        try:
            with open(part, encoding="utf-8") as handle:
                try:
                    fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    continue  # a live writer
                text = handle.read()
            doc = json.loads(header_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        complete = text[: text.rfind("\n") + 1]
        frames = complete.count("\n")
        if frames and not target.exists():
            header = doc["header"].replace("\nFrames: 0\n", f"\nFrames: {frames}\n", 1)
            write_atomic(target, (header + complete).encode("utf-8"))
            recovered.append((target, doc.get("meta", {}), frames))
        part.unlink(missing_ok=True)
        header_path.unlink(missing_ok=True)
    return recovered


class JsonForwarder:
    """Decoded frames as one JSON datagram each, for a local viewer::

        {"type": "skeleton", "stream": 305419896, "fps": 30.0, "labels": ["Hips_Xposition", ...]}
        {"type": "frame", "stream": 305419896, "frame": 12, "t": 0.4, "channels": [...]}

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
                self._send({"type": "skeleton", "stream": stream_id, "fps": fps,
                            "labels": skeleton.channel_labels})
            self._send({"type": "frame", "stream": stream_id, "frame": index,
                        "t": round(index / fps, 6),
                        "channels": [round(float(v), 5) for v in row]})

    def close(self) -> None:
        self.sock.close()
