"""Body keypoint messages (what a pose network reports per frame) and their JSON-lines recording.

A keypoint stream file is UTF-8 JSON lines.  The first line is a header::

    {"format": "mocap-keypoints", "version": 1, "layout": "coco17",
     "image_size": [512, 288], "model": "...", "origin": "..."}

``layout`` names the keypoint order (:data:`LAYOUTS`); ``image_size`` is the network input in
pixels; the other fields are free text.  Every further line is one frame::

    {"t": 0.0333, "seq": 1, "kp": [[u, v, x_mm, y_mm, z_mm, confidence], ...]}

``t`` is seconds on the device clock, ``seq`` the device's frame sequence number, ``kp`` one
entry per keypoint of the layout in layout order: ``u, v`` the image position normalised to
``[0, 1]`` of the network input, ``x_mm, y_mm, z_mm`` the spatial position in millimetres in the
colour camera's frame (x right, y down, z forward along the optical axis; 0, 0, 0 when depth had
no valid sample), ``confidence`` the network's score in ``[0, 1]``.  ``"kp": []`` is a frame in
which nobody was detected.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

from gateway.errors import FormatError
from gateway.formats.header import read_json_header

FORMAT_NAME = "mocap-keypoints"
FORMAT_VERSION = 1

#: longest line read, in bytes: a frame of the largest layout written at full float precision
#: is a few kilobytes; anything longer is refused without being held whole
MAX_LINE_BYTES = 64 << 10

#: keypoint layouts by name: the keypoint names in the order the network reports them
LAYOUTS: dict[str, tuple[str, ...]] = {
    # COCO's 17 person keypoints (YOLOv8-pose, RTMPose, ...); left/right are the person's own.
    "coco17": (
        "nose", "left_eye", "right_eye", "left_ear", "right_ear",
        "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
        "left_wrist", "right_wrist", "left_hip", "right_hip",
        "left_knee", "right_knee", "left_ankle", "right_ankle",
    ),
}


@dataclass
class KeypointFrame:
    """One frame of keypoints: ``image`` ``(K, 2)`` normalised, ``spatial_mm`` ``(K, 3)`` in the
    camera frame, ``confidence`` ``(K,)`` (0 for a keypoint the network did not report)."""

    timestamp: float
    image: np.ndarray
    spatial_mm: np.ndarray
    confidence: np.ndarray
    seq: int = -1
    info: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def empty(cls, timestamp: float, count: int, seq: int = -1) -> KeypointFrame:
        """A frame in which nobody was detected."""
        return cls(timestamp, np.zeros((count, 2)), np.zeros((count, 3)), np.zeros(count), seq)

    @property
    def detected(self) -> bool:
        return bool(np.any(self.confidence > 0))

    def to_json(self) -> str:
        if not self.detected:
            rows: list[list[float]] = []
        else:
            table = np.column_stack([self.image, self.spatial_mm, self.confidence])
            rows = [[round(float(v), 5) for v in row] for row in table]
            for row in rows:  # millimetres need no more than 0.01 mm
                row[2:5] = [round(v, 2) for v in row[2:5]]
        return json.dumps({"t": round(self.timestamp, 6), "seq": self.seq, "kp": rows},
                          separators=(",", ":"))


@dataclass(frozen=True)
class StreamHeader:
    """The first line of a keypoint stream file."""

    layout: str
    image_size: tuple[int, int] = (0, 0)
    model: str = ""
    origin: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return LAYOUTS[self.layout]

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT_NAME, "version": FORMAT_VERSION,
                           "layout": self.layout, "image_size": list(self.image_size),
                           "model": self.model, "origin": self.origin})


def parse_header(text: str, path: str | os.PathLike) -> StreamHeader:
    """The first line of a stream file; raises :class:`FormatError` naming the field."""
    obj = read_json_header(text, path, kind="keypoint stream", format_name=FORMAT_NAME,
                           version=FORMAT_VERSION)
    layout = obj.get("layout")
    if layout not in LAYOUTS:
        raise FormatError(path, f"layout {layout!r} unknown; expected one of "
                          f"{', '.join(sorted(LAYOUTS))}", line=1)
    size = obj.get("image_size", [0, 0])
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and v >= 0 for v in size)):
        raise FormatError(path, f"image_size {size!r} must be two non-negative integers", line=1)
    return StreamHeader(layout, (size[0], size[1]), str(obj.get("model", "")),
                        str(obj.get("origin", "")))


def parse_frame(text: str, path: str | os.PathLike, line: int, count: int) -> KeypointFrame:
    """One frame line; raises :class:`FormatError` naming the line and the field."""
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(path, f"not JSON ({exc.msg})", line=line) from None
    if not isinstance(obj, dict):
        raise FormatError(path, "a frame must be a JSON object", line=line)
    t = obj.get("t")
    if not isinstance(t, int | float) or isinstance(t, bool) or not np.isfinite(t):
        raise FormatError(path, f"field 't' must be a finite number, got {t!r}", line=line)
    seq = obj.get("seq", -1)
    if not isinstance(seq, int) or isinstance(seq, bool):
        raise FormatError(path, f"field 'seq' must be an integer, got {seq!r}", line=line)
    rows = obj.get("kp")
    if not isinstance(rows, list):
        raise FormatError(path, f"field 'kp' must be a list, got {rows!r}", line=line)
    if not rows:
        return KeypointFrame.empty(float(t), count, seq)
    if len(rows) != count:
        raise FormatError(path, f"field 'kp' has {len(rows)} keypoints, the layout has {count}",
                          line=line)
    try:
        table = np.array(rows, dtype=np.float64)
    except (TypeError, ValueError):
        raise FormatError(path, "field 'kp' must hold rows of 6 numbers", line=line) from None
    if table.shape != (count, 6) or not np.all(np.isfinite(table)):
        raise FormatError(path, f"field 'kp' must be {count} rows of 6 finite numbers "
                          "[u, v, x_mm, y_mm, z_mm, confidence]", line=line)
    conf = table[:, 5]
    bad = np.flatnonzero((conf < 0) | (conf > 1))
    if bad.size:
        raise FormatError(path, f"kp[{bad[0]}] confidence {conf[bad[0]]} outside [0, 1]",
                          line=line)
    return KeypointFrame(float(t), table[:, 0:2], table[:, 2:5], conf, seq)


def _lines(handle: IO[bytes], path: str | os.PathLike,
           errors: list[FormatError] | None) -> Iterator[tuple[int, str]]:
    """``(line number, text)`` for each line of ``handle``, each read in at most
    :data:`MAX_LINE_BYTES`.  A longer line has its rest skipped in bounded reads and is refused
    with a :class:`FormatError` naming it: appended to ``errors`` when they are given and the
    line is a frame's, else raised (no stream goes on without its header).  A line that is not
    UTF-8 ends the file with a :class:`FormatError` naming it (a file with such bytes is not a
    keypoint stream)."""
    number = 0
    while True:
        data = handle.readline(MAX_LINE_BYTES + 1)
        if not data:
            return
        number += 1
        if len(data) > MAX_LINE_BYTES and not data.endswith(b"\n"):
            while data and not data.endswith(b"\n"):
                data = handle.readline(MAX_LINE_BYTES)
            error = FormatError(path, f"line longer than {MAX_LINE_BYTES} bytes: not a "
                                "keypoint stream line", line=number)
            if errors is None or number == 1:
                raise error
            errors.append(error)
            continue
        try:
            yield number, data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise FormatError(path, f"not UTF-8 text (byte {data[exc.start:exc.start + 1]!r} "
                              f"at column {exc.start + 1})", line=number) from None


def iter_stream(path: str | os.PathLike,
                errors: list[FormatError] | None = None) -> tuple[StreamHeader,
                                                                  Iterator[KeypointFrame]]:
    """The header and a lazy iterator over the frames of a stream file.

    With ``errors`` given, malformed frame lines are appended there and skipped (a replaying
    daemon carries on); without it the first one raises.  No line is held longer than
    :data:`MAX_LINE_BYTES`; bytes that are not UTF-8 always raise."""
    handle = open(path, "rb")
    lines = _lines(handle, path, errors)
    try:
        _, text = next(lines, (1, ""))
        header = parse_header(text, path)
    except FormatError:
        handle.close()
        raise
    count = len(header.names)

    def frames() -> Iterator[KeypointFrame]:
        with handle:
            for number, text in lines:
                try:
                    if not text.strip():
                        continue
                    yield parse_frame(text, path, number, count)
                except FormatError as exc:
                    if errors is None:
                        raise
                    errors.append(exc)

    return header, frames()


def read_stream(path: str | os.PathLike) -> tuple[StreamHeader, list[KeypointFrame]]:
    """A whole stream file, strictly."""
    header, frames = iter_stream(path)
    return header, list(frames)


class StreamWriter:
    """Writes a keypoint stream line by line (each line flushed, so a crash loses one frame)."""

    def __init__(self, target: str | os.PathLike | IO[str], header: StreamHeader) -> None:
        if isinstance(target, str | os.PathLike):
            self._handle: IO[str] = open(target, "w", encoding="utf-8")
            self._owned = True
        else:
            self._handle, self._owned = target, False
        self._handle.write(header.to_json() + "\n")
        self.frames = 0

    def write(self, frame: KeypointFrame) -> None:
        self._handle.write(frame.to_json() + "\n")
        self._handle.flush()
        self.frames += 1

    def close(self) -> None:
        if self._owned and not self._handle.closed:
            self._handle.close()

    def __enter__(self) -> StreamWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
